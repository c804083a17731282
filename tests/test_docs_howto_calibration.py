"""The calibration how-to guides' examples run and print what they show (a file of their own:
they are the longest pages, see docs_examples.CALIBRATION_GUIDES)."""

import pytest
from docs_examples import guides

PAGES = guides(calibration=True)


@pytest.mark.parametrize("page", PAGES)
def test_every_example_runs_and_prints_what_it_shows(page, page_outcomes):
    assert page_outcomes[page] is None, f"{page}:\n{page_outcomes[page]}"
