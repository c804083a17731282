"""The cost of one problem per call from Python: ``rpsjax.fds``, ``rpsjax.ids`` and
``rpsjax.compensate`` as a controller or a jog dialog calls them (argument checks, the compiled
solve, results as JAX arrays), against the same call inside ``jax.jit`` (the geometry and frames
closed over: only the problem's three numbers go in) and scipy's ``root`` on the same equations.

Calls alternate between the public function and the jitted one, so that the machine's noise
falls on both; medians of ``--repeats`` rounds. Target: the public call within 3x of the jitted.

    python benchmarks/bench_single_call.py [--repeats 400]
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import numpy as np
from bench_compensate import scipy_compensate  # (benchmarks/, the folder of the script)
from timing import write_result  # (benchmarks/, the folder of the script)

import rpsjax
from rpsjax import testing
from rpsjax.testing import numpy_geometry

OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "single_call_cpu.json")


def alternating(fns, repeats):
    """Median seconds of each of ``fns`` (each waited for), called in turn ``repeats`` times."""
    for f in fns:
        jax.block_until_ready(f())
    ts = [[] for _ in fns]
    for _ in range(repeats):
        for t, f in zip(ts, fns):
            t0 = time.perf_counter()
            jax.block_until_ready(f())
            t.append(time.perf_counter() - t0)
    return [float(np.median(t)) for t in ts]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=400)
    args = ap.parse_args()
    g = rpsjax.paper_case2()
    fr = testing.random_frames(np.random.default_rng(0))
    task = np.array([2.0, 0.1, -0.1])
    q = np.asarray(rpsjax.ids(task, g).q)
    target = np.asarray(rpsjax.compensate(task, g, rpsjax.Frames(fr.base, np.zeros(6)), tool=fr.platform).tool)[2:5]
    calls = {
        "fds": (lambda: rpsjax.fds(q, g).pose, jax.jit(lambda x: rpsjax.fds(x, g).pose), q),
        "ids": (lambda: rpsjax.ids(task, g).pose, jax.jit(lambda x: rpsjax.ids(x, g).pose), task),
        "compensate": (lambda: rpsjax.compensate(target, g, fr).q, jax.jit(lambda x: rpsjax.compensate(x, g, fr).q), target),
    }
    result = {
        "command": f"python benchmarks/bench_single_call.py --repeats {args.repeats}",
        "device": jax.devices()[0].device_kind,
        "calls": {},
    }
    for name, (public, jitted, x) in calls.items():
        t_public, t_jit = alternating([public, lambda jitted=jitted, x=x: jitted(x)], args.repeats)
        result["calls"][name] = {"public_us": 1e6 * t_public, "jitted_us": 1e6 * t_jit, "public_over_jitted": t_public / t_jit}
    gn = numpy_geometry(g)
    tool_w = np.asarray(rpsjax.compensate(target, g, fr).tool)
    t0 = time.perf_counter()
    for _ in range(50):
        scipy_compensate(
            target, gn, np.asarray(fr.base), np.asarray(fr.platform), tool_w[[0, 1, 5]] + np.array([1e-3, 1e-3, 1e-2])
        )
    result["calls"]["compensate"]["scipy_root_us"] = 1e6 * (time.perf_counter() - t0) / 50
    write_result(OUT, result)


if __name__ == "__main__":
    main()
