"""The ``rpsjax`` command: CSV/JSON in, CSV/JSON and figures out."""

from __future__ import annotations

import argparse
import csv
import io
import math
import os
import sys

import numpy as np

from ._cache import cache_disabled_by_environment, enable_compilation_cache
from ._files import OutputError, check_writable, json_text, write_text

OUTPUT_COLUMNS = (
    "x",
    "y",
    "z",
    "psi",
    "theta",
    "phi",
    "q1",
    "q2",
    "q3",
    "lambda1",
    "lambda2",
    "lambda3",
    "status",
    "residual",
    "iterations",
    "cond",
)
ANGLE_COLUMNS = {"psi", "theta", "phi", "lambda1", "lambda2", "lambda3"}
INPUT_COLUMNS = {"ids": ("z", "psi", "theta"), "fds": ("q1", "q2", "q3")}


class InputError(Exception):
    """A user mistake in a file or argument: reported in one line, exit status 2."""


def read_columns(path, columns, extra: bool = False):
    """Read the named numeric columns of a CSV file, ``-> (rows, len(columns))`` float64.

    With ``extra``, also the other columns as text, to carry through to an output:
    ``(values, extra_names, extra_rows)``.
    """
    name = "<stdin>" if path in (None, "-") else path
    try:
        if name == "<stdin>":
            text = sys.stdin.read()
        else:
            with open(path, newline="", encoding="utf-8-sig") as f:  # a spreadsheet's byte-order mark is dropped
                text = f.read()
        text = text.removeprefix("\ufeff")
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
    others = [j for j, h in enumerate(header) if h not in columns]
    values, kept = [], []
    for lineno, row in enumerate(rows[1:], start=2):
        if not any(cell.strip() for cell in row):
            continue  # blank line
        kept.append([row[j] if j < len(row) else "" for j in others])
        out = []
        for c, j in zip(columns, index):
            if j >= len(row):
                raise InputError(f"{name}: line {lineno}, column {j + 1} ({c}): missing value")
            try:
                out.append(float(row[j]))
            except ValueError:
                raise InputError(f"{name}: line {lineno}, column {j + 1} ({c}): not a number: {row[j]!r}") from None
        values.append(out)
    if not values:
        raise InputError(f"{name}: no data rows after the header")
    array = np.asarray(values, dtype=np.float64).reshape(-1, len(columns))
    return (array, [header[j] for j in others], kept) if extra else array


def _carried_names(extra_names, taken):
    """The input's other column names as written: ``input_`` in front of a name in ``taken``."""
    return [f"input_{h}" if h in taken else h for h in extra_names]


def solution_csv(solution, degrees: bool, extra_names=(), extra_rows=()) -> str:
    """Format a flat Solution as CSV with :data:`OUTPUT_COLUMNS`, after the input's other columns
    (``extra_names``, one list of cells per row in ``extra_rows``) in their order."""
    cols = {
        **{k: np.asarray(solution.pose[:, i]) for i, k in enumerate(("x", "y", "z", "psi", "theta", "phi"))},
        **{f"q{i + 1}": np.asarray(solution.q[:, i]) for i in range(3)},
        **{f"lambda{i + 1}": np.asarray(solution.lam[:, i]) for i in range(3)},
        "status": np.asarray(solution.status),
        "residual": np.asarray(solution.residual),
        "iterations": np.asarray(solution.iterations),
        "cond": np.asarray(solution.cond),
    }
    if degrees:
        for k in ANGLE_COLUMNS:
            cols[k] = np.rad2deg(cols[k])
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow([*_carried_names(extra_names, OUTPUT_COLUMNS), *OUTPUT_COLUMNS])
    n = len(cols["status"])
    for i in range(n):
        carried = list(extra_rows[i]) if len(extra_names) else []
        w.writerow(
            carried + [int(cols[k][i]) if k in ("status", "iterations") else repr(float(cols[k][i])) for k in OUTPUT_COLUMNS]
        )
    return buf.getvalue()


def _read_json(path, reader):
    """``reader(path)``; a missing or malformed file is an InputError."""
    if not os.path.exists(path):
        raise InputError(f"{path}: no such file")
    try:
        return reader(path)
    except ValueError as e:
        raise InputError(str(e)) from None


def load_geometry(path):
    """The geometry JSON at ``path``, or the nominal manipulator for None."""
    from ._geometry import Geometry

    return Geometry.nominal() if path is None else _read_json(path, Geometry.from_json)


def load_spec(path):
    """The tolerance spec JSON at ``path``; a missing or malformed file is an InputError."""
    from ._tolerance import load_tolerance_spec

    return _read_json(path, load_tolerance_spec)


def tilt_radians(values, degrees: bool, where: str, limit=(math.pi / 2, "pi/2")):
    """psi, theta values (any shape, rows on the first axis) in rad: converted from degrees with
    ``--degrees``, else checked: a 3-RPS platform never tilts beyond pi/2 (``limit``: the bound
    and its name; targets in an instrument's frame go to pi), so larger values are degrees given
    without ``--degrees`` (an InputError naming ``where``). The one angle check of every command."""
    values = np.asarray(values, float)
    if degrees:
        return np.deg2rad(values)
    with np.errstate(invalid="ignore"):
        bad = np.abs(values) > limit[0]
    if bad.any():
        rows = "" if values.ndim < 2 else " row(s) " + _named_rows(np.flatnonzero(bad.any(-1)), limit=5)
        raise InputError(f"{where}{rows}: |psi| or |theta| above {limit[1]} rad: degrees? add --degrees")
    return values


def _known_in_radians(problem, x, degrees: bool, where: str) -> None:
    """The angle columns of known variables ``x (..., 3)`` in rad, in place (checked by :func:`tilt_radians`)."""
    cols = list(problem.known_angles)
    if cols:
        x[..., cols] = tilt_radians(x[..., cols], degrees, where)


def _cmd_solve(args) -> int:
    from . import _solve as solve

    geometry = load_geometry(args.geometry)
    problem = solve.problem(args.command)
    x, extra_names, extra_rows = read_columns(args.input, INPUT_COLUMNS[args.command], extra=True)
    _known_in_radians(problem, x, args.degrees, args.input)
    _warn_rows(args.command, *problem.implausible(x))
    if getattr(args, "all", False):
        return _write_assemblies(args, x, geometry, extra_names, extra_rows)
    sol = problem.solve(x, geometry, max_steps=args.max_steps)
    write_text(args.output, solution_csv(sol, args.degrees, extra_names, extra_rows))
    status = np.asarray(sol.status)
    failed = _report_unsolved(args.command, status, "problems did not converge", "data rows, 1-based; see the status column")
    if len(failed):
        from ._lm import Status

        if np.any(status[failed] == Status.DEGENERATE):
            from ._geometry import FIELD_KINDS

            print(
                f"rpsjax {args.command}: DEGENERATE: two platform or base joints coincide in the geometry; {FIELD_KINDS}",
                file=sys.stderr,
            )
    return 0


def assemblies_csv(asm, q, degrees: bool, extra_names=(), extra_rows=()) -> str:
    """Format flat Assemblies as CSV: one row per solution, ``mode`` (its slot, 0-based; -1 for
    an input row with no assembly, written with NaN and status STATIONARY), ``working`` (1 for
    the solution :func:`rpsjax.fds` returns), ``near_double`` (0/1), then :data:`OUTPUT_COLUMNS`."""
    from ._lm import Status

    pose, lam = np.asarray(asm.pose), np.asarray(asm.lam)
    if degrees:
        pose = np.concatenate([pose[..., :3], np.rad2deg(pose[..., 3:])], -1)
        lam = np.rad2deg(lam)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    first = ("mode", "working", "near_double")
    w.writerow([*_carried_names(extra_names, first + OUTPUT_COLUMNS), *first, *OUTPUT_COLUMNS])
    count, working = np.asarray(asm.count), np.asarray(asm.working)
    fmt = lambda v: repr(float(v))  # noqa: E731
    for i in range(len(count)):
        carried = list(extra_rows[i]) if len(extra_names) else []
        if count[i] == 0:
            w.writerow(
                carried
                + ["-1", "0", "0"]
                + ["nan"] * 6
                + [fmt(v) for v in q[i]]
                + ["nan"] * 3
                + [int(Status.STATIONARY), "nan", "0", "nan"]
            )
            continue
        for m in range(count[i]):
            w.writerow(
                carried
                + [m, int(working[i] == m), int(asm.near_double[i, m])]
                + [fmt(v) for v in pose[i, m]]
                + [fmt(v) for v in q[i]]
                + [fmt(v) for v in lam[i, m]]
                + [int(Status.CONVERGED), fmt(asm.residual[i, m]), int(asm.iterations[i, m]), fmt(asm.cond[i, m])]
            )
    return buf.getvalue()


