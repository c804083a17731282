"""What the paper's error box does to the workspace: ``rpsjax.workspace_study`` of the Case 2
manipulator with the limits of ``figures/workspace_limits.json`` over 4 x 50 x 50 tasks, 1,000
sampled manipulators (10^7 solves), both ways of commanding them; its time against the bare
batched solves of the same problems (``rpsjax.fds`` / ``rpsjax.ids`` on the same chunks).

    python benchmarks/bench_workspace_study.py [--samples 1000] [--n 50]
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import numpy as np

import rpsjax
from rpsjax import monte_carlo as mc
from rpsjax import tolerance as tol
from timing import write_result  # (benchmarks/, the folder of the script)

HERE = os.path.dirname(os.path.abspath(__file__))
OUT = os.path.join(HERE, "results", "workspace_study_cpu.json")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--samples", type=int, default=1000)
    ap.add_argument("--n", type=int, default=50)
    ap.add_argument("--chunk", type=int, default=32)
    args = ap.parse_args()
    g = rpsjax.paper_case2()
    lim = rpsjax.Limits.from_json(os.path.join(HERE, "..", "figures", "workspace_limits.json"))
    axes = (np.linspace(1.7, 2.15, 4), np.radians(np.linspace(-30, 30, args.n)), np.radians(np.linspace(-30, 30, args.n)))
    result = {"command": f"python benchmarks/bench_workspace_study.py --samples {args.samples} --n {args.n}",
              "device": jax.devices()[0].device_kind, "samples": args.samples, "points": 4 * args.n ** 2, "chunk": args.chunk}
    for commands in ("nominal", "own"):
        rpsjax.workspace_study(tol.PAPER_SPEC, g, lim, *axes, samples=args.chunk, commands=commands, chunk=args.chunk)  # warm-up
        t0 = time.perf_counter()
        st = rpsjax.workspace_study(tol.PAPER_SPEC, g, lim, *axes, samples=args.samples, commands=commands, chunk=args.chunk)
        t_study = time.perf_counter() - t0
        key, bound, sigma = jax.random.PRNGKey(0), jax.numpy.asarray(tol.PAPER_SPEC.bound), jax.numpy.asarray(tol.PAPER_SPEC.sigma)
        t0 = time.perf_counter()
        for lo in range(0, args.samples, args.chunk):
            index = jax.numpy.arange(lo, min(lo + args.chunk, args.samples), dtype=jax.numpy.int32)
            gs = jax.tree_util.tree_map(lambda a: a[:, None, :], tol.add_errors(g, mc.sample_errors(key, index, bound, sigma)))
            sol = (rpsjax.fds(np.asarray(st.nominal.solution.q)[None], gs) if commands == "nominal"
                   else rpsjax.ids(st.nominal.tasks[None], gs))
            jax.block_until_ready(sol.pose)
        t_solve = time.perf_counter() - t0
        result[commands] = {"seconds": t_study, "bare_solves_seconds": t_solve, "overhead": t_study / t_solve - 1,
                            "solves_per_s": args.samples * st.fraction.size / t_study,
                            "nominal_volume_m_rad2": st.nominal.volume, "volume_99_m_rad2": st.volume,
                            "nominal_points": int(st.nominal.reachable.sum()), "points_99": int(st.reached.sum()),
                            "points_50": int((st.fraction >= 0.5).sum())}
    write_result(OUT, result)


if __name__ == "__main__":
    main()
