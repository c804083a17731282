"""Compiled batch sizes: how many programs a process compiles for many batch sizes, and what the
padding to a bucket costs against a program compiled for the exact size, and exact-size programs
at powers of two against sizes 64 either side of them (the buckets from 512 up are 64 over), with
an error set per problem.

    python benchmarks/bench_buckets.py [--sizes 1000] [--repeats 5]
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import numpy as np

import rpsjax
from rpsjax import _batching as batching
from rpsjax import _solve as solve
from rpsjax import testing


def median_time(fn, repeats):
    jax.block_until_ready(fn())
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, default=1000, help="distinct batch sizes, log-uniform in [1, 100000]")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--output", default=os.path.join(os.path.dirname(__file__), "results", "buckets_cpu.json"))
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    g = rpsjax.paper_case2()
    q = rng.uniform(1.75, 2.15, (100_000, 3))
    sizes = np.unique(np.round(np.exp(rng.uniform(0, np.log(100_000), 4 * args.sizes))).astype(int))
    sizes = rng.permutation(sizes)[: args.sizes]
    before = testing.compiled_solvers()
    t = time.perf_counter()
    for n in sizes:
        jax.block_until_ready(rpsjax.fds(q[:n], g).pose)
    many = {
        "sizes": int(len(sizes)),
        "largest": int(sizes.max()),
        "problems": int(sizes.sum()),
        "compiled_programs": int(testing.compiled_solvers() - before),
        "seconds": time.perf_counter() - t,
    }
    padding = []
    for n in (257, 1025, 4097, 16384, 16385, 20_000, 50_000, 100_000):
        x = q[:n]
        flat_x, flat_g, _, _, _ = batching.prepare("q", x, g, None)
        exact = median_time(lambda: solve.solve_batch(solve.FDS, flat_x, flat_g, None, solve.DEFAULT_MAX_STEPS), args.repeats)
        bucket = median_time(lambda: rpsjax.fds(x, g).pose, args.repeats)
        padding.append(
            {
                "n": n,
                "solved_as": [size for _, _, size in batching.chunks(n)],
                "exact_size_s": exact,
                "bucketed_s": bucket,
                "ratio": bucket / exact,
            }
        )
    # Exact-size programs at a power of two and 64 either side of it (see batching.BUCKETS), with an
    # error set per problem (the solver's arrays are then all per problem).
    aliasing = []
    per_problem = jax.tree_util.tree_map(np.asarray, testing.random_errors(rng, (1 << 15) + 64))
    for k in (10, 13, 15):
        row = {}
        for n in (1 << k, (1 << k) - 64, (1 << k) + 64):
            gn = jax.tree_util.tree_map(lambda a: a[:n], per_problem)
            flat_x, flat_g, _, _, _ = batching.prepare("q", q[:n], gn, None)
            row[str(n)] = n / median_time(
                lambda: solve.solve_batch(solve.FDS, flat_x, flat_g, None, solve.DEFAULT_MAX_STEPS), args.repeats
            )
        aliasing.append(row)
    result = {
        "aliasing_solves_per_s": aliasing,
        "command": f"python benchmarks/bench_buckets.py --sizes {args.sizes} --repeats {args.repeats}",
        "device": f"{jax.devices()[0].platform}, {os.cpu_count()} cores",
        "bucket_min": batching.BUCKET_MIN,
        "bucket_max": batching.BUCKET_MAX,
        "many_sizes": many,
        "padding": padding,
    }
    with open(args.output, "w") as f:
        json.dump(result, f, indent=1)
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