def _write_assemblies(args, q, geometry, extra_names, extra_rows) -> int:
    from ._assembly import fds_all

    asm = fds_all(q, geometry)
    write_text(args.output, assemblies_csv(asm, q, args.degrees, extra_names, extra_rows))
    finite = np.isfinite(q).all(-1)
    _warn_rows("fds", ~finite, "contain NaN or inf legs (mode -1 in the output)")
    _warn_rows("fds", (np.asarray(asm.count) == 0) & finite, "cannot be assembled: no real solution (mode -1 in the output)")
    _warn_rows("fds", np.any(np.asarray(asm.near_double), -1), "have two assembly modes about to merge (near_double = 1)")
    return 0


def _named_rows(index, ids=None, limit=None) -> str:
    """Data rows (counted from 1) for 0-based indices, with the input's id where it has one;
    with ``limit``, the first ``limit`` and how many more."""
    index = np.asarray(index)
    shown = index if limit is None else index[:limit]
    more = f" and {len(index) - len(shown)} more" if len(index) > len(shown) else ""
    return ", ".join(f"{i + 1}" + (f" ({ids[i]})" if ids is not None else "") for i in shown) + more


def _warn_rows(command, mask, what) -> None:
    """One warning on stderr naming the first data rows (1-based) in ``mask``."""
    rows = np.flatnonzero(mask)
    if len(rows):
        print(f"rpsjax {command}: warning: row(s) {_named_rows(rows, limit=5)} {what}", file=sys.stderr)


def _report_unsolved(command, status, what, note) -> np.ndarray:
    """Name on stderr the first rows whose ``status (N,)`` is not CONVERGED, with their status
    names; returns their indices."""
    from ._lm import Status

    failed = np.flatnonzero(status != 0)
    if len(failed):
        shown = ", ".join(f"{i + 1} ({Status(int(status[i])).name})" for i in failed[:5])
        more = f" and {len(failed) - 5} more" if len(failed) > 5 else ""
        print(f"rpsjax {command}: {len(failed)} of {len(status)} {what}: row(s) {shown}{more} ({note})", file=sys.stderr)
    return failed


def _finite_rows(path, x) -> None:
    """An InputError naming the rows of ``x (N, k)`` read from ``path`` that hold NaN or inf."""
    bad = np.flatnonzero(~np.isfinite(x).all(-1))
    if len(bad):
        raise InputError(f"{path}: row(s) {_named_rows(bad, limit=5)} contain NaN or inf")


def _ids(names, extra):
    """The input's ``id`` column (a list of strings) from :func:`read_columns`' other columns, or None."""
    return [row[names.index("id")] for row in extra] if "id" in names else None


def _header(path):
    """The column names of a CSV file (a byte-order mark dropped)."""
    try:
        with open(path, newline="", encoding="utf-8-sig") as f:
            first = f.readline()
    except OSError as e:
        raise InputError(f"{path}: cannot read: {e.strerror}") from None
    return [h.strip() for h in first.strip().split(",")]


def _targets(text):
    """Targets in {O'}: a CSV with x,y,z or inline ``x,y,z;x,y,z;...`` (m)."""
    if text is None:
        return None
    if os.path.exists(text):
        return read_columns(text, ("x", "y", "z"))
    try:
        t = np.array([[float(v) for v in part.split(",")] for part in text.split(";")])
    except ValueError:
        raise InputError(f"--targets must be a CSV file with x,y,z or x,y,z;x,y,z;... (m), got {text!r}") from None
    if t.ndim != 2 or t.shape[1] != 3:
        raise InputError(f"--targets must be x,y,z triples separated by ';', got {text!r}")
    return t


def _sigma(text, measurement, option="--sigma"):
    if text is None:
        return None
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        raise InputError(f"{option} must be numbers, got {text!r}") from None
    from ._measurements import kind as measurement_kind

    want = measurement_kind(measurement).sigma_count
    if len(vals) != want or not all(v > 0 and math.isfinite(v) for v in vals):
        raise InputError(
            f"{option} must be " + ("position_m,angle_rad" if want == 2 else "one position in m") + f" (> 0), got {text!r}"
        )
    return tuple(vals) if want == 2 else vals[0]


def _measurements(path, measurement, degrees):
    """``q (N, 3)``, readings ``(N, 6)`` or ``(N, K, 3)`` and the ``id`` column (or None) of a
    measurement CSV; unusable rows are an InputError naming them."""
    from ._calibration import reading_problems
    from ._measurements import kind as measurement_kind

    kind = measurement_kind(measurement)
    try:
        cols = ("q1", "q2", "q3") + kind.csv_columns(_header(path))
    except ValueError as e:
        raise InputError(f"{path}: line 1: {e}") from None
    data, names, extra = read_columns(path, cols, extra=True)
    ids = _ids(names, extra)
    q, measured = data[:, :3], kind.from_columns(data[:, 3:], degrees)
    for rows, what in reading_problems(q, measured, measurement):
        if rows.any():
            hint = " (or --degrees)" if "degrees" in what else ""
            raise InputError(f"{path}: row(s) {_named_rows(np.flatnonzero(rows), ids)} {what}{hint}")
    return q, measured, ids


def _load_frames(path):
    """The frames JSON at ``path``, or None (estimate them, or the identity)."""
    from ._frames import Frames

    return None if path is None else _read_json(path, Frames.from_json)


def _prior(text):
    """``--prior``: "paper" (the paper's error box), "none", or a tolerance spec JSON file."""
    from ._tolerance import PAPER_SPEC

    if text == "paper":
        return PAPER_SPEC
    return None if text == "none" else load_spec(text)


def _write_calibration(args, res, rep, ids) -> None:
    """The identified model (``--output``) and, with ``--report``, the report's files."""
    from . import _calibration as calibration

    identified = {
        "geometry": res.geometry.to_dict(),
        "frames": {"base": np.asarray(res.frames.base).tolist(), "platform": np.asarray(res.frames.platform).tolist()},
    }
    if res.targets is not None:
        identified["targets"] = np.asarray(res.targets).tolist()
    identified["calibration"] = {
        k: rep[k] for k in ("status", "iterations", "rms_before", "rms_after", "prior", "undetermined_parameters")
    }
    write_text(args.output, json_text(identified, indent=1))
    if args.report:
        write_text(os.path.join(args.report, "report.json"), json_text(rep, indent=1))
        write_text(os.path.join(args.report, "report.md"), calibration.report_markdown(rep))
        write_text(os.path.join(args.report, "residuals.csv"), calibration_residuals_csv(res, ids))
        from . import plots  # (matplotlib: imported only for a report)

        plots.calibration_residuals(res, os.path.join(args.report, "residuals.png"))
        plots.singular_values(res.identifiability, os.path.join(args.report, "singular_values.png"))


