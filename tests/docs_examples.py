"""The examples of the README and of docs/: every ```python and ```console block of a page runs,
in the order of the page, in one fresh folder and (Python) one namespace.

- A Python block with ``>>>`` prompts is run example by example, as doctest does, and each
  example's output is compared with the one shown; a block without prompts just has to run.
- A ```console block holds ``$ command`` lines (a trailing backslash continues one), each
  followed by the output it shows; the command runs in bash and its output (stdout and stderr,
  as a terminal shows them) is compared with that; it must exit with status 0.
- Outputs are compared line by line: the text exactly (runs of spaces as one), the numbers to
  the precision they are printed with (half a unit in the last digit shown), and never tighter
  than 1e-12 relative (a 17-digit number is float64's rounding, not a promise); a line ``...``
  stands for any number of lines.
- ```bash blocks (installation, synopses) are shown, not run, and so is a block right after an
  ``<!-- not run: why -->`` comment.

The pages of a test file run one after another in one fresh Python process
(:func:`run_pages_in_process`), each in its own folder and namespace, as a user's scripts
would run: no test's settings (strict dtype promotion) reach them, and a page loads what an
earlier page compiled instead of importing and loading everything again.
"""

from __future__ import annotations

import contextlib
import doctest
import glob
import io
import json
import math
import os
import re
import shlex
import shutil
import subprocess
import sys
import traceback
from dataclasses import dataclass

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FENCE = re.compile(r"^```(?P<lang>\w+)[^\n]*\n(?P<body>.*?)^```[ \t]*$", re.M | re.S)
NUMBER = re.compile(r"[-+]?(?:\d+\.\d*|\.\d+|\d+)(?:[eE][-+]?\d+)?")
NOT_RUN = "<!-- not run"


@dataclass
class Block:
    lang: str
    body: str
    line: int  # of the opening fence, from 1


def blocks(text: str) -> list[Block]:
    """The runnable blocks of a page, in order."""
    out = []
    for m in FENCE.finditer(text):
        before = text[: m.start()].rstrip().rsplit("\n", 1)[-1]
        if m["lang"] in ("python", "console") and not before.startswith(NOT_RUN):
            out.append(Block(m["lang"], m["body"], text.count("\n", 0, m.start()) + 1))
    return out


def _numbers_match(want: str, got: str) -> bool:
    w, g = float(want), float(got)
    if math.isnan(w) or math.isnan(g):
        return math.isnan(w) and math.isnan(g)
    mantissa, _, exponent = want.lower().lstrip("+-").partition("e")
    decimals = len(mantissa.partition(".")[2])
    unit = 10.0 ** (int(exponent or 0) - decimals)
    return abs(w - g) <= 0.5 * unit + 1e-12 * abs(w)


def line_matches(want: str, got: str) -> bool:
    """One line: the text between numbers equal (spaces collapsed), the numbers as above."""
    want, got = " ".join(want.split()), " ".join(got.split())
    w_text, g_text = NUMBER.split(want), NUMBER.split(got)
    w_nums, g_nums = NUMBER.findall(want), NUMBER.findall(got)
    return w_text == g_text and len(w_nums) == len(g_nums) and all(_numbers_match(a, b) for a, b in zip(w_nums, g_nums))


def output_matches(want: str, got: str) -> bool:
    """Whole outputs, line by line; a ``...`` line in ``want`` stands for any number of lines."""
    w = want.rstrip().split("\n") if want.strip() else []
    g = got.rstrip().split("\n") if got.strip() else []

    def match(i: int, j: int) -> bool:
        if i == len(w):
            return j == len(g)
        if w[i].strip() == "...":
            return any(match(i + 1, k) for k in range(j, len(g) + 1))
        return j < len(g) and line_matches(w[i], g[j]) and match(i + 1, j + 1)

    return match(0, 0)


def run_python(block: Block, namespace: dict, where: str) -> None:
    """Run a Python block; with prompts, check each example's output."""
    if ">>>" not in block.body:
        exec(compile(block.body, f"{where}:{block.line}", "exec"), namespace)
        return
    for example in doctest.DocTestParser().get_examples(block.body):
        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            exec(compile(example.source, f"{where}:{block.line + 1 + example.lineno}", "single"), namespace)
        if not output_matches(example.want, out.getvalue()):
            raise AssertionError(
                f"{where}:{block.line + 1 + example.lineno}: {example.source.strip()!r}\n"
                f"shown:\n{example.want}\nprinted:\n{out.getvalue()}"
            )


def commands(body: str) -> list[tuple[str, str]]:
    """``[(command, output shown)]`` of a console block."""
    out: list[tuple[str, str]] = []
    lines = body.split("\n")
    i = 0
    while i < len(lines):
        if not lines[i].startswith("$ "):
            i += 1
            continue
        cmd = lines[i][2:]
        while cmd.endswith("\\") and i + 1 < len(lines):
            i += 1
            cmd = cmd + "\n" + lines[i]  # (bash reads the backslash-newline as one line)
        i += 1
        shown = []
        while i < len(lines) and not lines[i].startswith("$ "):
            shown.append(lines[i])
            i += 1
        out.append((cmd, "\n".join(shown)))
    return out


#: Characters that make a command line more than one command with its arguments (bash runs it).
SHELL = re.compile(r"[|&;<>()$`*?~]|^\w+=")


