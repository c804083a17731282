"""What the paper's error box does to the workspace: ``rpsjax.workspace_study`` of the Case 2
manipulator with the limits of ``figures/workspace_limits.json`` over 4 x 50 x 50 tasks, 1,000
sampled manipulators (10^7 solves), both ways of commanding them; its rate against the Monte
Carlo engine's in the same process, alternating: ``rpsjax.montecarlo`` of the same error
distribution on 16 configurations of the grid (its usual shape: few configurations, many
samples, 65,536 solves per chunk) with as many solves, and on all the grid's configurations
(fewer samples: the engine's statistics per configuration cost more than the solves there).

    python benchmarks/bench_workspace_study.py [--samples 1000] [--n 50] [--repeats 2]
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import numpy as np
from timing import write_result  # (benchmarks/, the folder of the script)

import rpsjax
from rpsjax import _tolerance as tol

HERE = os.path.dirname(os.path.abspath(__file__))
OUT = os.path.join(HERE, "results", "workspace_study_cpu.json")


def _rates(commands, g, lim, axes, samples, mc_samples):
    """Solves per second of the study and of ``montecarlo`` on few and on all configurations."""
    t0 = time.perf_counter()
    st = rpsjax.workspace_study(
        tol.PAPER_SPEC, g, lim, *axes, samples=samples, commands=commands, run=rpsjax.RunSettings(progress=False)
    )
    rates = {"study": samples * st.fraction.size / (time.perf_counter() - t0)}
    where = np.asarray(st.nominal.solution.q) if commands == "nominal" else st.nominal.tasks
    kw = "q" if commands == "nominal" else "task"
    pick = np.linspace(0, len(where) - 1, 16).astype(int)
    for name, x, n in (("montecarlo_16", where[pick], samples * len(where) // 16), ("montecarlo_all", where, mc_samples)):
        t0 = time.perf_counter()
        rpsjax.montecarlo(tol.PAPER_SPEC, g, samples=n, progress=False, **{kw: x})
        rates[name] = n * len(x) / (time.perf_counter() - t0)
    return st, rates


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--samples", type=int, default=1000)
    ap.add_argument("--n", type=int, default=50)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--mc-samples", type=int, default=60, help="samples of montecarlo on every grid point")
    args = ap.parse_args()
    g = rpsjax.paper_case2()
    lim = rpsjax.Limits.from_json(os.path.join(HERE, "..", "figures", "workspace_limits.json"))
    axes = (np.linspace(1.7, 2.15, 4), np.radians(np.linspace(-30, 30, args.n)), np.radians(np.linspace(-30, 30, args.n)))
    result = {
        "command": f"python benchmarks/bench_workspace_study.py --samples {args.samples} --n {args.n} --repeats {args.repeats}",
        "device": jax.devices()[0].device_kind,
        "samples": args.samples,
        "points": 4 * args.n**2,
        "mc_samples_all": args.mc_samples,
    }
    for commands in ("nominal", "own"):
        _rates(commands, g, lim, axes, 16, 16)  # warm-up: compiles
        runs = [_rates(commands, g, lim, axes, args.samples, args.mc_samples) for _ in range(args.repeats)]
        st = runs[-1][0]
        rates = {k: float(np.median([r[k] for _, r in runs])) for k in runs[0][1]}
        result[commands] = {
            "solves_per_s": rates,
            "runs": [r for _, r in runs],
            "overhead": rates["montecarlo_16"] / rates["study"] - 1,
            "nominal_volume_m_rad2": st.nominal.volume,
            "volume_99_m_rad2": st.volume,
            "nominal_points": int(st.nominal.reachable.sum()),
            "points_99": int(st.reached.sum()),
            "points_50": int((st.fraction >= 0.5).sum()),
        }
    write_result(OUT, result)


if __name__ == "__main__":
    main()
