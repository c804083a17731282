"""Compile and run time of rpsjax's programs with XLA's CPU options and with rpsjax's
(``rpsjax._programs.CPU_OPTIONS``: XLA's loop emitters instead of its MLIR fusion emitters), in
one process, and how far their results differ.

Programs: the FDS and the IDS of 4,096 problems (one geometry), and the calibration loop
(``_fit``) of one calibration of 40 pose readings with the prior (what ``rpsjax calibrate``
compiles for a 40-row CSV) and of 1,000 calibrations of 50 (bench_calibrate.py's problem). Each
is compiled ``--repeats`` times with each setting, in alternation; the compiled programs are
then run in alternation. Times are medians. Without the compilation cache. The results of the
two settings differ at rounding level (recorded: the largest pose difference of a solve; the
largest parameter difference and relative cost difference of a fit, whose weakly determined
parameters follow the rounding further).

    python benchmarks/bench_compile.py [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import time

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402

import rpsjax  # noqa: E402
from rpsjax import _calibration as cal  # noqa: E402
from rpsjax import _programs, _solve, testing  # noqa: E402
from rpsjax._calibration import _fit  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SETTINGS = {"xla": None, "rpsjax": _programs.CPU_OPTIONS}


def _solve_program(problem, x):
    """``(function, static arguments, arguments)`` of the batch solve of ``x (B, 3)``."""
    raw = _solve.solve_batch.__wrapped__
    return lambda x, g, start: raw(problem, x, g, start, _solve.DEFAULT_MAX_STEPS), {}, (x, rpsjax.Geometry.nominal(), None)


def _fit_program(q, measured, **options):
    """``(function, static arguments, arguments)`` of the longest fit ``calibrate`` runs."""
    calls = []
    kept = _fit.fit

    def record(params, d, max_steps, measurement, targets, lanes):  # (as fit_on calls it)
        calls.append(((params, d, max_steps), {"measurement": measurement, "targets": targets, "lanes": lanes}))
        return kept(params, d, max_steps, measurement, targets, lanes)

    _fit.fit = record
    try:
        cal.calibrate(q, measured, rpsjax.Geometry.nominal(), **options)
    finally:
        _fit.fit = kept
    args, statics = max(calls, key=lambda c: int(c[0][2]))
    return _fit._fit, statics, args


def programs():
    rng = np.random.default_rng(0)
    g = rpsjax.paper_case2()
    task = np.stack([rng.uniform(1.6, 2.1, 4096), rng.uniform(-0.26, 0.26, 4096), rng.uniform(-0.26, 0.26, 4096)], -1)
    q = np.asarray(rpsjax.ids(task, rpsjax.Geometry.nominal()).q)
    q40 = testing.reachable_q(rng, g, 40)
    m40, _ = testing.simulate(q40, g, rpsjax.Frames.identity(), noise=(2e-5, 1e-4), rng=rng)
    import bench_calibrate

    q1k, m1k, _ = bench_calibrate.problems(1000, 50)
    return {
        "fds, 4,096 problems": _solve_program(_solve.FDS, q),
        "ids, 4,096 problems": _solve_program(_solve.IDS, task),
        "calibrate, 1 x 40 pose rows with the prior": _fit_program(q40, m40, sigma=(2e-5, 1e-4)),
        "calibrate, 1,000 x 50 pose rows": _fit_program(q1k, m1k, sigma=bench_calibrate.NOISE, prior=None, loss="linear"),
    }


def _compiled(fn, statics, args, options):
    jitted = jax.jit(lambda *a: fn(*a, **statics), compiler_options=options)
    t = time.perf_counter()
    out = jitted.lower(*args).compile()
    return out, time.perf_counter() - t


def _run(compiled, args):
    t = time.perf_counter()
    out = jax.block_until_ready(compiled(*args))
    return out, time.perf_counter() - t


def _difference(a, b):
    """How far the two settings' results differ: the largest pose difference (m or rad) of a
    solve; the largest parameter difference (m or rad) and cost difference (relative) of a fit."""
    if isinstance(a, _fit.FitState):
        cost = np.abs(np.asarray(a.cost) - np.asarray(b.cost)) / np.asarray(a.cost)
        return {
            "parameters": float(np.max(np.abs(np.asarray(a.params) - np.asarray(b.params)))),
            "cost_relative": float(np.max(cost)),
        }
    return {"pose": float(np.max(np.abs(np.asarray(a[0]) - np.asarray(b[0]))))}


def measure(fn, statics, args, repeats):
    compile_s = {k: [] for k in SETTINGS}
    compiled = {}
    for _ in range(repeats):
        for name, options in SETTINGS.items():
            compiled[name], dt = _compiled(fn, statics, args, options)
            compile_s[name].append(dt)
    outs, run_s = {}, {k: [] for k in SETTINGS}
    outs["xla"], once = _run(compiled["xla"], args)
    runs = repeats if once > 0.1 else 20 * repeats  # (a short run: more of them, for a steady median)
    for _ in range(runs + 1):
        for name in SETTINGS:
            outs[name], dt = _run(compiled[name], args)
            run_s[name].append(dt)
    med = lambda v: float(np.median(v))  # noqa: E731
    return {
        "compile_s": {k: med(v) for k, v in compile_s.items()},
        "run_s": {k: med(v[1:]) for k, v in run_s.items()},  # (the first run of each left out)
        "compile_s_all": compile_s,
        "difference": _difference(outs["xla"], outs["rpsjax"]),
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", default=os.path.join(ROOT, "benchmarks", "results", "compile_cpu.json"))
    args = ap.parse_args()
    if _programs.compiler_options() is None:
        raise SystemExit("this XLA does not take rpsjax's CPU options: nothing to compare")
    rows = {}
    for name, (fn, statics, a) in programs().items():
        rows[name] = measure(fn, statics, a, args.repeats)
        print(name, json.dumps({k: rows[name][k] for k in ("compile_s", "run_s", "difference")}), flush=True)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    result = {
        "command": f"python benchmarks/bench_compile.py --repeats {args.repeats}",
        "commit": commit,
        "cpu_cores": os.cpu_count(),
        "jax": jax.__version__,
        "rpsjax_options": _programs.CPU_OPTIONS,
        "rows": rows,
    }
    with open(args.json, "w") as f:
        json.dump(result, f, indent=1)


if __name__ == "__main__":
    main()