def _tell_calibration(args, res, rep, ids, caught) -> None:
    """The summary line, the warnings ``caught``, the outliers and the unusable rows, on stderr."""
    from . import _calibration as calibration

    before, after = rep["rms_before"], rep["rms_after"]
    angle = (
        f", angle {before['angle_rad'] * 1e3:.4g} -> {after['angle_rad'] * 1e3:.4g} mrad"
        if before["angle_rad"] is not None
        else ""
    )
    print(
        f"rpsjax calibrate: {'converged' if rep['status'] == 0 else 'NOT converged'} in {rep['iterations']} iterations; "
        f"RMS per component, position {before['position_m'] * 1e3:.4g} -> {after['position_m'] * 1e3:.4g} mm{angle}; "
        f"{int(res.free.sum())} parameters identified, "
        + (
            "with the prior " + ("(" + args.prior + ")" if args.prior != "paper" else "(the paper's error box)")
            if rep["prior"]
            else "no prior"
        )
        + f"; wrote {args.output}"
        + (f" and {args.report}/" if args.report else ""),
        file=sys.stderr,
    )
    for w in caught:
        if "0-based rows" not in str(w.message):  # (the outliers are named below, as the input counts rows)
            print(f"rpsjax calibrate: warning: {w.message}", file=sys.stderr)
    if rep["outlier_rows"]:
        other = rep["rms_after_other_rows"]["position_m"]
        clean = f"; RMS position of the other rows {other * 1e3:.4g} mm" if other is not None else ""
        switched = (
            "; refitted with the Huber loss (--loss linear keeps the linear fit)" if args.loss == "auto" and res.robust else ""
        )
        print(
            f"rpsjax calibrate: {len(rep['outlier_rows'])} outlier row(s), beyond {calibration.OUTLIER_SIGMAS:g} sigma: "
            f"{_named_rows(np.flatnonzero(res.outliers), ids)}{switched}{clean}",
            file=sys.stderr,
        )
    if not res.reachable.all():
        print(
            f"rpsjax calibrate: row(s) {_named_rows(np.flatnonzero(~res.reachable), ids)} could not be assembled "
            "by the model and were not used",
            file=sys.stderr,
        )


def _cmd_calibrate(args) -> int:
    import warnings

    from . import _calibration as calibration

    nominal = load_geometry(args.geometry)
    frames = _load_frames(args.frames)
    q, measured, ids = _measurements(args.measurements, args.measurement, args.degrees)
    targets = _targets(args.targets)
    if targets is not None and measured.ndim == 3 and len(targets) != measured.shape[1]:
        raise InputError(f"--targets has {len(targets)} targets but {args.measurements} has {measured.shape[1]}")
    free = None if args.free is None else [f.strip() for f in args.free.split(",")]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            res = calibration.calibrate(
                q,
                measured,
                nominal,
                frames,
                measurement=args.measurement,
                targets=targets,
                free=free,
                sigma=_sigma(args.sigma, args.measurement),
                prior=_prior(args.prior),
                loss=args.loss,
                max_steps=args.max_steps,
            )
        except ValueError as e:
            raise InputError(str(e)) from None
    rep = calibration.report(res, ids=ids)
    _write_calibration(args, res, rep, ids)
    _tell_calibration(args, res, rep, ids, caught)
    return 0 if rep["status"] == 0 else 1


def calibration_residuals_csv(res, ids=None) -> str:
    """One row per measurement (data rows counted from 1, and the input's ``id`` where it has
    one): reachability, outlier flag, residuals before and after (m; the orientation error as a
    rotation vector in {W}, rad)."""
    m = res.residuals.shape[-1]
    names = ["x", "y", "z", "rot_x", "rot_y", "rot_z"] if m == 6 else [f"t{k // 3 + 1}_{'xyz'[k % 3]}" for k in range(m)]
    unit = lambda n: "rad" if n.startswith("rot") else "m"  # noqa: E731
    header = (
        ["row"]
        + (["id"] if ids is not None else [])
        + ["reachable", "outlier"]
        + [f"before_{n}_{unit(n)}" for n in names]
        + [f"after_{n}_{unit(n)}" for n in names]
    )
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for i in range(len(res.residuals)):
        w.writerow(
            [i + 1]
            + ([ids[i]] if ids is not None else [])
            + [int(res.reachable[i]), int(res.outliers[i])]
            + [repr(float(x)) for x in res.residuals_before[i]]
            + [repr(float(x)) for x in res.residuals[i]]
        )
    return buf.getvalue()


def _cmd_identifiability(args) -> int:
    from . import _calibration as calibration

    geometry = load_geometry(args.geometry)
    frames = _load_frames(args.frames)
    q = read_columns(args.q, ("q1", "q2", "q3"))
    try:
        ident = calibration.identifiability(q, geometry, frames, measurement=args.measurement, targets=_targets(args.targets))
    except ValueError as e:
        raise InputError(str(e)) from None
    rep = calibration.identifiability_report(ident)
    if args.output:
        write_text(args.output, json_text(rep, indent=1))
    if args.plot:
        from . import plots

        plots.singular_values(ident, args.plot)
    idx = ", ".join(f"{k} {v:.4g}" for k, v in ident.indices.items())
    print(
        f"rank {ident.rank} of {len(ident.names)} parameters from {len(q)} {args.measurement} measurements "
        f"(singular values above {ident.threshold:g} of the largest; angles scaled by {ident.length:g} m/rad)"
    )
    print(f"observability of the identifiable subset: {idx}")
    print("not identifiable (each: a combination the measurements cannot see, scaled units):")
    for d in ident.null_directions:
        print("  " + " ".join(f"{c:+.3f} {n}" for n, c in d[:8]) + (" ..." if len(d) > 8 else ""))
    print("suggested identifiable subset: " + ",".join(ident.identifiable))
    return 0


def _run_settings(args, out: str | None = None):
    """The :class:`rpsjax.RunSettings` of a study command's ``--out`` (or ``out``), ``--resume``,
    ``--overwrite``, ``--progress``, ``--checkpoint-every`` and ``--chunk``."""
    from ._runs import RunSettings

    return RunSettings(
        out=args.out if out is None else out,
        resume=args.resume,
        overwrite=args.overwrite,
        progress=getattr(args, "progress", None),
        checkpoint_every=getattr(args, "checkpoint_every", 2.0),
        chunk=args.chunk,
    )


def _cmd_calibration_study(args) -> int:
    from . import _calibration as cs
    from . import _monte_carlo as mc
    from . import plots

    nominal = load_geometry(args.geometry)
    spec = load_spec(args.spec)
    frames = _load_frames(args.frames)
    q = read_columns(args.q, ("q1", "q2", "q3"))
    if args.validation is not None and args.grid is not None:
        raise InputError("give --validation or --grid, not both")
    axes = validation = task = None
    if args.validation is not None:
        validation = read_columns(args.validation, ("q1", "q2", "q3"))
    elif args.grid is not None:
        from . import _solve as solve

        axes = _grid(args.grid, args.degrees)
        task = mc.workspace_grid(*axes)
        validation = np.asarray(solve.ids(task, nominal).q)
    noise = _sigma(args.noise, args.measurement, "--noise")
    if args.samples < 1 or (args.chunk is not None and args.chunk < 1):
        raise InputError("--samples and --chunk must be at least 1")
    free = None if args.free is None else [f.strip() for f in args.free.split(",")]
    try:
        res = cs.calibration_study(
            spec,
            nominal,
            q,
            noise=noise,
            samples=args.samples,
            measurement=args.measurement,
            seed=args.seed,
            validation=validation,
            frames=frames,
            targets=_targets(args.targets),
            free=free,
            max_steps=args.max_steps,
            prior=_prior(args.prior),
            run=_run_settings(args),
        )
    except ValueError as e:
        raise InputError(str(e)) from None
    if task is not None:
        res = res._replace(validation_task=task)
    write_text(os.path.join(args.out, "results.csv"), cs.results_csv(res))
    plots.calibration_study_errors(res, os.path.join(args.out, "errors_over_validation.png"))
    if axes is not None:
        plots.percentile_map(
            res,
            axes,
            os.path.join(args.out, "percentile_map.png"),
            title=f"Joint error after calibration over the workspace, {res.used:,} calibrations",
        )
    qi = cs.QUANTITIES.index
    print(
        f"rpsjax calibration-study: {res.used:,} of {res.samples:,} calibrations used; after calibration, over "
        f"{len(res.validation)} validation configurations: position error p95 "
        f"{np.nanmax(res.percentiles[2, :, qi('position')]) * 1e3:.4g} mm (worst configuration), joint metric p95 "
        f"{np.nanmax(res.percentiles[2, :, qi('joints')]) * 1e3:.4g} mm; residual RMS {res.rms_mean[0] * 1e6:.3g} um; "
        f"wrote {args.out}/",
        file=sys.stderr,
    )
    return 0


