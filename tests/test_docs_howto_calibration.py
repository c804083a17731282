"""The calibration how-to guides' examples run and print what they show (a file of their own:
they are the longest pages, see docs_examples.CALIBRATION_GUIDES)."""

import pytest
from docs_examples import guides, run_page_in_process


@pytest.mark.parametrize("page", guides(calibration=True))
def test_every_example_runs_and_prints_what_it_shows(page, tmp_path):
    run_page_in_process(page, tmp_path)
