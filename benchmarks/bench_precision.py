"""float64 against float32: throughput of the batched FDS and IDS and the float32 answers'
error against float64's, same problems, same process (x64 switched off after the float64 run).

Problems: random poses (z in [1.6, 2.1] m, psi, theta in [-15, 15] deg) with a random error set
per problem in the paper's box; q from the float64 IDS.

    python benchmarks/bench_precision.py [--n 1000000] [--repeats 3] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import warnings

import jax
import numpy as np
from timing import timed  # (benchmarks/, the folder of the script)

import rpsjax
from rpsjax import testing


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=1_000_000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument(
        "--json",
        default=os.path.join(
            os.path.dirname(os.path.abspath(__file__)), "results", f"precision_{jax.devices()[0].platform}.json"
        ),
    )
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    task = testing.random_tasks(rng, args.n)
    errors = {f: np.asarray(getattr(testing.random_errors(rng, args.n), f)) for f in rpsjax.FIELDS}
    rows = {}
    ref = {}
    for precision in ("float64", "float32"):
        jax.config.update("jax_enable_x64", precision == "float64")
        dtype = np.float64 if precision == "float64" else np.float32
        g = rpsjax.Geometry(**{f: v.astype(dtype) for f, v in errors.items()})
        t = task.astype(dtype)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # rpsjax warns once that float32 scales its tolerances
            inv, t_ids = timed(lambda: rpsjax.ids(t, g), args.repeats)
            q = (ref["q"] if precision == "float32" else np.asarray(inv.q)).astype(dtype)
            fwd, t_fds = timed(lambda: rpsjax.fds(q, g), args.repeats)
        pose_i, pose_f = np.asarray(inv.pose, np.float64), np.asarray(fwd.pose, np.float64)
        if precision == "float64":
            ref = {"q": np.asarray(inv.q), "ids": pose_i, "fds": pose_f}
        row = {
            "ids_per_s": args.n / t_ids,
            "fds_per_s": args.n / t_fds,
            "ids_converged": float(np.mean(np.asarray(inv.converged))),
            "fds_converged": float(np.mean(np.asarray(fwd.converged))),
        }
        if precision == "float32":
            for kind, pose in (("ids", pose_i), ("fds", pose_f)):
                d = np.abs(pose - ref[kind])
                row[f"{kind}_max_position_error_m"] = float(np.nanmax(d[:, :3]))
                row[f"{kind}_max_angle_error_rad"] = float(np.nanmax(d[:, 3:]))
        rows[precision] = row
        print(precision, json.dumps(row), flush=True)
    result = {
        "benchmark": "precision",
        "device": jax.devices()[0].platform,
        "n": args.n,
        "rows": rows,
        "command": "python benchmarks/bench_precision.py " + " ".join(sys.argv[1:]),
    }
    os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
    with open(args.json, "w") as f:
        json.dump(result, f, indent=1)


if __name__ == "__main__":
    main()