def _bounds(text, degrees):
    """``q=lo:hi`` or ``z=lo:hi,psi=lo:hi,theta=lo:hi`` -> the bounds dict of design_calibration."""
    out = {}
    for part in text.split(","):
        try:
            key, rng = part.split("=")
            lo, hi = (float(v) for v in rng.split(":"))
        except ValueError:
            raise InputError(f"--bounds must be q=lo:hi or z=lo:hi,psi=lo:hi,theta=lo:hi, got {text!r}") from None
        pair = (lo, hi)
        out[key.strip()] = (
            tuple(tilt_radians(pair, degrees, f"--bounds {key.strip()}")) if key.strip() in ("psi", "theta") else pair
        )
    return out


def _cmd_design_calibration(args) -> int:

    from . import _calibration as cd

    nominal = load_geometry(args.geometry)
    frames = _load_frames(args.frames)
    bounds = None if args.bounds is None else _bounds(args.bounds, args.degrees)
    try:
        d = cd.design_calibration(
            nominal,
            frames,
            args.n,
            bounds=bounds,
            index=args.index,
            starts=args.starts,
            steps=args.steps,
            seed=args.seed,
            measurement=args.measurement,
            targets=_targets(args.targets),
        )
    except ValueError as e:
        raise InputError(str(e)) from None
    from . import _solve as solve

    task = d.task if d.task is not None else np.asarray(solve.fds(d.q, nominal).pose)[:, 2:5]
    angle = 180.0 / math.pi if args.degrees else 1.0
    unit = "deg" if args.degrees else "rad"
    lines = [f"q1,q2,q3,z,psi_{unit},theta_{unit}"] + [
        ",".join(repr(float(v)) for v in (*d.q[i], task[i, 0], task[i, 1] * angle, task[i, 2] * angle)) for i in range(len(d.q))
    ]
    write_text(args.output, "\n".join(lines) + "\n")
    if args.report:
        rep = {
            "index": d.index_name,
            "value": d.index,
            "indices": d.indices,
            "start_values": d.start_index.tolist(),
            "final_values": d.final_index.tolist(),
            "free": list(d.free),
            "n": len(d.q),
            "bounds": bounds,
        }
        write_text(args.report, json_text(rep, indent=1))
    print(
        f"rpsjax design-calibration: {d.index_name} {d.index:.4g} (random starts: {np.min(d.start_index):.4g} to "
        f"{np.max(d.start_index):.4g}); {len(d.q)} configurations written to {args.output}",
        file=sys.stderr,
    )
    return 0


COMPENSATION_COLUMNS = (
    "q1",
    "q2",
    "q3",
    "tool_x",
    "tool_y",
    "tool_z",
    "tool_psi",
    "tool_theta",
    "tool_phi",
    "status",
    "residual",
    "iterations",
    "cond",
)


def _tool(path):
    """``--tool``: a JSON list of 6 numbers or ``{"tool": [6 numbers]}``, the pose of {T} in {O'} (m, rad)."""
    import json

    if not os.path.exists(path):
        raise InputError(f"{path}: no such file")
    try:
        with open(path) as f:
            data = json.load(f)
    except json.JSONDecodeError as e:
        raise InputError(f"{path}: line {e.lineno} column {e.colno}: invalid JSON: {e.msg}") from None
    value = data.get("tool") if isinstance(data, dict) else data
    if not (
        isinstance(value, list)
        and len(value) == 6
        and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value)
    ):
        raise InputError(
            f"{path}: 'tool' must be 6 finite numbers x, y, z (m), psi, theta, phi (rad) of {{T}} in {{O'}}, "
            f"got {json.dumps(value)}"
        )
    return np.asarray(value, float)


def _cmd_compensate(args) -> int:
    from ._compensation import compensate, compensate_path, path_problems

    geometry = load_geometry(args.identified)
    frames = _load_frames(args.identified)
    tool = None if args.tool is None else _tool(args.tool)
    x, extra_names, extra_rows = read_columns(args.targets, ("z", "psi", "theta"), extra=True)
    _finite_rows(args.targets, x)
    x[:, 1:] = tilt_radians(x[:, 1:], args.degrees, args.targets, limit=(math.pi, "pi"))
    if args.path:
        c = compensate_path(x, geometry, frames, tool=tool, max_steps=args.max_steps)
        for i, why in path_problems(c, args.near_singular)[:10]:
            print(f"rpsjax compensate: path row {i + 1}: {why}", file=sys.stderr)
    else:
        c = compensate(x, geometry, frames, tool=tool, max_steps=args.max_steps)
    tool_w = np.asarray(c.tool)
    if args.degrees:
        tool_w = np.concatenate([tool_w[:, :3], np.rad2deg(tool_w[:, 3:])], -1)
    unit = "deg" if args.degrees else "rad"
    header = [f"{n}_m" for n in COMPENSATION_COLUMNS[:6]] + [f"{n}_{unit}" for n in COMPENSATION_COLUMNS[6:9]]
    header += ["status", "residual_m", "iterations", "cond"]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow([*_carried_names(extra_names, header), *header])
    status = np.asarray(c.status)
    for i in range(len(x)):
        carried = list(extra_rows[i]) if len(extra_names) else []
        w.writerow(
            carried
            + [repr(float(v)) for v in (*np.asarray(c.q)[i], *tool_w[i])]
            + [int(status[i]), repr(float(c.residual[i])), int(c.iterations[i]), repr(float(c.cond[i]))]
        )
    write_text(args.output, buf.getvalue())
    failed = _report_unsolved("compensate", status, "targets have no commands", "see the status column")
    return 0 if not len(failed) else 1


def _cmd_verify(args) -> int:
    t, extra_names, extra_rows = read_columns(args.targets, ("z", "psi", "theta"), extra=True)
    m = read_columns(args.measured, ("z", "psi", "theta"))
    if len(m) != len(t):
        raise InputError(
            f"{args.measured}: {len(m)} data rows, but {args.targets} has {len(t)}: one measurement per target, in order"
        )
    for path, x in ((args.targets, t), (args.measured, m)):
        _finite_rows(path, x)
        x[:, 1:] = tilt_radians(x[:, 1:], args.degrees, path, limit=(math.pi, "pi"))
    err = m - t
    tilt = np.max(np.abs(err[:, 1:]), -1)
    header = ["dz_m", "dpsi_rad", "dtheta_rad", "tilt_rad"]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow([*_carried_names(extra_names, header), *header])
    for i in range(len(t)):
        w.writerow((list(extra_rows[i]) if len(extra_names) else []) + [repr(float(v)) for v in (*err[i], tilt[i])])
    write_text(args.output, buf.getvalue())
    stats = lambda a: f"median {np.median(a):.3g}, 95 % {np.percentile(a, 95):.3g}, max {np.max(a):.3g}"  # noqa: E731
    print(
        f"rpsjax verify: {len(t)} targets: |dz| (m) {stats(np.abs(err[:, 0]))}; tilt max(|dpsi|, |dtheta|) (rad) {stats(tilt)}",
        file=sys.stderr,
    )
    return 0