def rpsjax_arguments(cmd: str) -> list[str] | None:
    """The arguments of a plain ``rpsjax ...`` command line (no pipes, redirections, variables or
    globs), else None."""
    words = shlex.split(cmd.replace("\\\n", " "))
    plain = words and words[0] == "rpsjax" and not any(SHELL.search(w) for w in words)
    return words[1:] if plain else None


def run_rpsjax(arguments: list[str]) -> tuple[int, str]:
    """``rpsjax`` run in this process (its entry point: ``rpsjax.cli.main``), as a terminal of 100
    columns would show it: ``(exit status, stdout then stderr)``. A page's commands thereby load
    the programs its Python examples compiled, instead of a new process importing and loading them."""
    from rpsjax.cli import main

    out, err = io.StringIO(), io.StringIO()
    columns = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = "100"
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                status = main(arguments)
            except SystemExit as e:  # (argparse's errors)
                status = e.code if isinstance(e.code, int) else 1
    finally:
        if columns is None:
            del os.environ["COLUMNS"]
        else:
            os.environ["COLUMNS"] = columns
    return status, out.getvalue() + err.getvalue()


def run_console(block: Block, where: str) -> None:
    """Run each command of a console block and compare its output: a plain ``rpsjax`` command in
    this process (:func:`run_rpsjax`), any other in bash."""
    env = {**os.environ, "PATH": os.path.dirname(sys.executable) + os.pathsep + os.environ.get("PATH", ""), "COLUMNS": "100"}
    for cmd, shown in commands(block.body):
        arguments = rpsjax_arguments(cmd)
        if arguments is not None:
            status, got = run_rpsjax(arguments)
        else:
            done = subprocess.run(["bash", "-c", cmd], capture_output=True, text=True, env=env, timeout=600)
            status, got = done.returncode, done.stdout + done.stderr
        if status != 0:
            raise AssertionError(f"{where}:{block.line}: $ {cmd}\nexit status {status}:\n{got}")
        if not output_matches(shown, got):
            raise AssertionError(f"{where}:{block.line}: $ {cmd}\nshown:\n{shown}\nprinted:\n{got}")


def pages() -> list[str]:
    """The pages with runnable examples, relative to the repository (docs/figures is the figures
    folder, not a page of the manual)."""
    found = ["README.md"] + sorted(
        os.path.relpath(p, ROOT) for p in glob.glob(os.path.join(ROOT, "docs", "**", "*.md"), recursive=True)
    )
    return [
        p
        for p in found
        if not p.startswith(os.path.join("docs", "figures")) and blocks(open(os.path.join(ROOT, p), encoding="utf-8").read())
    ]


#: The how-to guides about calibration (the longest: tests/test_docs_howto_calibration.py runs
#: them, tests/test_docs_howto.py the others, so that each file can go to a test worker of its own).
CALIBRATION_GUIDES = ("calibrate.md", "plan-calibration.md", "compensate.md")


def guides(calibration: bool) -> list[str]:
    """The how-to pages with runnable examples: those of CALIBRATION_GUIDES, or the others."""
    howto = [p for p in pages() if p.startswith(os.path.join("docs", "howto"))]
    return [p for p in howto if (os.path.basename(p) in CALIBRATION_GUIDES) == calibration]


def run_page(page: str, folder) -> int:
    """Run every example of ``page`` (relative to the repository) in ``folder``, which gets a copy
    of figures/ (the pages read the committed inputs); returns how many blocks ran."""
    shutil.copytree(os.path.join(ROOT, "figures"), os.path.join(folder, "figures"))
    path = os.path.join(ROOT, page)
    text = open(path, encoding="utf-8").read()
    namespace: dict = {"__name__": "__main__"}
    here = os.getcwd()
    os.chdir(folder)
    try:
        found = blocks(text)
        for block in found:
            if block.lang == "python":
                run_python(block, namespace, page)
            else:
                run_console(block, page)
    finally:
        os.chdir(here)
    return len(found)


def run_pages_in_process(pages: list[str], folder) -> dict[str, str | None]:
    """:func:`run_page` of each of ``pages``, in order, in one fresh Python process, each in a
    folder of its own under ``folder``: ``{page: None if every example passed, else the error}``."""
    report = os.path.join(folder, "report.json")
    done = subprocess.run(
        [sys.executable, os.path.abspath(__file__), report, str(folder), *pages], capture_output=True, text=True, timeout=1800
    )
    got = json.load(open(report, encoding="utf-8")) if os.path.exists(report) else {}
    ended = f"the process ended before this page (exit status {done.returncode}):\n{done.stderr[-6000:]}"
    return {page: got[page] if page in got else ended for page in pages}


def _run_pages(report: str, folder: str, pages: list[str]) -> None:
    """The process of :func:`run_pages_in_process`: the report written after each page."""
    outcomes: dict[str, str | None] = {}
    for i, page in enumerate(pages):
        here = os.path.join(folder, f"page{i}")
        os.makedirs(here)
        try:
            run_page(page, here)
            outcomes[page] = None
        except Exception:  # noqa: BLE001  (the test of the page reports it)
            outcomes[page] = traceback.format_exc()[-6000:]
        with open(report, "w", encoding="utf-8") as f:
            json.dump(outcomes, f)


if __name__ == "__main__":
    _run_pages(sys.argv[1], sys.argv[2], sys.argv[3:])
