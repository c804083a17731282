"""Workspace points per second: ``rpsjax.workspace`` of the paper's Case 2 manipulator with a
set of limits on a grid of 100 x 100 x 100 tasks (the IDS, the margins to every limit, both
singularity measures, the connected region), after a warm-up call on the same grid.

    python benchmarks/bench_workspace.py [--n 100] [--repeats 3]
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import numpy as np
from timing import write_result  # (benchmarks/, the folder of the script)

import rpsjax

OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "workspace_cpu.json")
LIMITS = rpsjax.Limits(q_min=1.6, q_max=2.3, lam_min=0.6, lam_max=2.6, cone=0.6, leg_diameter=0.05)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    g = rpsjax.paper_case2()
    axes = (np.linspace(1.4, 2.4, args.n), np.radians(np.linspace(-40, 40, args.n)), np.radians(np.linspace(-40, 40, args.n)))
    t0 = time.perf_counter()
    w = rpsjax.workspace(g, LIMITS, *axes)
    first = time.perf_counter() - t0
    ts = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        w = rpsjax.workspace(g, LIMITS, *axes)
        ts.append(time.perf_counter() - t0)
    t = float(np.median(ts))
    result = {
        "command": f"python benchmarks/bench_workspace.py --n {args.n} --repeats {args.repeats}",
        "device": jax.devices()[0].device_kind,
        "points": len(w.tasks),
        "seconds": t,
        "points_per_s": len(w.tasks) / t,
        "first_call_s": first,
        "target_s": 2.0,
        "limits": LIMITS.to_dict(),
        "volume_m_rad2": w.volume,
        "free_volume_m_rad2": w.free_volume,
        "reachable_fraction": float(w.reachable.mean()),
    }
    write_result(OUT, result)


if __name__ == "__main__":
    main()
