"""The docs' calibration figure: how well a calibrated model predicts the real manipulator.

A simulated manipulator with the paper's Case 2 errors, measured by a laser tracker (20 um per
coordinate, 0.1 mrad orientation) at 40 random leg-length sets, is calibrated from the nominal
model with unknown tracker frames. Both models (before: the nominal geometry with the frames
estimated from the data; after: the calibrated one) are then compared with the true manipulator
over a (psi, theta) grid of the workspace at z = 1.85 m: the legs are commanded by the nominal
IDS, and each model predicts what the tracker reads there.

    python benchmarks/figure_calibration.py  # writes figures/calibration_accuracy.png and
                                             # benchmarks/results/calibration_accuracy.json
"""

from __future__ import annotations

import json
import os

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

import rpsjax  # noqa: E402
from rpsjax import plots, testing  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
NOISE = (2e-5, 1e-4)


def reading_errors(q, model, model_frames, truth, true_frames):
    """Position (m) and orientation (rad) differences, in the tracker's frame {W}, between what a
    model predicts the tracker will read at legs ``q`` and what the true manipulator gives.
    (Poses in {O} are not comparable across models: {O} and {O'} are fixed only up to the
    unidentifiable relocations, see Identifiability.)"""
    a = rpsjax.measure(rpsjax.fds(q, model).pose, model_frames)
    b = rpsjax.measure(rpsjax.fds(q, truth).pose, true_frames)
    ra, _ = rpsjax._frames.pose_matrix(a)
    rb, _ = rpsjax._frames.pose_matrix(b)
    cos = (jnp.trace(jnp.einsum("...ji,...jk->...ik", ra, rb), axis1=-2, axis2=-1) - 1) / 2
    return (np.asarray(jnp.linalg.norm(a[..., :3] - b[..., :3], axis=-1)), np.asarray(jnp.arccos(jnp.clip(cos, -1, 1))))


def main():
    rng = np.random.default_rng(2013)
    truth = rpsjax.paper_case2()
    nominal = rpsjax.Geometry.nominal()
    frames = rpsjax.Frames(jnp.array([2.5, -1.5, 0.3, 0.02, -0.01, 0.6]), jnp.array([0.1, 0.0, 0.05, 0.0, 0.0, 0.0]))
    q = testing.reachable_q(rng, truth, 40)
    measured, _ = testing.simulate(q, truth, frames, noise=NOISE, rng=rng)
    cal = rpsjax.calibrate(q, measured, nominal, sigma=NOISE)
    psi = theta = np.radians(np.linspace(-15, 15, 31))
    grid = rpsjax.workspace_grid([1.85], psi, theta)
    q_grid = np.asarray(rpsjax.ids_ideal(grid, nominal).q)
    out = {}
    start = rpsjax.Frames(jnp.asarray(cal.start[22:28]), jnp.asarray(cal.start[28:34]))  # estimated from the data
    for name, model, fr in (("before", nominal, start), ("after", cal.geometry, cal.frames)):
        pos, ang = reading_errors(q_grid, model, fr, truth, frames)
        out[name] = {"position": pos.reshape(len(psi), len(theta)), "angle": ang.reshape(len(psi), len(theta))}
    plots.calibration_accuracy(
        (psi, theta),
        out["before"],
        out["after"],
        os.path.join(HERE, "..", "figures", "calibration_accuracy.png"),
        title="Case 2 errors, laser tracker 20 um / 0.1 mrad, 40 measured poses; z = 1.85 m, legs commanded by the nominal IDS",
    )
    summary = {
        "noise": NOISE,
        "measurements": len(q),
        "status": int(cal.status),
        "iterations": int(cal.iterations),
        "rms_after": {"position_m": float(cal.rms_after[0]), "angle_rad": float(cal.rms_after[1])},
        **{
            f"{name}_{key}_{stat}": float(getattr(np, stat)(out[name][key]))
            for name in out
            for key in ("position", "angle")
            for stat in ("median", "max")
        },
        "units": "position in m, angle in rad",
        "command": "python benchmarks/figure_calibration.py",
    }
    with open(os.path.join(HERE, "results", "calibration_accuracy.json"), "w") as f:
        json.dump(summary, f, indent=1)
        f.write("\n")
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
