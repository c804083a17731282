"""Can a calibration from random configurations be trusted when the machine is commanded with it?

Machines simulated independently of rpsjax (``tests/hidden_machine.py``: NumPy and scipy; errors
of 0.5-1 mm and 0.5-1 deg, the instrument anywhere), 40 random leg-length sets, tracker noise
20 um and 0.1 mrad. Each is calibrated with ``rpsjax.calibrate``'s defaults (the paper's error box
as the prior) and with ``prior=None`` (plain least squares); then the legs the identified model's
IDS gives for a 3 x 3 x 3 grid of tasks inside the measured range (15th to 85th percentile of the
true poses' z, psi, theta) are set on the true machine, and its platform's height and tilt are
compared with the task, beside the same with the nominal model's legs. Then the tool (the
measured frame) is commanded in {W} by ``rpsjax.compensate`` to a 3 x 3 x 3 grid inside the
measured range of the readings, through each identified model and through the nominal one in
the frames estimated from the data, and its true z, psi, theta in {W} compared with the target.

    python benchmarks/calibration_trust.py [--machines 3]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import warnings

import numpy as np

import rpsjax
from rpsjax import _calibration as cal
from rpsjax._geometry import parameters

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))
import hidden_machine as hm  # noqa: E402

OUT = os.path.join(os.path.dirname(__file__), "results", "calibration_trust.json")


def one(seed: int) -> dict:
    rng = np.random.default_rng(seed)
    m = hm.machine(rng)
    q = rng.uniform(1.75, 2.15, (40, 3))
    poses = np.array([hm.fds(qi, m["geometry"])[0] for qi in q])
    measured = hm.measure(rng, m, q)
    nominal = rpsjax.Geometry.nominal()
    lo, hi = np.percentile(poses[:, 2:5], [15, 85], 0)
    grid = np.stack(np.meshgrid(*[np.linspace(a, b, 3) for a, b in zip(lo, hi)], indexing="ij"), -1).reshape(-1, 3)
    true_p = np.asarray(parameters(rpsjax.Geometry(**{k: np.asarray(v) for k, v in m["geometry"].items()})))
    commanded = lambda g: hm.commanded_error(np.asarray(rpsjax.ids(grid, g).q), grid, m).max(0)  # noqa: E731
    row = {"seed": seed, "nominal": dict(zip(("height_mm", "tilt_deg"), commanded(nominal) * [1e3, np.degrees(1)]))}
    # Commanding the tool in {W} (rpsjax.compensate): targets inside the measured range of the readings.
    lo_w, hi_w = np.percentile(np.array([hm.reading(p, m) for p in poses])[:, 2:5], [15, 85], 0)
    targets = np.stack(np.meshgrid(*[np.linspace(a, b, 3) for a, b in zip(lo_w, hi_w)], indexing="ij"), -1).reshape(-1, 3)

    def landed(geometry, frames):  # worst tool error in z (mm) and psi, theta (mrad) over the targets
        err = []
        for qi, t in zip(np.asarray(rpsjax.compensate(targets, geometry, frames).q), targets):
            tool = hm.reading(hm.fds(qi, m["geometry"])[0], m)
            err.append([abs(tool[2] - t[0]), np.max(np.abs(tool[3:5] - t[1:]))])
        return dict(zip(("z_mm", "tilt_mrad"), (np.max(err, 0) * 1e3).tolist()))

    for name, prior in (("prior_paper_box", cal.PAPER_SPEC), ("plain_least_squares", None)):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            res = cal.calibrate(q, measured, nominal, prior=prior)
        err = res.parameters[:22] - true_p
        lengths = np.array([n.startswith(("r_", "dq")) for n in res.names[:22]])
        row[name] = {
            "status": int(res.status),
            "iterations": int(res.iterations),
            "rms_after_um_urad": (res.rms_after * 1e6).tolist(),
            "dq_mm": (res.parameters[19:22] * 1e3).tolist(),
            "true_dq_mm": (true_p[19:22] * 1e3).tolist(),
            "max_length_error_mm": float(np.abs(err[lengths]).max() * 1e3),
            "max_angle_error_mrad": float(np.abs(err[~lengths]).max() * 1e3),
            "commanded": dict(zip(("height_mm", "tilt_deg"), commanded(res.geometry) * [1e3, np.degrees(1)])),
            "warned": any("do not determine" in str(w.message) for w in caught),
            "compensated_in_W": landed(res.geometry, res.frames),
        }
        if prior is not None:
            estimated = rpsjax.Frames(res.start[22:28], res.start[28:34])
            row["nominal_compensated_in_W"] = landed(nominal, estimated)
    return row


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--machines", type=int, default=3)
    args = ap.parse_args()
    rows = [one(seed) for seed in range(1, args.machines + 1)]
    os.makedirs(os.path.dirname(OUT), exist_ok=True)
    with open(OUT, "w") as f:
        json.dump({"command": "python benchmarks/calibration_trust.py", "machines": rows}, f, indent=1)
    for r in rows:
        print(r["seed"], "nominal", r["nominal"])
        for k in ("prior_paper_box", "plain_least_squares"):
            print(
                "   ",
                k,
                {x: r[k][x] for x in ("commanded", "max_length_error_mm", "max_angle_error_mrad", "warned", "compensated_in_W")},
            )
        print("    nominal in {W}", r["nominal_compensated_in_W"])


if __name__ == "__main__":
    main()
