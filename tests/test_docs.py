"""The documentation: the examples of the README, the getting-started page and the concepts run
and print what they show (tests/docs_examples.py says how they are compared; the how-to guides'
are in test_docs_howto.py, a file per worker), the site builds with warnings as errors (the API
reference covering the public API, every public object documented and annotated), and the code
passes ruff and mypy."""

import os
import subprocess
import sys

import pytest
from docs_examples import ROOT, Block, line_matches, output_matches, pages, rpsjax_arguments, run_console


def test_outputs_are_compared_to_their_printed_precision():
    assert line_matches("cond 3.52, 14 modes", "cond 3.5249, 14 modes")
    assert not line_matches("cond 3.52, 14 modes", "cond 3.526, 14 modes")
    assert not line_matches("14 modes", "15 modes")
    assert not line_matches("x 1.0 m", "x 1.0 mm")
    assert line_matches("0.12345678901234567", "0.12345678901234512")  # float64's rounding
    assert output_matches("a\n...\nd 1.5", "a\nb\nc\nd 1.46")
    assert not output_matches("a\nd", "a\nb\nd")


def test_console_commands_are_checked_in_process_and_in_bash(tmp_path, monkeypatch):
    """A plain ``rpsjax`` line runs in this process, any other in bash; in both a wrong output or
    a failing command fails the page."""
    assert rpsjax_arguments("rpsjax fds --input a.csv \\\n  --output b.csv") == ["fds", "--input", "a.csv", "--output", "b.csv"]
    assert all(rpsjax_arguments(c) is None for c in ("rpsjax fds > x", "cut -f1 x | head", "X=1 rpsjax fds", "ls ~"))
    monkeypatch.chdir(tmp_path)
    shown = "$ rpsjax fds --input missing.csv\nrpsjax fds: missing.csv: cannot read: No such file or directory\n"
    for text, failure in (
        (shown, "exit status 2"),  # the message is the one shown, but the command failed
        ("$ echo 1.3\n1.2\n", "shown:"),  # 1.3 is not 1.2 to the precision shown
    ):
        with pytest.raises(AssertionError, match=failure):
            run_console(Block("console", text, 1), "page.md")
    run_console(Block("console", "$ echo 1.21\n1.2\n", 1), "page.md")


PAGES = [p for p in pages() if not p.startswith(os.path.join("docs", "howto"))]


@pytest.mark.parametrize("page", PAGES)
def test_every_example_runs_and_prints_what_it_shows(page, page_outcomes):
    assert page_outcomes[page] is None, f"{page}:\n{page_outcomes[page]}"


def _tool(*args):
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}  # (mkdocs-material's notice about its successor)
    done = subprocess.run([sys.executable, "-m", *args], cwd=ROOT, capture_output=True, text=True, timeout=600, env=env)
    assert done.returncode == 0, done.stdout[-4000:] + done.stderr[-4000:]


def test_the_site_builds_with_warnings_as_errors(tmp_path):
    _tool("mkdocs", "build", "--strict", "--site-dir", str(tmp_path / "site"))
    assert (tmp_path / "site" / "getting-started.html").exists()


def test_ruff_finds_nothing_and_the_code_is_formatted():
    _tool("ruff", "check", "rpsjax", "tests", "benchmarks", "docs")
    _tool("ruff", "format", "--check", "rpsjax", "tests", "benchmarks", "docs")


def test_mypy_finds_nothing():
    _tool("mypy")
