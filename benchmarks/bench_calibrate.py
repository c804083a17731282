"""Calibrations per second: ``rpsjax.calibrate`` on many simulated calibrations at once, against
scipy ``least_squares`` on the same problem written the way a user would (the FDS by scipy
inside the residual).

Each calibration: a random true manipulator (errors in the paper's box), a random instrument
pose (``rpsjax.testing.random_frames``), 50 random leg-length sets, pose readings with
laser-tracker noise (20 um, 0.1 mrad). Both solvers start from the same point (nominal
geometry, frames from ``rpsjax.estimate_frames``) and fit the same 30 identifiable parameters
with the same weights.

The scipy peer: a NumPy residual of the 9 loop equations, each FDS by ``scipy.optimize.root``
(MINPACK ``hybr``, warm-started from the previous outer evaluation) and the outer fit by
``least_squares(method="lm")`` with its finite-difference Jacobian (a user has no derivative
of the FDS), ``x_scale="jac"``.

    python benchmarks/bench_calibrate.py [--calibrations 1000] [--n 50] [--repeats 3] [--scipy 2]
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import numpy as np
from scipy.optimize import least_squares, root

import rpsjax
from rpsjax import _calibration as cal
from rpsjax import testing

NOISE = (2e-5, 1e-4)


def problems(c, n, seed=0):
    rng = np.random.default_rng(seed)
    true = testing.random_errors(rng, c)
    frames = testing.random_frames(rng, c)
    q = testing.reachable_q(rng, true, n)
    measured, ok = testing.simulate(q, true, frames, noise=NOISE, rng=rng)
    return q, measured, ok


# ---------------------------------------------------------------------------- the scipy peer (NumPy)


def _t(pose):
    rot = testing.numpy_rotation
    return rot(pose[4], "y") @ rot(pose[3], "x") @ rot(pose[5], "z")


def _loop(u, q, g):
    """The 9 loop equations in NumPy; u = (x, y, z, psi, theta, phi, lam1..3)."""
    return testing.numpy_loop(u[:6], q, u[6:], g)


def _measure(pose, base, plat):
    """Predicted position and rotation of {P} in {W}."""
    rb, rp, rt = _t(base), _t(plat), _t(pose)
    return base[:3] + rb @ (pose[:3] + rt @ plat[:3]), rb @ rt @ rp


class ScipyCalibration:
    """One calibration, as a user would write it with scipy."""

    def __init__(self, q, measured, theta0, free, weights, nominal):
        self.q, self.measured, self.theta0, self.free, self.w = q, measured, theta0, free, weights
        self.fields = {f: np.asarray(getattr(nominal, f), float) for f in rpsjax.FIELDS}
        self.index = [(f, b) for f in rpsjax.FIELDS for b in range(3) if not (f in ("alpha", "beta") and b == 0)]
        start = rpsjax.fds(q, nominal)
        self.warm = np.concatenate([np.asarray(start.pose), np.asarray(start.lam)], -1)
        self.fds_calls = 0

    def residual(self, x):
        theta = self.theta0.copy()
        theta[self.free] = x
        g = {f: v.copy() for f, v in self.fields.items()}
        for k, (f, b) in enumerate(self.index):
            g[f][b] = theta[k]
        base, plat = theta[22:28], theta[28:34]
        out = []
        for n in range(len(self.q)):
            sol = root(_loop, self.warm[n], args=(self.q[n], g), method="hybr", options={"xtol": 1e-12})
            self.fds_calls += 1
            self.warm[n] = sol.x
            pos, rot = _measure(sol.x[:6], base, plat)
            e = rot @ _t(self.measured[n]).T  # orientation error as a rotation vector, as rpsjax
            d = np.concatenate(
                [pos - self.measured[n][:3], 0.5 * np.array([e[2, 1] - e[1, 2], e[0, 2] - e[2, 0], e[1, 0] - e[0, 1]])]
            )
            out.append(d * self.w)
        return np.concatenate(out)

    def run(self):
        res = least_squares(self.residual, self.theta0[self.free], method="lm", x_scale="jac")
        theta = self.theta0.copy()
        theta[self.free] = res.x
        return theta, res


# ---------------------------------------------------------------------------- main


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--calibrations", type=int, default=1000)
    ap.add_argument("--n", type=int, default=50, help="pose measurements per calibration")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--scipy", type=int, default=2, help="calibrations run by the scipy peer")
    ap.add_argument("--json", default=os.path.join(os.path.dirname(__file__), "results", "calibrate_cpu.json"))
    args = ap.parse_args()
    nominal = rpsjax.Geometry.nominal()
    q, measured, ok = problems(args.calibrations, args.n)
    assert ok.all()

    t0 = time.perf_counter()
    res = cal.calibrate(q, measured, nominal, sigma=NOISE, prior=None, loss="linear")
    first = time.perf_counter() - t0
    times = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        res = cal.calibrate(q, measured, nominal, sigma=NOISE, prior=None, loss="linear")
        times.append(time.perf_counter() - t0)
    t_rpsjax = float(np.median(times))
    rate = args.calibrations / t_rpsjax
    w = 1 / np.repeat(NOISE, 3)
    cost = 0.5 * np.sum((res.residuals * w) ** 2, (-1, -2))
    print(
        f"rpsjax: {args.calibrations} calibrations x {args.n} poses in {t_rpsjax:.2f} s (median of {args.repeats}; "
        f"first call {first:.1f} s with compile): {rate:.1f} calibrations/s; converged {np.mean(res.status == 0):.4f}, "
        f"iterations median {np.median(res.iterations):.0f} max {res.iterations.max()}"
    )

    scipy_rows = []
    for i in range(args.scipy):
        theta0 = np.asarray(res.start[i])
        peer = ScipyCalibration(q[i], measured[i], theta0, res.free, w, nominal)
        t0 = time.perf_counter()
        theta, out = peer.run()
        dt = time.perf_counter() - t0
        scipy_cost = 0.5 * np.sum(out.fun**2)
        scipy_rows.append(
            {
                "seconds": dt,
                "cost": float(scipy_cost),
                "rpsjax_cost": float(cost[i]),
                "nfev": int(out.nfev),
                "fds_solves": peer.fds_calls,
                "status": int(out.status),
                "max_parameter_difference_in_std": float(
                    np.max(np.abs(theta - res.parameters[i])[res.free] / res.std[i][res.free])
                ),
            }
        )
        print(
            f"scipy calibration {i}: {dt:.1f} s, {out.nfev} residual evaluations ({peer.fds_calls} FDS solves), cost "
            f"{scipy_cost:.6f} vs rpsjax {cost[i]:.6f}; parameters differ by at most "
            f"{scipy_rows[-1]['max_parameter_difference_in_std']:.2e} std"
        )
    t_scipy = float(np.median([r["seconds"] for r in scipy_rows])) if scipy_rows else float("nan")
    ratio = t_scipy * rate
    print(f"rpsjax / scipy: x{ratio:.0f} (target 1000x); batch of {args.calibrations} in {t_rpsjax:.2f} s (target < 5 s)")
    result = {
        "benchmark": "calibrate",
        "device": jax.devices()[0].device_kind,
        "calibrations": args.calibrations,
        "poses_per_calibration": args.n,
        "noise": NOISE,
        "free_parameters": int(res.free.sum()),
        "rpsjax": {
            "seconds_median": t_rpsjax,
            "seconds_all": times,
            "first_call_seconds": first,
            "calibrations_per_second": rate,
            "converged": float(np.mean(res.status == 0)),
            "iterations_median": float(np.median(res.iterations)),
            "iterations_max": int(res.iterations.max()),
        },
        "scipy": {"calibrations": scipy_rows, "seconds_median": t_scipy, "calibrations_per_second": 1 / t_scipy},
        "ratio": ratio,
        "command": f"python benchmarks/bench_calibrate.py --calibrations {args.calibrations} --n {args.n} "
        f"--repeats {args.repeats} --scipy {args.scipy}",
    }
    os.makedirs(os.path.dirname(args.json), exist_ok=True)
    with open(args.json, "w") as f:
        json.dump(result, f, indent=1)
        f.write("\n")


if __name__ == "__main__":
    jax.config.update("jax_enable_x64", True)
    main()
