"""Compensations per second: ``rpsjax.compensate`` on a batch of tool targets in {W}, beside
``rpsjax.ids`` on the platform tasks of the same batch, and scipy's ``root`` on the same three
equations written in NumPy, as a user would (one target at a time, MINPACK ``hybr``, the start
from the target's own x, y, phi perturbed by 1 mm and 10 mrad).

The targets: the paper's Case 2 manipulator, an instrument placed at random
(``rpsjax.testing.random_frames``), tasks in the test box, each target the tool's
``(z, psi, theta)`` in {W} at that task. Success: the commands within 1e-9 m of the IDS's legs.

    python benchmarks/bench_compensate.py [--n 100000] [--repeats 3] [--scipy 200]
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
from scipy.optimize import root
from timing import timed, write_result  # (benchmarks/, the folder of the script)

import rpsjax
from rpsjax import testing
from rpsjax._frames import compose, pose_matrix
from rpsjax.testing import numpy_geometry, numpy_rotation

OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "compensate_cpu.json")


def scipy_compensate(target, g: dict, base, tool, v0):
    """One target by scipy: unknowns (x, y, phi) of the tool in {W}, the IDS's constraint
    equations of the platform pose they imply (NumPy), then the legs."""
    rb, tb = pose_matrix(np.asarray(base))
    rt, tt = pose_matrix(np.asarray(tool))

    def platform(v):
        rw, tw = pose_matrix(np.array([v[0], v[1], target[0], target[1], target[2], v[2]]))
        rot = rb.T @ rw @ rt.T
        return rot, rb.T @ (tw - tb) - rot @ tt

    def fun(v):
        rot, p = platform(v)
        out = []
        for i in range(3):
            b = g["r_b"][i] * np.array([np.cos(g["beta"][i]), np.sin(g["beta"][i]), 0.0])
            a = g["r_p"][i] * np.array([np.cos(g["alpha"][i]), np.sin(g["alpha"][i]), 0.0])
            frame = (
                numpy_rotation(g["beta"][i], "z")
                @ numpy_rotation(np.pi / 2 + g["zeta"][i], "x")
                @ numpy_rotation(g["kappa"][i], "y")
            )
            w = p + rot @ a - b
            out.append(frame[:, 2] @ w + np.linalg.norm(w) * np.sin(g["gamma"][i]))
        return np.array(out)

    sol = root(fun, v0, method="hybr", options={"xtol": 1e-14})
    rot, p = platform(sol.x)
    q = []
    for i in range(3):
        b = g["r_b"][i] * np.array([np.cos(g["beta"][i]), np.sin(g["beta"][i]), 0.0])
        a = g["r_p"][i] * np.array([np.cos(g["alpha"][i]), np.sin(g["alpha"][i]), 0.0])
        q.append(np.linalg.norm(p + rot @ a - b) - g["dq"][i])
    return np.array(q)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=100_000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--scipy", type=int, default=200)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    g = rpsjax.paper_case2()
    fr = testing.random_frames(rng)
    task = testing.random_tasks(rng, args.n)
    ref = rpsjax.ids(task, g)
    tool_w = np.asarray(compose(jnp.asarray(fr.base), compose(ref.pose, jnp.asarray(fr.platform))))
    target = tool_w[:, 2:5]
    t0 = time.perf_counter()
    jax.block_until_ready(rpsjax.compensate(target, g, fr).q)
    first = time.perf_counter() - t0
    comp, t_comp = timed(lambda: rpsjax.compensate(target, g, fr).q, args.repeats)
    _, t_ids = timed(lambda: rpsjax.ids(task, g).q, args.repeats)
    ok = np.abs(np.asarray(comp) - np.asarray(ref.q)).max(-1) <= 1e-9
    k = min(args.scipy, args.n)
    gn = numpy_geometry(g)
    start = tool_w[:k][:, [0, 1, 5]] + np.array([1e-3, 1e-3, 1e-2])
    t0 = time.perf_counter()
    qs = np.array([scipy_compensate(target[i], gn, fr.base, fr.platform, start[i]) for i in range(k)])
    t_scipy = (time.perf_counter() - t0) / k
    ok_scipy = np.abs(qs - np.asarray(ref.q)[:k]).max(-1) <= 1e-9
    result = {
        "command": f"python benchmarks/bench_compensate.py --n {args.n} --repeats {args.repeats} --scipy {k}",
        "device": jax.devices()[0].device_kind,
        "n": args.n,
        "compensate_per_s": args.n / t_comp,
        "ids_per_s": args.n / t_ids,
        "compensate_over_ids_time": t_comp / t_ids,
        "compensate_success": float(ok.mean()),
        "first_call_s": first,
        "scipy_per_s": 1.0 / t_scipy,
        "scipy_success": float(ok_scipy.mean()),
        "rpsjax_over_scipy": t_scipy * args.n / t_comp,
    }
    write_result(OUT, result)


if __name__ == "__main__":
    main()