def _grid_axes(text, degrees):
    """``z0:z1:n,psi0:psi1:n,theta0:theta1:n`` as three increasing 1-D axes (m, rad)."""
    parts = text.split(",")
    axes = []
    for name, part in zip(("z", "psi", "theta"), parts):
        bits = part.split(":")
        try:
            lo, hi, n = float(bits[0]), float(bits[1]), int(bits[2])
            if len(bits) != 3 or n < 1 or not (hi > lo or n == 1):
                raise ValueError
        except (ValueError, IndexError):
            raise InputError(f"--grid: {name} must be lo:hi:n with lo < hi and n >= 1, got {part!r}") from None
        axes.append(np.linspace(lo, hi, n))
    if len(parts) != 3:
        raise InputError(f"--grid must be z0:z1:n,psi0:psi1:n,theta0:theta1:n, got {text!r}")
    axes[1:] = [tilt_radians(a, degrees, "--grid") for a in axes[1:]]
    return axes


def _cmd_workspace(args) -> int:
    from . import plots
    from ._limits import Limits
    from ._workspaces import points_csv, summary, workspace, workspace_study

    geometry = load_geometry(args.geometry)
    limits = _read_json(args.limits, Limits.from_json)
    axes = _grid_axes(args.grid, args.degrees)
    if (args.spec is None) != (args.samples is None):
        raise InputError("--spec and --samples go together (the tolerance-aware workspace)")
    if args.spec is None and (args.resume or args.overwrite or args.chunk is not None):
        raise InputError("--chunk, --resume and --overwrite are for a study (--spec and --samples)")
    study = None
    if args.spec is not None:
        try:
            study = workspace_study(
                load_spec(args.spec),
                geometry,
                limits,
                *axes,
                samples=args.samples,
                seed=args.seed,
                commands=args.commands,
                p=args.p,
                threshold=args.threshold,
                run=_run_settings(args),
            )
        except ValueError as e:
            raise InputError(str(e)) from None
        w = study.nominal
    else:
        w = workspace(geometry, limits, *axes, threshold=args.threshold)
    os.makedirs(args.out, exist_ok=True)
    write_text(os.path.join(args.out, "workspace.json"), json_text(summary(w, limits, study), indent=1))
    write_text(os.path.join(args.out, "workspace.csv"), points_csv(w, study))
    plots.workspace_slices(w, os.path.join(args.out, "workspace.png"), study=study)
    reached = (
        ""
        if study is None
        else (
            f"; {int(study.reached.sum())} reached by {100 * study.p:g} % of {study.samples} "
            f"sampled machines ({study.volume:.4g} m rad^2)"
        )
    )
    print(
        f"rpsjax workspace: {int(w.reachable.sum())} of {len(w.tasks)} points reachable ({w.volume:.4g} m rad^2), "
        f"{int(w.connected.sum())} in the singularity-free region of the home point ({w.free_volume:.4g} m rad^2)"
        f"{reached}; {args.out}/workspace.json, workspace.csv, workspace.png",
        file=sys.stderr,
    )
    return 0


def _cmd_check_path(args) -> int:
    from ._limits import Limits
    from ._workspaces import check_path

    geometry = load_geometry(args.geometry)
    limits = _read_json(args.limits, Limits.from_json)
    x, extra_names, extra_rows = read_columns(args.path, ("z", "psi", "theta"), extra=True)
    _finite_rows(args.path, x)
    x[:, 1:] = tilt_radians(x[:, 1:], args.degrees, args.path)
    c = check_path(geometry, limits, x, threshold=args.threshold)
    reasons: dict = {}
    for k, why in c.problems:
        reasons.setdefault(k, []).append(why)
    header = ["status", "inside", "binding_limit", "binding_margin", "inverse_cond_ids", "inverse_cond_direct", "problem"]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow([*_carried_names(extra_names, header), *header])
    for k in range(len(x)):
        w.writerow(
            (list(extra_rows[k]) if len(extra_names) else [])
            + [
                int(c.solution.status[k]),
                int(bool(c.limits.inside[k])),
                *c.limits.binding_cells(k),
                repr(float(c.inverse[k])),
                repr(float(c.direct[k])),
                "; ".join(reasons.get(k, [])),
            ]
        )
    write_text(args.output, buf.getvalue())
    if c.first >= 0:
        print(f"rpsjax check-path: row {c.first + 1} {c.reason} ({len(reasons)} rows need attention)", file=sys.stderr)
        return 1
    print(f"rpsjax check-path: all {len(x)} rows inside the workspace, away from singularity, in one mode", file=sys.stderr)
    return 0


def _cmd_study(args) -> int:
    from . import plots

    plots.run_study(args.out, quick=args.quick)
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
    from . import _solve as solve
    from . import _tolerance as tolerance

    geometry = load_geometry(args.geometry)
    spec = load_spec(args.spec)
    if (args.q is None) == (args.task is None):
        raise InputError("give exactly one of --q (forward) or --task (inverse)")
    if args.starts < 1 or args.steps < 0:
        raise InputError(f"--starts must be at least 1 and --steps at least 0, got {args.starts} and {args.steps}")
    problem = solve.FDS if args.q is not None else solve.IDS
    kind, x = problem.name, _triple(args.q if args.q is not None else args.task, problem.known)
    _known_in_radians(problem, x, args.degrees, "--task")
    _check_assembles(problem, x, geometry)
    factors = _factors(args.shrink) if args.shrink else []
    rep = tolerance.report(kind, x, geometry, spec, starts=args.starts, steps=args.steps)
    if args.shrink:
        from . import plots

        cases = [tolerance.worst_case(kind, x, geometry, spec.scaled(f), starts=args.starts, steps=args.steps) for f in factors]
        rep["shrink"] = [
            {"factor": f, "first_order_m": w.first_order, "nonlinear_m": w.nonlinear, "ratio": w.nonlinear / w.first_order}
            for f, w in zip(factors, cases)
        ]
        if args.plot:
            plots.worst_case_ratio(rep["shrink"], args.plot)
    text = json_text(rep, indent=1)
    if args.output in (None, "-"):
        sys.stdout.write(text)
    else:
        write_text(args.output, text)
        worst = rep["worst_case"]
        print(f"{'parameter':>10}  {'contribution (mm)':>18}  {'per unit (m/m or m/rad)':>24}   (box: bound, or 3 sigma)")
        for row in rep["ranking"]:
            print(f"{row['parameter']:>10}  {row['contribution_m'] * 1e3:18.4f}  {row['per_unit']:24.4f}")
        print(
            f"worst case joint displacement: first order {worst['first_order_m'] * 1e3:.4f} mm, "
            f"nonlinear {worst['nonlinear_m'] * 1e3:.4f} mm; report written to {args.output}"
        )
    return 0 if rep["converged"] else 1


def _check_assembles(problem, x, geometry) -> None:
    """An InputError naming the status when the nominal problem at ``x (3,)`` has no solution."""
    from ._lm import Status

    status = int(np.asarray(problem.solve(x[None], geometry).status)[0])
    if status != Status.CONVERGED:
        raise InputError(
            f"--{problem.known} {','.join(f'{v:g}' for v in x)}: {problem.no_solution} "
            f"by this geometry (status {Status(status).name}); nothing to tolerance"
        )


def _factors(text):
    """``--shrink``: comma-separated factors, each > 0."""
    try:
        factors = [float(f) for f in text.split(",")]
    except ValueError:
        raise InputError(f"--shrink must be comma-separated numbers, got {text!r}") from None
    if not all(f > 0 and math.isfinite(f) for f in factors):
        raise InputError(f"--shrink factors must be finite and > 0, got {text!r}")
    return factors


def _configurations(text, columns, name):
    """A CSV file with ``columns`` (and maybe an ``id`` column), or one inline triple ``a,b,c``:
    ``(C, 3)`` and the ids (or None)."""
    if os.path.exists(text):
        x, names, extra = read_columns(text, columns, extra=True)
        _finite_rows(text, x)
        return x, _ids(names, extra)
    try:
        return _triple(text, name)[None], None
    except InputError:
        raise InputError(f"--{name}: {text!r} is neither a CSV file nor three comma-separated numbers") from None


