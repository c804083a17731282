"""The ``rpsjax`` command: CSV/JSON in, CSV/JSON and figures out."""

from __future__ import annotations

import argparse
import csv
import io
import os
import sys
import tempfile

import numpy as np

OUTPUT_COLUMNS = (
    "x", "y", "z", "psi", "theta", "phi", "q1", "q2", "q3",
    "lambda1", "lambda2", "lambda3", "status", "residual", "iterations",
)
ANGLE_COLUMNS = {"psi", "theta", "phi", "lambda1", "lambda2", "lambda3"}
INPUT_COLUMNS = {"ids": ("z", "psi", "theta"), "fds": ("q1", "q2", "q3")}


class InputError(Exception):
    """A user mistake in a file or argument: reported in one line, exit status 2."""


def read_columns(path, columns):
    """Read the named numeric columns of a CSV file, ``-> (rows, len(columns))`` float64."""
    name = "<stdin>" if path in (None, "-") else path
    try:
        text = sys.stdin.read() if name == "<stdin>" else open(path, newline="").read()
    except OSError as e:
        raise InputError(f"{name}: cannot read: {e.strerror}") from None
    rows = list(csv.reader(io.StringIO(text)))
    if not rows or not any(cell.strip() for cell in rows[0]):
        raise InputError(f"{name}: line 1: empty file, expected a header with columns {','.join(columns)}")
    header = [h.strip() for h in rows[0]]
    missing = [c for c in columns if c not in header]
    if missing:
        raise InputError(f"{name}: line 1: missing column(s) {','.join(missing)}; header is {','.join(header)}")
    index = [header.index(c) for c in columns]
    values = []
    for lineno, row in enumerate(rows[1:], start=2):
        if not any(cell.strip() for cell in row):
            continue  # blank line
        out = []
        for c, j in zip(columns, index):
            if j >= len(row):
                raise InputError(f"{name}: line {lineno}, column {j + 1} ({c}): missing value")
            try:
                out.append(float(row[j]))
            except ValueError:
                raise InputError(f"{name}: line {lineno}, column {j + 1} ({c}): not a number: {row[j]!r}") from None
        values.append(out)
    return np.asarray(values, dtype=np.float64).reshape(-1, len(columns))


