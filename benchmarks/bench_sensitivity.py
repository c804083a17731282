"""Full sensitivity matrices (pose w.r.t. the 22 error parameters) per second.

rpsjax.sensitivity (implicit forward-mode derivatives) against central finite differences
with rpsjax's own batched FDS (44 batched solves) and with scipy least_squares (a loop,
measured on a sample). Configurations: q from IDS of random poses in z in [1.6, 2.1] m,
psi, theta in [-15, 15] deg; geometry: the paper's Case 2 error set.

    python benchmarks/bench_sensitivity.py [--n 100000] [--repeats 3] [--scipy 10]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from timing import timed  # (benchmarks/, the folder of the script)

import rpsjax
from rpsjax import _tolerance as tol
from rpsjax._solve import FDS

H = 1e-6


def fd_rpsjax(q, g):
    p0 = rpsjax.parameters(g)
    cols = []
    for k in range(p0.size):
        plus = rpsjax.fds(q, rpsjax.with_parameters(g, p0.at[k].add(H))).pose
        minus = rpsjax.fds(q, rpsjax.with_parameters(g, p0.at[k].add(-H))).pose
        cols.append((plus - minus) / (2 * H))
    return jnp.stack(cols, -1)


def fd_scipy(q, g, u0):
    from scipy.optimize import least_squares

    p0 = np.asarray(rpsjax.parameters(g))
    res = jax.jit(FDS.residual)
    out = []
    for i in range(len(q)):

        def solve(p):
            gg = rpsjax.with_parameters(g, jnp.asarray(p))
            return least_squares(
                lambda u: np.asarray(res(u, q[i], gg)), u0[i], method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15
            ).x[:6]

        cols = []
        for k in range(p0.size):
            e = np.zeros_like(p0)
            e[k] = H
            cols.append((solve(p0 + e) - solve(p0 - e)) / (2 * H))
        out.append(np.stack(cols, -1))
    return np.asarray(out)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=100_000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--scipy", type=int, default=10)
    ap.add_argument(
        "--json",
        default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "sensitivity_cpu.json"),
        help="write the results here",
    )
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    n = args.n
    task = np.stack([rng.uniform(1.6, 2.1, n), np.deg2rad(rng.uniform(-15, 15, n)), np.deg2rad(rng.uniform(-15, 15, n))], -1)
    g = rpsjax.paper_case2()
    q = rpsjax.ids(task, g).q
    sens, t_ad = timed(lambda: tol.sensitivity("fds", q, g).pose, args.repeats)
    fd, t_fd = timed(lambda: fd_rpsjax(q, g), args.repeats)
    scale = float(jnp.max(jnp.abs(sens)))
    _, t_pose = timed(lambda: tol.sensitivity("fds", q, g, joints=False).pose, args.repeats)
    print(f"rpsjax implicit: {n / t_ad:,.0f} matrices/s with the joints' Jacobian too, {n / t_pose:,.0f} for the pose's only")
    print(
        f"rpsjax central FD (44 batched solves, the pose's): {n / t_fd:,.0f} matrices/s  ratio {t_fd / t_ad:.1f}x, "
        f"pose only {t_fd / t_pose:.1f}x; max |AD - FD| = {float(jnp.max(jnp.abs(sens - fd))):.2e} (largest entry {scale:.2f})"
    )
    sol = rpsjax.fds(q[: args.scipy], g)
    u0 = np.concatenate([np.asarray(sol.pose), np.asarray(sol.lam)], -1)
    t0 = time.perf_counter()
    fd_s = fd_scipy(np.asarray(q[: args.scipy]), g, u0)
    t_s = (time.perf_counter() - t0) / args.scipy
    print(
        f"scipy central FD (loop, {args.scipy} configurations, warm starts at the solution): {1 / t_s:,.1f} matrices/s  "
        f"ratio {t_s * n / t_ad:,.0f}x; max |AD - FD| = {float(np.max(np.abs(np.asarray(sens[: args.scipy]) - fd_s))):.2e}"
    )
    result = {
        "benchmark": "sensitivity",
        "device": jax.devices()[0].platform,
        "n": n,
        "implicit_with_joints_per_s": n / t_ad,
        "implicit_pose_only_per_s": n / t_pose,
        "central_fd_rpsjax_per_s": n / t_fd,
        "ratio_with_joints": t_fd / t_ad,
        "ratio_pose_only": t_fd / t_pose,
        "max_abs_difference_fd": float(jnp.max(jnp.abs(sens - fd))),
        "largest_entry": scale,
        "scipy_fd_per_s": 1 / t_s,
        "scipy_configurations": args.scipy,
        "command": "python benchmarks/bench_sensitivity.py " + " ".join(sys.argv[1:]),
    }
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        with open(args.json, "w") as f:
            json.dump(result, f, indent=1)


if __name__ == "__main__":
    main()