def _grid(text, degrees):
    """``lo:hi:n,lo:hi:n,lo:hi:n`` for z, psi, theta -> the three axes."""
    parts = text.split(",")
    if len(parts) != 3:
        raise InputError(f"--grid must be z0:z1:nz,psi0:psi1:npsi,theta0:theta1:ntheta, got {text!r}")
    axes = []
    for part, label in zip(parts, ("z", "psi", "theta")):
        try:
            lo, hi, n = part.split(":")
            lo, hi, n = float(lo), float(hi), int(n)
        except ValueError:
            raise InputError(f"--grid: {label} must be lo:hi:n, got {part!r}") from None
        if n < 1:
            raise InputError(f"--grid: {label} needs n >= 1, got {n}")
        axis = np.linspace(lo, hi, n)
        axes.append(axis if label == "z" else tilt_radians(axis, degrees, f"--grid {label}"))
    return axes


def _cmd_montecarlo(args) -> int:

    from . import _monte_carlo as mc
    from . import plots

    geometry = load_geometry(args.geometry)
    spec = load_spec(args.spec)
    if sum(a is not None for a in (args.q, args.task, args.grid)) != 1:
        raise InputError("give exactly one of --q, --task or --grid")
    axes = ids = None
    if args.q is not None:
        q, ids = _configurations(args.q, INPUT_COLUMNS["fds"], "q")
        where = {"q": q}
    elif args.task is not None:
        task, ids = _configurations(args.task, INPUT_COLUMNS["ids"], "task")
        task[:, 1:] = tilt_radians(task[:, 1:], args.degrees, f"--task {args.task}")
        where = {"task": task}
    else:
        axes = _grid(args.grid, args.degrees)
        where = {"task": mc.workspace_grid(*axes)}
    kind = args.kind or ("ids" if args.task is not None else "fds")
    if args.samples < 1 or (args.chunk is not None and args.chunk < 1):
        raise InputError("--samples and --chunk must be at least 1")
    scales = [1.0] if args.scales is None else [float(s) for s in args.scales.split(",")]
    results = []
    for factor in scales:
        out = args.out if args.scales is None else os.path.join(args.out, f"scale_{factor:g}")
        try:
            res = mc.montecarlo(
                spec,
                geometry,
                kind=kind,
                samples=args.samples,
                seed=args.seed,
                scale=factor,
                keep_samples=args.keep_samples,
                max_steps=args.max_steps,
                run=_run_settings(args, out),
                **where,
            )
        except ValueError as e:
            raise InputError(str(e)) from None
        plots.montecarlo_histograms(res, os.path.join(out, "histograms.png"))
        if axes is not None:
            plots.percentile_map(res, axes, os.path.join(out, "percentile_map.png"))
        write_text(os.path.join(out, "results.csv"), mc.results_csv(res, degrees=args.degrees, ids=ids))
        results.append(res)
        bad = int(np.sum(res.reference_status != 0))
        if bad:
            print(
                f"rpsjax montecarlo: {bad} configuration(s) have no nominal solution; their statistics are empty", file=sys.stderr
            )
        worst = int(np.argmax(res.percentiles[2, :, -1])) if np.any(res.count) else 0
        print(
            f"scale {factor:g}: {res.samples:,} samples x {len(res.x)} configurations, converged "
            f"{np.sum(res.count) / (res.samples * len(res.x)):.4%}; joint error p95 "
            f"{np.nanmax(res.percentiles[2, :, -1]) * 1e3:.4f} mm (row {worst + 1}), "
            f"max {np.max(res.max[:, -1]) * 1e3:.4f} mm; wrote {out}/"
        )
    if args.scales is not None:
        plots.linear_gap(scales, results, os.path.join(args.out, "linear_vs_sampled.png"))
        write_text(
            os.path.join(args.out, "linear_vs_sampled.json"),
            json_text({"scales": scales, "std_ratio": [np.nanmedian(r.std / r.linear_std, -1).tolist() for r in results]}),
        )
    return 0


def _measurement_arguments(s, starting, frames_default) -> None:
    """--geometry, --frames, --measurement and --targets of the calibration commands."""
    s.add_argument(
        "--geometry",
        help=f"{starting}geometry JSON; default: the paper's nominal manipulator "
        "(r_b = 1 m, r_p = 0.5 m, branches at 0/120/240 deg)",
    )
    s.add_argument("--frames", help=f'{starting}frames JSON {{"base": [6], "platform": [6]}} (m, rad); default: {frames_default}')
    s.add_argument(
        "--measurement", choices=("pose", "points"), default="pose", help="what the instrument measures (default: pose)"
    )
    s.add_argument("--targets", help=f"points: {starting}target positions in {{O'}}, a CSV with x,y,z or x,y,z;x,y,z;... (m)")


NOMINAL_NUMBERS = "(r_b = 1 m, r_p = 0.5 m, branches at 0/120/240 deg, zero errors)"
PRIOR_HELP = (
    "what is known of the errors before measuring: 'paper' (the paper's error box, +-2.5 deg and +-1.3 mm, "
    "the default), a tolerance spec JSON (as for 'rpsjax tolerance'), or 'none' (plain least squares)"
)


