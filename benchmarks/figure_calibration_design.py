"""Designed against random configurations: post-calibration error against the number of
measured configurations, at two instrument noise levels, by calibration studies.

For each n: ``rpsjax.design_calibration`` (noise amplification, leg strokes 1.75-2.15 m) and a
random set of the same size uniform in the same strokes (the design's distribution of starts);
for each set and noise level, ``rpsjax.calibration_study`` with the Monte Carlo spec
(figures/montecarlo/spec.json), random instrument placements, and 75 validation configurations
over the workspace. The metric: the 95th percentile of the position error of the measured frame,
median and worst over the validation configurations. Then a map of the joint metric over a
workspace grid for the designed 30-configuration set.

    python benchmarks/figure_calibration_design.py [--ns 10,20,30,50,100] [--samples 256]

Writes benchmarks/results/calibration_design.json, figures/calibration_design.png and
figures/calibration_study_map.png.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import rpsjax  # noqa: E402
from rpsjax import _calibration as cd  # noqa: E402
from rpsjax import _calibration as cs  # noqa: E402
from rpsjax import _monte_carlo as mc  # noqa: E402
from rpsjax import _tolerance as tolerance  # noqa: E402
from rpsjax import plots  # noqa: E402
from rpsjax._files import save_figure  # noqa: E402

NOISES = ((2e-5, 1e-4), (1e-4, 5e-4))
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def rows_for(n, samples, starts, steps):
    """The four studies of one n (designed / random, two noise levels), and the design."""
    nominal = rpsjax.Geometry.nominal()
    spec = tolerance.load_tolerance_spec(os.path.join(ROOT, "figures", "montecarlo", "spec.json"))
    qi = cs.QUANTITIES.index("position")
    t0 = time.perf_counter()
    d = cd.design_calibration(nominal, n=n, starts=starts, steps=steps, seed=n)
    t_design = time.perf_counter() - t0
    rand = np.random.default_rng(1000 + n).uniform(*cd.DEFAULT_STROKE, (n, 3))
    r_index = rpsjax.identifiability(rand, nominal, free=d.free).indices["noise_amplification"]
    rows = []
    for label, q, index in (("designed", d.q, d.index), ("random", rand, r_index)):
        for noise in NOISES:
            res = cs.calibration_study(
                spec, nominal, q, noise=noise, samples=samples, seed=1, run=rpsjax.RunSettings(chunk=samples, progress=False)
            )
            p95 = res.percentiles[2, :, qi]
            rows.append(
                {
                    "n": n,
                    "set": label,
                    "noise": list(noise),
                    "noise_amplification": index,
                    "p95_position_median_m": float(np.nanmedian(p95)),
                    "p95_position_worst_m": float(np.nanmax(p95)),
                    "p95_joints_median_m": float(np.nanmedian(res.percentiles[2, :, cs.QUANTITIES.index("joints")])),
                    "used": res.used,
                    "samples": res.samples,
                    "design_seconds": t_design,
                }
            )
            print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    return rows, d.q


def workspace_map(q, n, samples):
    nominal = rpsjax.Geometry.nominal()
    spec = tolerance.load_tolerance_spec(os.path.join(ROOT, "figures", "montecarlo", "spec.json"))
    axes_grid = (np.linspace(1.7, 2.05, 3), np.radians(np.linspace(-12, 12, 7)), np.radians(np.linspace(-12, 12, 7)))
    task = mc.workspace_grid(*axes_grid)
    res = cs.calibration_study(
        spec,
        nominal,
        q,
        noise=NOISES[0],
        samples=samples,
        seed=1,
        validation=np.asarray(rpsjax.ids(task, nominal).q),
        run=rpsjax.RunSettings(chunk=samples, progress=False),
    )
    plots.percentile_map(
        res._replace(validation_task=task),
        axes_grid,
        os.path.join(ROOT, "figures", "calibration_study_map.png"),
        title=f"Joint metric after calibrating with {n} designed configurations "
        f"({NOISES[0][0] * 1e6:g} um / {NOISES[0][1] * 1e3:g} mrad), {res.used} calibrations",
    )


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--ns", default="10,20,30,60,100")
    ap.add_argument("--samples", type=int, default=256)
    ap.add_argument("--starts", type=int, default=6)
    ap.add_argument("--steps", type=int, default=120)
    ap.add_argument("--one", type=int, help=argparse.SUPPRESS)  # one n in this process (JSON to stdout)
    ap.add_argument("--plot-only", action="store_true", help="redraw the figure from the JSON of the last run")
    args = ap.parse_args()
    results = os.path.join(ROOT, "benchmarks", "results", "calibration_design.json")
    if args.plot_only:
        with open(results) as f:
            saved = json.load(f)
        return plot(saved["rows"], saved["rows"][0]["samples"])
    rpsjax.enable_compilation_cache()
    if args.one:
        rows, q = rows_for(args.one, args.samples, args.starts, args.steps)
        if args.one == 30:
            workspace_map(q, 30, args.samples)
        print(json.dumps(rows))
        return
    rows = []
    for n in (int(v) for v in args.ns.split(",")):
        # One process per n: every n compiles its own programs, and one process holding them all
        # ran out of code memory.
        out = subprocess.run(
            [
                sys.executable,
                __file__,
                "--one",
                str(n),
                "--samples",
                str(args.samples),
                "--starts",
                str(args.starts),
                "--steps",
                str(args.steps),
            ],
            stdout=subprocess.PIPE,
            check=True,
            text=True,
        )
        rows += json.loads(out.stdout.strip().splitlines()[-1])
    out = {
        "benchmark": "calibration_design",
        "spec": "figures/montecarlo/spec.json",
        "index": "noise_amplification",
        "strokes_m": list(cd.DEFAULT_STROKE),
        "starts": args.starts,
        "steps": args.steps,
        "rows": rows,
        "command": "python benchmarks/figure_calibration_design.py " + " ".join(sys.argv[1:]),
    }
    os.makedirs(os.path.dirname(results), exist_ok=True)
    with open(results, "w") as f:
        json.dump(out, f, indent=1)
    plot(rows, args.samples)


def plot(rows, samples):
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.3), constrained_layout=True)
    for ax, key, what in (
        (axes[0], "p95_position_median_m", "median over the workspace"),
        (axes[1], "p95_position_worst_m", "worst validation configuration"),
    ):
        for k, noise in enumerate(NOISES):
            for label, style in (("designed", "o-"), ("random", "s--")):
                sel = [r for r in rows if r["set"] == label and r["noise"] == list(noise)]
                ax.loglog(
                    [r["n"] for r in sel],
                    [r[key] * 1e6 for r in sel],
                    style,
                    color=f"C{k}",
                    label=f"{label}, noise {noise[0] * 1e6:g} um / {noise[1] * 1e3:g} mrad",
                )
        ax.set_xlabel("measured configurations n")
        ax.set_ylabel("95th percentile of the position error (um)")
        ax.set_title(what, fontsize=10)
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7)
    fig.suptitle(
        f"Post-calibration error of the measured frame: designed (noise amplification) vs random "
        f"configurations, {samples} calibrations per point",
        fontsize=10,
    )
    save_figure(fig, os.path.join(ROOT, "figures", "calibration_design.png"))


if __name__ == "__main__":
    main()
