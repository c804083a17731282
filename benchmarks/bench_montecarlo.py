"""Monte Carlo throughput against the plain batched FDS, and peak memory against sample count.

Throughput: ``rpsjax.montecarlo`` (sampling, chunking, statistics, checkpoints written to disk)
in solves per second, against ``rpsjax.fds`` on a batch of the same size with one random error
set per problem (the same solves, without the rest), medians of several runs in one process.
Memory: peak resident set size of a whole run in a fresh process, 1M against 10M samples.

    python benchmarks/bench_montecarlo.py [--configs 1] [--chunks 8] [--repeats 5] [--rss 1000000,10000000]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time

import jax
import numpy as np

import rpsjax
from rpsjax import _monte_carlo as mc
from rpsjax import _tolerance as tol

# The paper's box scaled to a realistic shop tolerance: +-0.25 deg, +-0.13 mm.
SPEC = {
    f: {"bound": 0.1 * (rpsjax._geometry.ERROR_LENGTH if f in rpsjax._geometry.LENGTH_FIELDS else rpsjax._geometry.ERROR_ANGLE)}
    for f in ("zeta", "kappa", "gamma", "alpha", "beta", "r_p", "r_b", "dq")
}
Q = np.array([[1.956, 1.956, 1.956], [1.778, 2.159, 1.956], [1.85, 2.05, 1.9], [2.05, 1.8, 2.0]])
SOLVES_PER_CHUNK = 65536


def median_time(fn, repeats):
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def throughput(configs, chunks, repeats):
    q = Q[:configs]
    spec = tol.tolerance_spec(SPEC)
    g = rpsjax.Geometry.nominal()
    chunk = SOLVES_PER_CHUNK // configs
    samples = chunk * chunks
    # Plain batched FDS: the same number of solves per call as one chunk, per-problem error sets.
    rng = np.random.default_rng(0)
    delta = rng.uniform(-1, 1, (chunk, 22)) * spec.box
    geoms = rpsjax.with_parameters(g, rpsjax.parameters(g) + delta)
    geoms = jax.tree_util.tree_map(lambda a: jax.numpy.repeat(a, configs, 0), geoms)
    qq = jax.numpy.asarray(np.tile(q, (chunk, 1)))
    jax.block_until_ready(rpsjax.fds(qq, geoms).pose)
    mc.montecarlo(spec, g, q=q, samples=chunk, run=rpsjax.RunSettings(chunk=chunk, progress=False))  # compile

    def plain_run():  # as many solves as one Monte Carlo run
        for _ in range(chunks):
            jax.block_until_ready(rpsjax.fds(qq, geoms).pose)

    # Interleaved, so that drift of the machine's speed hits both alike.
    t_plain, t_mc = [], []
    with tempfile.TemporaryDirectory() as d:
        for r in range(repeats):
            t_plain.append(median_time(plain_run, 1))
            t_mc.append(
                median_time(
                    lambda: mc.montecarlo(
                        spec,
                        g,
                        q=q,
                        samples=samples,
                        seed=r,
                        run=rpsjax.RunSettings(out=os.path.join(d, str(r)), chunk=chunk, progress=False),
                    ),
                    1,
                )
            )
    ratio = float(np.median(np.asarray(t_plain) / np.asarray(t_mc)))
    t_plain, t_mc = float(np.median(t_plain)) / chunks, float(np.median(t_mc))
    plain = chunk * configs / t_plain
    sampled = samples * configs / t_mc
    return {
        "configs": configs,
        "chunk_samples": chunk,
        "samples_per_run": samples,
        "plain_fds_solves_per_s": plain,
        "montecarlo_solves_per_s": sampled,
        "montecarlo_samples_per_s": samples / t_mc,
        "overhead": 1.0 - ratio,
    }


def rss_child(samples):
    """Run one study in this process and print its peak RSS (MiB)."""
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        mc.montecarlo(
            tol.tolerance_spec(SPEC),
            rpsjax.Geometry.nominal(),
            q=Q[:1],
            samples=samples,
            run=rpsjax.RunSettings(out=d, progress=False),
        )
        wall = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    print(json.dumps({"samples": samples, "peak_rss_mib": peak, "wall_s": wall}))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--configs", type=int, default=1)
    ap.add_argument("--chunks", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--rss", default="1000000,10000000")
    ap.add_argument("--rss-child", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--output", help="write the results as JSON here")
    args = ap.parse_args()
    if args.rss_child:
        return rss_child(args.rss_child)
    out = {
        "device": jax.devices()[0].device_kind,
        "throughput": throughput(args.configs, args.chunks, args.repeats),
        "command": "python benchmarks/bench_montecarlo.py " + " ".join(sys.argv[1:]),
    }
    t = out["throughput"]
    print(
        f"plain batched FDS: {t['plain_fds_solves_per_s']:,.0f} solves/s; montecarlo: {t['montecarlo_solves_per_s']:,.0f} "
        f"solves/s ({t['montecarlo_samples_per_s']:,.0f} samples/s x {t['configs']} configurations); "
        f"overhead {t['overhead']:.1%}"
    )
    out["memory"] = []
    for n in (int(s) for s in args.rss.split(",") if s):
        r = subprocess.run([sys.executable, __file__, "--rss-child", str(n)], capture_output=True, text=True, check=True)
        out["memory"].append(json.loads(r.stdout.strip().splitlines()[-1]))
        m = out["memory"][-1]
        print(f"{n:,} samples: peak RSS {m['peak_rss_mib']:,.0f} MiB, {m['wall_s']:.1f} s")
    if len(out["memory"]) >= 2:
        print(f"peak RSS ratio {out['memory'][-1]['peak_rss_mib'] / out['memory'][0]['peak_rss_mib']:.3f}")
    if args.output:
        with open(args.output, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