def build_parser() -> argparse.ArgumentParser:
    from . import __version__

    p = argparse.ArgumentParser(
        prog="rpsjax", description="Kinematics of the 3-RPS parallel manipulator (ideal and extended models)."
    )
    p.add_argument("--version", action="version", version=f"rpsjax {__version__}")
    p.add_argument(
        "--no-cache",
        action="store_true",
        help="do not keep compiled solvers between runs (default: kept in $RPSJAX_CACHE_DIR or "
        "~/.cache/rpsjax/xla; RPSJAX_NO_CACHE=1 also turns it off)",
    )
    sub = p.add_subparsers(dest="command", required=True)
    solves = {}
    for name, what in (
        ("ids", "inverse displacement: z,psi,theta -> pose and joints"),
        ("fds", "forward displacement: q1,q2,q3 -> pose and joints"),
    ):
        s = solves[name] = sub.add_parser(name, help=what, description=what)
        s.add_argument("--geometry", help="geometry JSON (SI units); default: the paper's nominal manipulator " + NOMINAL_NUMBERS)
        s.add_argument("--input", default="-", help=f"CSV with columns {','.join(INPUT_COLUMNS[name])} (default: stdin)")
        s.add_argument("--output", default="-", help="output CSV (default: stdout)")
        s.add_argument("--degrees", action="store_true", help="angle columns in degrees (input and output)")
        s.add_argument("--max-steps", type=int, default=100, help="LM steps allowed per problem")
        s.set_defaults(func=_cmd_solve)
    solves["fds"].add_argument(
        "--all",
        action="store_true",
        help="every assembly mode: one output row per real solution, with mode, working and near_double columns",
    )
    what = "sensitivities, linearised covariance and worst case at one configuration"
    s = sub.add_parser("tolerance", help=what, description=what[0].upper() + what[1:] + ".")
    s.add_argument(
        "--spec", required=True, help='tolerance JSON: {"zeta": {"bound": 1e-3}, "r_b_2": {"sigma": 1e-4}, ...} (SI units)'
    )
    s.add_argument("--geometry", help="geometry JSON (SI units); default: the paper's nominal manipulator " + NOMINAL_NUMBERS)
    s.add_argument("--q", help="leg lengths q1,q2,q3 (m): forward problem")
    s.add_argument("--task", help="z,psi,theta (m, rad; deg with --degrees): inverse problem")
    s.add_argument("--degrees", action="store_true", help="--task angles in degrees")
    s.add_argument("--starts", type=int, default=16, help="starts of the nonlinear worst-case search")
    s.add_argument("--steps", type=int, default=100, help="ascent steps of the nonlinear worst-case search")
    s.add_argument("--shrink", help="also the worst cases of the box scaled by these factors (e.g. 1,0.1,0.01)")
    s.add_argument("--plot", help="with --shrink: figure of nonlinear / first-order worst case against the factor")
    s.add_argument("--output", default="-", help="report JSON (default: stdout)")
    s.set_defaults(func=_cmd_tolerance)
    what = "sampled error distribution at configurations or over a workspace grid"
    s = sub.add_parser("montecarlo", help=what, description=what[0].upper() + what[1:] + ".")
    s.add_argument("--spec", required=True, help="tolerance JSON (as for 'rpsjax tolerance'): sigma -> normal, bound -> uniform")
    s.add_argument(
        "--geometry", help="nominal geometry JSON (SI units); default: the paper's nominal manipulator " + NOMINAL_NUMBERS
    )
    s.add_argument("--q", help="leg variables: a CSV with q1,q2,q3 or one triple a,b,c (FDS)")
    s.add_argument("--task", help="z,psi,theta: a CSV or one triple (IDS; with --kind fds, legs commanded by the nominal IDS)")
    s.add_argument(
        "--grid", help="workspace grid z0:z1:nz,psi0:psi1:npsi,theta0:theta1:ntheta (legs commanded by the nominal IDS)"
    )
    s.add_argument("--kind", choices=("fds", "ids"), help="solve per sample (default: fds for --q and --grid, ids for --task)")
    s.add_argument(
        "--degrees", action="store_true", help="psi, theta of --task / --grid, and every angle in results.csv, in degrees"
    )
    s.add_argument("--samples", type=int, required=True, help="error sets to draw")
    s.add_argument(
        "--seed", type=int, default=0, help="seed of the error-set draws: the same seed gives the same samples (default: 0)"
    )
    s.add_argument("--chunk", type=int, help="samples per chunk (default: about 65,536 solves)")
    s.add_argument("--out", required=True, help="output folder: results.json, results.csv, figures, checkpoint")
    s.add_argument("--resume", action="store_true", help="continue the run checkpointed in --out")
    s.add_argument("--overwrite", action="store_true", help="start again in an --out that holds a run (its checkpoint goes)")
    s.add_argument("--keep-samples", action="store_true", help="also write every sample (--out/samples/chunk_*.npz)")
    s.add_argument("--scales", help="run at these multiples of the spec (e.g. 0.25,1,4) and plot sampled vs linear std")
    s.add_argument("--checkpoint-every", type=float, default=2.0, help="seconds between checkpoints")
    s.add_argument(
        "--progress", action=argparse.BooleanOptionalAction, default=None, help="progress bar (default: on a terminal)"
    )
    s.add_argument("--max-steps", type=int, default=100, help="LM steps allowed per problem")
    s.set_defaults(func=_cmd_montecarlo)
    s = sub.add_parser(
        "calibrate",
        help="identify the geometry and measurement frames from measurements",
        description="Identify a manipulator's errors and the instrument's frames from measured poses or target points.",
    )
    s.add_argument(
        "--measurements",
        required=True,
        help="CSV: q1,q2,q3,x,y,z,psi,theta,phi (pose) or q1,q2,q3,t1_x,t1_y,t1_z,... (points); m, rad",
    )
    _measurement_arguments(s, "starting ", "estimated from the data")
    s.add_argument(
        "--sigma",
        help="measurement standard deviation: position_m,angle_rad (pose) or position_m (points); default: from the residuals",
    )
    s.add_argument(
        "--free",
        help="comma-separated parameters to identify (default: those the prior covers and the frames; "
        "with --prior none, the identifiable subset)",
    )
    s.add_argument("--prior", default="paper", help=PRIOR_HELP)
    s.add_argument(
        "--loss",
        choices=("auto", "linear", "huber", "cauchy"),
        default="auto",
        help="auto (default): linear, refitted with the Huber loss when outliers are found; or a fixed loss",
    )
    s.add_argument("--degrees", action="store_true", help="psi, theta, phi columns in degrees")
    s.add_argument("--max-steps", type=int, default=100, help="Levenberg iterations allowed")
    s.add_argument(
        "--output",
        required=True,
        help="identified JSON: geometry (a --geometry file for every command), frames (a --frames file for "
        "the commands that take one), fit summary",
    )
    s.add_argument("--report", help="folder for report.md, report.json, residuals.csv and figures")
    s.set_defaults(func=_cmd_calibrate)
    s = sub.add_parser(
        "identifiability",
        help="rank, observability and unidentifiable combinations for planned configurations",
        description="Which calibration parameters a set of configurations can identify.",
    )
    s.add_argument("--q", required=True, help="CSV with q1,q2,q3 (m): the planned configurations")
    _measurement_arguments(s, "", "identity")
    s.add_argument("--output", help="JSON report")
    s.add_argument("--plot", help="figure of the singular value spectrum (PNG)")
    s.set_defaults(func=_cmd_identifiability)
    what = "simulate calibrations of sampled manipulators and measure the identified models' accuracy"
    s = sub.add_parser("calibration-study", help=what, description=what[0].upper() + what[1:] + ".")
    s.add_argument(
        "--spec", required=True, help="tolerance JSON the true manipulators are drawn from (as for 'rpsjax montecarlo')"
    )
    s.add_argument("--q", required=True, help="CSV with q1,q2,q3 (m): the configurations to measure")
    s.add_argument(
        "--noise", required=True, help="instrument standard deviations: position_m,angle_rad (pose) or position_m (points)"
    )
    s.add_argument("--samples", type=int, required=True, help="manipulators to draw and calibrate")
    s.add_argument("--out", required=True, help="output folder: results.json, results.csv, figures, checkpoint")
    s.add_argument(
        "--validation",
        help="CSV with q1,q2,q3 (m): where to compare identified and true models (default: 75 configurations over the workspace)",
    )
    s.add_argument("--grid", help="validate on a task grid z0:z1:nz,psi0:psi1:npsi,theta0:theta1:ntheta (also draws a map)")
    s.add_argument("--degrees", action="store_true", help="psi, theta of --grid in degrees")
    _measurement_arguments(s, "", "random per sample (the calibrations estimate them)")
    s.add_argument("--free", help="comma-separated parameters to identify (default: the identifiable subset)")
    s.add_argument("--prior", default="paper", help=PRIOR_HELP)
    s.add_argument("--seed", type=int, default=0, help="seed of the draws: the same seed gives the same samples (default: 0)")
    s.add_argument("--chunk", type=int, help="calibrations per batch (default: 256)")
    s.add_argument("--resume", action="store_true", help="continue the run checkpointed in --out")
    s.add_argument("--overwrite", action="store_true", help="start again in an --out that holds a run (its checkpoint goes)")
    s.add_argument("--checkpoint-every", type=float, default=2.0, help="seconds between checkpoints")
    s.add_argument(
        "--progress", action=argparse.BooleanOptionalAction, default=None, help="progress bar (default: on a terminal)"
    )
    s.add_argument("--max-steps", type=int, default=100, help="Levenberg iterations allowed per calibration")
    s.set_defaults(func=_cmd_calibration_study)
    what = "choose the configurations to measure: maximise an observability index by gradient ascent"
    s = sub.add_parser("design-calibration", help=what, description=what[0].upper() + what[1:] + ".")
    s.add_argument("--n", type=int, required=True, help="configurations to choose")
    s.add_argument(
        "--bounds",
        help="q=lo:hi (leg strokes, m) or z=lo:hi,psi=lo:hi,theta=lo:hi (m, rad; deg with --degrees); default: q=1.75:2.15",
    )
    s.add_argument("--degrees", action="store_true", help="psi, theta in --bounds and in the output in degrees")
    s.add_argument(
        "--index",
        choices=("noise_amplification", "product", "min_singular", "condition"),
        default="noise_amplification",
        help="observability index to maximise (condition: minimised)",
    )
    s.add_argument("--starts", type=int, default=8, help="random starting sets climbed at once")
    s.add_argument("--steps", type=int, default=150, help="Adam steps")
    s.add_argument("--seed", type=int, default=0, help="seed of the starting sets (default: 0)")
    _measurement_arguments(s, "", "identity")
    s.add_argument("--output", required=True, help="CSV of the chosen configurations: q1,q2,q3 (m) and their z, psi, theta")
    s.add_argument("--report", help="JSON with the index reached, per start, and all four indices")
    s.set_defaults(func=_cmd_design_calibration)
    what = "leg commands that put the tool at targets given in the instrument's frame, through an identified model"
    s = sub.add_parser("compensate", help=what, description=what[0].upper() + what[1:] + ".")
    s.add_argument("--identified", required=True, help="identified.json from 'rpsjax calibrate' (geometry and frames)")
    s.add_argument(
        "--targets",
        required=True,
        help="CSV with z,psi,theta of the tool frame {T} in {W} (m, rad; other columns carried through)",
    )
    s.add_argument(
        "--tool",
        help='JSON: the pose of {T} in {O\'}, 6 numbers or {"tool": [...]} (m, rad); '
        "default: the measured frame of the calibration",
    )
    s.add_argument("--degrees", action="store_true", help="psi, theta (input) and the tool's angles (output) in degrees")
    s.add_argument(
        "--path",
        action="store_true",
        help="the targets are a path: each started from the previous "
        "solution (one working mode); rows unreached or near a "
        "singularity are named on stderr",
    )
    s.add_argument(
        "--near-singular",
        type=float,
        default=1e6,
        help="with --path: the condition number above which a row is named as near a singularity (default 1e6)",
    )
    s.add_argument("--max-steps", type=int, default=100, help="LM steps allowed per target")
    s.add_argument(
        "--output",
        default="-",
        help="CSV: q1,q2,q3 (the commands), the tool's predicted pose in {W} "
        "(tool_x, tool_y, tool_phi: the parasitic motion), status, residual, "
        "iterations, cond (default: stdout)",
    )
    s.set_defaults(func=_cmd_compensate)
    what = "compare the tool's measured pose with the commanded targets (after compensate)"
    s = sub.add_parser("verify", help=what, description=what[0].upper() + what[1:] + ".")
    s.add_argument(
        "--targets",
        required=True,
        help="CSV with z,psi,theta: the targets as given to 'rpsjax compensate' (other columns carried through)",
    )
    s.add_argument(
        "--measured",
        required=True,
        help="CSV with z,psi,theta of the tool frame {T} in {W} as measured at "
        "the commands, one row per target, in order (other columns ignored)",
    )
    s.add_argument("--degrees", action="store_true", help="psi, theta of both files in degrees (the errors stay in rad)")
    s.add_argument(
        "--output",
        default="-",
        help="CSV: dz (m), dpsi, dtheta and the tilt error max(|dpsi|, |dtheta|) (rad), measured minus target (default: stdout)",
    )
    s.set_defaults(func=_cmd_verify)
    what = "the workspace within joint limits over a task grid, with the distances to both kinds of singularity"
    s = sub.add_parser("workspace", help=what, description=what[0].upper() + what[1:] + ".")
    s.add_argument(
        "--limits",
        required=True,
        help="JSON: q_min, q_max (m), lam_min, lam_max, cone (rad), per leg (3 numbers or one), leg_diameter (m); each optional",
    )
    s.add_argument("--geometry", help=f"geometry JSON (default: the nominal manipulator {NOMINAL_NUMBERS})")
    s.add_argument("--grid", required=True, help="z0:z1:n,psi0:psi1:n,theta0:theta1:n (m, rad; degrees with --degrees)")
    s.add_argument("--degrees", action="store_true", help="the grid's psi, theta in degrees")
    s.add_argument("--threshold", type=float, default=1e-3, help="inverse condition number counted as near a singularity")
    s.add_argument("--spec", help="tolerance spec JSON: also the share of sampled manipulators reaching each point")
    s.add_argument("--samples", type=int, help="with --spec: manipulators to sample")
    s.add_argument("--seed", type=int, default=0, help="with --spec: the samples' seed (as for montecarlo)")
    s.add_argument(
        "--commands",
        choices=("nominal", "own"),
        default="nominal",
        help="with --spec: command each machine at the nominal legs (uncalibrated) or by its own IDS (calibrated)",
    )
    s.add_argument("--p", type=float, default=0.99, help="with --spec: the share of machines a point must be reached by")
    s.add_argument("--chunk", type=int, help="with --spec: machines per chunk (default: about 65,536 solves)")
    s.add_argument(
        "--out",
        required=True,
        help="folder for workspace.json, workspace.csv and workspace.png (with --spec also the study's checkpoint, state.npz)",
    )
    s.add_argument("--resume", action="store_true", help="with --spec: continue the study checkpointed in --out")
    s.add_argument("--overwrite", action="store_true", help="with --spec: start again in an --out that holds a study")
    s.set_defaults(func=_cmd_workspace)
    what = "check a task path: the first row that leaves the workspace, nears a singularity or switches assembly mode"
    s = sub.add_parser("check-path", help=what, description=what[0].upper() + what[1:] + ".")
    s.add_argument("--limits", required=True, help="JSON of joint limits (as for 'rpsjax workspace')")
    s.add_argument("--geometry", help=f"geometry JSON (default: the nominal manipulator {NOMINAL_NUMBERS})")
    s.add_argument("--path", required=True, help="CSV with z,psi,theta per sample, in order (m, rad; other columns carried)")
    s.add_argument("--degrees", action="store_true", help="psi, theta in degrees")
    s.add_argument("--threshold", type=float, default=1e-3, help="inverse condition number counted as near a singularity")
    s.add_argument(
        "--output",
        default="-",
        help="CSV per row: status, inside, the binding limit and its margin, both "
        "inverse condition numbers, the problem (default: stdout)",
    )
    s.set_defaults(func=_cmd_check_path)
    what = "reproduce the paper's parametric study (figures, CSV, summary.md)"
    s = sub.add_parser("study", help=what, description=what[0].upper() + what[1:] + ".")
    s.add_argument("--out", default="figures", help="output folder (default: figures/)")
    s.add_argument("--quick", action="store_true", help="fewer samples and sweep points (for a smoke test)")
    s.set_defaults(func=_cmd_study)
    return p


