"""The calibration how-to guides' examples run and print what they show (a file of their own:
they are the longest pages, see docs_examples.CALIBRATION_GUIDES)."""

import pytest
from docs_examples import guides, run_pages_in_process

PAGES = guides(calibration=True)


@pytest.fixture(scope="module")
def outcomes(tmp_path_factory):
    return run_pages_in_process(PAGES, tmp_path_factory.mktemp("pages"))


@pytest.mark.parametrize("page", PAGES)
def test_every_example_runs_and_prints_what_it_shows(page, outcomes):
    assert outcomes[page] is None, f"{page}:\n{outcomes[page]}"
