"""The how-to guides' examples run and print what they show (beside test_docs.py: a file per
worker, and these are the long ones; the calibration guides are in test_docs_howto_calibration.py)."""

import pytest
from docs_examples import guides, run_page_in_process


@pytest.mark.parametrize("page", guides(calibration=False))
def test_every_example_runs_and_prints_what_it_shows(page, tmp_path):
    run_page_in_process(page, tmp_path)
