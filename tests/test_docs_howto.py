"""The how-to guides' examples run and print what they show (beside test_docs.py: a file per
worker, and these are the long ones; the calibration guides are in test_docs_howto_calibration.py)."""

import pytest
from docs_examples import guides

PAGES = guides(calibration=False)


@pytest.mark.parametrize("page", PAGES)
def test_every_example_runs_and_prints_what_it_shows(page, page_outcomes):
    assert page_outcomes[page] is None, f"{page}:\n{page_outcomes[page]}"