def write_atomic(path, text: str) -> None:
    """Write text to ``path`` through a temporary file and a rename; ``None`` or ``-`` is stdout."""
    if path in (None, "-"):
        sys.stdout.write(text)
        return
    directory = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(dir=directory, prefix=".rpsjax-", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", newline="") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def solution_csv(solution, degrees: bool) -> str:
    """Format a flat Solution as CSV with :data:`OUTPUT_COLUMNS`."""
    cols = {
        **{k: np.asarray(solution.pose[:, i]) for i, k in enumerate(("x", "y", "z", "psi", "theta", "phi"))},
        **{f"q{i + 1}": np.asarray(solution.q[:, i]) for i in range(3)},
        **{f"lambda{i + 1}": np.asarray(solution.lam[:, i]) for i in range(3)},
        "status": np.asarray(solution.status),
        "residual": np.asarray(solution.residual),
        "iterations": np.asarray(solution.iterations),
    }
    if degrees:
        for k in ANGLE_COLUMNS:
            cols[k] = np.rad2deg(cols[k])
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(OUTPUT_COLUMNS)
    n = len(cols["status"])
    for i in range(n):
        w.writerow([int(cols[k][i]) if k in ("status", "iterations") else repr(float(cols[k][i])) for k in OUTPUT_COLUMNS])
    return buf.getvalue()


def load_geometry(path):
    from .geometry import Geometry

    if path is None:
        return Geometry.nominal()
    if not os.path.exists(path):
        raise InputError(f"{path}: no such file")
    try:
        return Geometry.from_json(path)
    except ValueError as e:
        raise InputError(str(e)) from None


def _cmd_solve(args) -> int:
    from . import solve

    geometry = load_geometry(args.geometry)
    x = read_columns(args.input, INPUT_COLUMNS[args.command])
    if args.degrees and args.command == "ids":
        x[:, 1:] = np.deg2rad(x[:, 1:])
    fn = solve.ids if args.command == "ids" else solve.fds
    sol = fn(x, geometry, max_steps=args.max_steps)
    write_atomic(args.output, solution_csv(sol, args.degrees))
    failed = int(np.sum(~np.asarray(sol.converged)))
    if failed:
        print(f"rpsjax {args.command}: {failed} of {len(x)} problems did not converge (see the status column)", file=sys.stderr)
    return 0


def _cmd_study(args) -> int:
    from . import study

    study.run_study(args.out, quick=args.quick)
    return 0


def _triple(text, name):
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        raise InputError(f"--{name} must be three comma-separated numbers, got {text!r}") from None
    if len(vals) != 3:
        raise InputError(f"--{name} must be three comma-separated numbers, got {text!r}")
    return np.asarray(vals)


def _cmd_tolerance(args) -> int:
    import json

    from . import tolerance

    geometry = load_geometry(args.geometry)
    if not os.path.exists(args.spec):
        raise InputError(f"{args.spec}: no such file")
    try:
        spec = tolerance.load_tolerance_spec(args.spec)
    except ValueError as e:
        raise InputError(str(e)) from None
    if (args.q is None) == (args.task is None):
        raise InputError("give exactly one of --q (forward) or --task (inverse)")
    kind, x = ("fds", _triple(args.q, "q")) if args.q is not None else ("ids", _triple(args.task, "task"))
    if kind == "ids" and args.degrees:
        x[1:] = np.deg2rad(x[1:])
    rep = tolerance.report(kind, x, geometry, spec, starts=args.starts, steps=args.steps)
    text = json.dumps(rep, indent=1) + "\n"
    if args.output in (None, "-"):
        sys.stdout.write(text)
    else:
        write_atomic(args.output, text)
        wc = rep["worst_case"]
        print(f"{'parameter':>10}  {'contribution (mm)':>18}  {'per unit (m/m or m/rad)':>24}")
        for row in rep["ranking"]:
            print(f"{row['parameter']:>10}  {row['contribution_m'] * 1e3:18.4f}  {row['per_unit']:24.4f}")
        print(f"worst case joint displacement: first order {wc['first_order_m'] * 1e3:.4f} mm, "
              f"nonlinear {wc['nonlinear_m'] * 1e3:.4f} mm; report written to {args.output}")
    return 0 if rep["converged"] else 1


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="rpsjax", description="Kinematics of the 3-RPS parallel manipulator (ideal and extended models).")
    sub = p.add_subparsers(dest="command", required=True)
    for name, what in (("ids", "inverse displacement: z,psi,theta -> pose and joints"), ("fds", "forward displacement: q1,q2,q3 -> pose and joints")):
        s = sub.add_parser(name, help=what, description=what)
        s.add_argument("--geometry", help="geometry JSON (SI units); default: the paper's nominal manipulator")
        s.add_argument("--input", default="-", help=f"CSV with columns {','.join(INPUT_COLUMNS[name])} (default: stdin)")
        s.add_argument("--output", default="-", help="output CSV (default: stdout)")
        s.add_argument("--degrees", action="store_true", help="angle columns in degrees (input and output)")
        s.add_argument("--max-steps", type=int, default=100, help="LM steps allowed per problem")
        s.set_defaults(func=_cmd_solve)
    s = sub.add_parser("tolerance", help="sensitivities, linearised covariance and worst case at one configuration")
    s.add_argument("--spec", required=True, help='tolerance JSON: {"zeta": {"bound": 1e-3}, "r_b_2": {"sigma": 1e-4}, ...} (SI units)')
    s.add_argument("--geometry", help="geometry JSON (SI units); default: the paper's nominal manipulator")
    s.add_argument("--q", help="leg lengths q1,q2,q3 (m): forward problem")
    s.add_argument("--task", help="z,psi,theta (m, rad; deg with --degrees): inverse problem")
    s.add_argument("--degrees", action="store_true", help="--task angles in degrees")
    s.add_argument("--starts", type=int, default=16, help="starts of the nonlinear worst-case search")
    s.add_argument("--steps", type=int, default=100, help="ascent steps of the nonlinear worst-case search")
    s.add_argument("--output", default="-", help="report JSON (default: stdout)")
    s.set_defaults(func=_cmd_tolerance)
    s = sub.add_parser("study", help="reproduce the paper's parametric study (figures, CSV, summary.md)")
    s.add_argument("--out", default="figures", help="output folder (default: figures/)")
    s.add_argument("--quick", action="store_true", help="fewer samples and sweep points (for a smoke test)")
    s.set_defaults(func=_cmd_study)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if getattr(args, "max_steps", 1) < 1:
        print("rpsjax: --max-steps must be at least 1", file=sys.stderr)
        return 2
    try:
        return args.func(args)
    except InputError as e:
        print(f"rpsjax {args.command}: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
