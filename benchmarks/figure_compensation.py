"""Figure: where a commanded tool lands, through the nominal model and through the calibrated one.

A machine simulated independently of rpsjax (``tests/hidden_machine.py``: errors of 0.5-1 mm and
0.5-1 deg, the instrument anywhere) is measured at 40 random leg-length sets (tracker noise
20 um, 0.1 mrad) and calibrated with ``rpsjax.calibrate``'s defaults. Targets: the tool's
``(psi, theta)`` in {W} over the measured range (5th to 95th percentile of the readings) at the
readings' median height. Each target is commanded by ``rpsjax.compensate`` through the nominal
model (in the frames estimated from the data, as ``calibrate`` starts) and through the
calibrated one; the legs are set on the simulated machine and its tool's error in the commanded
components read back: height ``|dz|`` and tilt ``max(|dpsi|, |dtheta|)``, log colour scales
shared by the two models. The third column: the parasitic motion the calibrated model predicts
(the tool's ``x, y, phi`` in {W}, which a 3-DOF machine cannot command), about the grid's centre.

    python benchmarks/figure_compensation.py [--n 15]   (writes figures/compensation.png and
    benchmarks/results/compensation_figure.json)
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import warnings

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import LogNorm  # noqa: E402

import rpsjax  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "tests"))
import hidden_machine as hm  # noqa: E402

FIGURE = os.path.join(HERE, "..", "figures", "compensation.png")
OUT = os.path.join(HERE, "results", "compensation_figure.json")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=15, help="targets per angle")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    m = hm.machine(rng)
    q = rng.uniform(1.75, 2.15, (40, 3))
    readings = hm.measure(rng, m, q)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        cal = rpsjax.calibrate(q, readings, rpsjax.Geometry.nominal())
    lo, hi = np.percentile(readings[:, 3:5], [5, 95], 0)
    psi, theta = np.meshgrid(np.linspace(lo[0], hi[0], args.n), np.linspace(lo[1], hi[1], args.n), indexing="ij")
    targets = np.stack([np.full(psi.size, np.median(readings[:, 2])), psi.ravel(), theta.ravel()], -1)
    estimated = rpsjax.Frames(np.asarray(cal.start[22:28]), np.asarray(cal.start[28:34]))
    models = {"nominal model": (rpsjax.Geometry.nominal(), estimated), "calibrated model": (cal.geometry, cal.frames)}
    errors, summary = (
        {},
        {"command": f"python benchmarks/figure_compensation.py --n {args.n} --seed {args.seed}", "targets": len(targets)},
    )
    for name, (geometry, frames) in models.items():
        c = rpsjax.compensate(targets, geometry, frames)
        tool = np.array([hm.reading(hm.fds(qi, m["geometry"])[0], m) for qi in np.asarray(c.q)])
        err = np.stack([np.abs(tool[:, 2] - targets[:, 0]), np.max(np.abs(tool[:, 3:5] - targets[:, 1:]), -1)], -1)
        errors[name] = err.reshape(psi.shape + (2,))
        summary[name] = {
            "height_m": {"median": float(np.median(err[:, 0])), "max": float(err[:, 0].max())},
            "tilt_rad": {"median": float(np.median(err[:, 1])), "max": float(err[:, 1].max())},
        }
        if name == "calibrated model":
            parasitic = np.asarray(c.tool)[:, [0, 1, 5]].reshape(psi.shape + (3,))
    parasitic = parasitic - parasitic[args.n // 2, args.n // 2]
    fig, ax = plt.subplots(2, 3, figsize=(13, 7.5), constrained_layout=True)
    extent = np.degrees([lo[1], hi[1], lo[0], hi[0]])
    for row, (label, unit, scale) in enumerate(
        (("height error |dz|", "m", 1.0), ("tilt error max(|dpsi|, |dtheta|)", "rad", 1.0))
    ):
        both = np.concatenate([e[..., row].ravel() for e in errors.values()])
        norm = LogNorm(max(both.min(), 1e-9), both.max())
        for col, (name, e) in enumerate(errors.items()):
            im = ax[row, col].imshow(e[..., row] * scale, origin="lower", extent=extent, aspect="auto", norm=norm, cmap="viridis")
            ax[row, col].set_title(f"{label}, {name}")
        fig.colorbar(im, ax=ax[row, :2], label=f"{label} ({unit}, log scale)")
    shift = np.hypot(parasitic[..., 0], parasitic[..., 1]) * 1e3
    for row, (data, label) in enumerate(
        (
            (shift, "parasitic |d(x, y)| of the tool in {W} (mm)"),
            (parasitic[..., 2] * 1e3, "parasitic d phi of the tool in {W} (mrad)"),
        )
    ):
        im = ax[row, 2].imshow(data, origin="lower", extent=extent, aspect="auto", cmap="magma")
        ax[row, 2].set_title(label.split(" (")[0] + "\n(calibrated model, about the centre)")
        fig.colorbar(im, ax=ax[row, 2], label=label)
    for a in ax.ravel():
        a.set_xlabel("target theta in {W} (deg)")
        a.set_ylabel("target psi in {W} (deg)")
    fig.suptitle(
        f"Tool commanded by rpsjax.compensate at z = {targets[0, 0]:.3f} m in {{W}}: "
        "a simulated machine (errors 0.5-1 mm, 0.5-1 deg), calibrated from 40 noisy readings"
    )
    fig.savefig(FIGURE, dpi=110)
    os.makedirs(os.path.dirname(OUT), exist_ok=True)
    with open(OUT, "w") as f:
        json.dump(summary, f, indent=1)
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
