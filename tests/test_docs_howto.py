"""The how-to guides' examples run and print what they show (beside test_docs.py: a file per
worker, and these are the long ones; the calibration guides are in test_docs_howto_calibration.py)."""

import pytest
from docs_examples import guides, run_pages_in_process

PAGES = guides(calibration=False)


@pytest.fixture(scope="module")
def outcomes(tmp_path_factory):
    return run_pages_in_process(PAGES, tmp_path_factory.mktemp("pages"))


@pytest.mark.parametrize("page", PAGES)
def test_every_example_runs_and_prints_what_it_shows(page, outcomes):
    assert outcomes[page] is None, f"{page}:\n{outcomes[page]}"