#: Each command's output arguments (True: a folder), checked writable before any work starts.
OUTPUTS = {
    "ids": {"output": False},
    "fds": {"output": False},
    "tolerance": {"output": False, "plot": False},
    "montecarlo": {"out": True},
    "calibrate": {"output": False, "report": True},
    "identifiability": {"output": False, "plot": False},
    "calibration-study": {"out": True},
    "design-calibration": {"output": False, "report": False},
    "study": {"out": True},
    "compensate": {"output": False},
    "verify": {"output": False},
    "workspace": {"out": True},
    "check-path": {"output": False},
}


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if getattr(args, "max_steps", 1) < 1:
        print("rpsjax: --max-steps must be at least 1", file=sys.stderr)
        return 2
    if not (args.no_cache or cache_disabled_by_environment()):
        enable_compilation_cache()
    try:
        for name, folder in OUTPUTS.get(args.command, {}).items():
            check_writable(getattr(args, name, None), folder)
        return args.func(args)
    except (InputError, OutputError) as e:
        print(f"rpsjax {args.command}: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        out = getattr(args, "out", None)
        if args.command in ("montecarlo", "calibration-study", "workspace") and out and getattr(args, "samples", None):
            print(
                f"\nrpsjax {args.command}: interrupted; the run is checkpointed in {out}/ (up to its last "
                "checkpoint): run the same command with --resume to continue it",
                file=sys.stderr,
            )
        else:
            print(f"\nrpsjax {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
