"""FDS speed of two commits, side by side: each measurement in a fresh process, the commits
alternating, so that the machine's drift and noise fall on both alike.

Each commit is checked out into a temporary git worktree; a measurement imports rpsjax from
there and times ``rpsjax.fds`` on random leg lengths in [1.8, 2.1] m with errors uniform in the
paper's box (one set per problem or one shared), after two warm-up calls: the median of 9
calls, in solves per second. The summary is the ratio of the medians over the runs.

    python benchmarks/ab.py de3bbc4 HEAD [--runs 5] [--rows 20000:per,20000:shared,16384:per]
        [--inputs jnp|numpy] [--exact-size] [--json benchmarks/results/ab_cpu.json]

Only ``rpsjax.fds`` and ``rpsjax.Geometry.nominal`` are used, so any commit of the project can
be measured against any other.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)

MEASURE = r"""
import inspect, json, math, sys, time
import numpy as np
import jax, jax.numpy as jnp
import rpsjax
n, errors, inputs = int(sys.argv[1]), sys.argv[2], sys.argv[3]
kw = {"exact_size": True} if sys.argv[4] == "1" and "exact_size" in inspect.signature(rpsjax.fds).parameters else {}
rng = np.random.default_rng(0)
q = rng.uniform(1.8, 2.1, (n, 3))
angle, length = math.radians(2.5), 1.3e-3
shape = (n, 3) if errors == "per" else (3,)
box = lambda size: rng.uniform(-size, size, shape)
g = rpsjax.Geometry.nominal()
g = rpsjax.Geometry(r_b=g.r_b + box(length), r_p=g.r_p + box(length), alpha=g.alpha + box(angle),
                    beta=g.beta + box(angle), zeta=box(angle), kappa=box(angle), gamma=box(angle), dq=box(length))
if inputs == "jnp":
    q, g = jnp.asarray(q), jax.tree_util.tree_map(jnp.asarray, g)
for _ in range(2):
    jax.block_until_ready(rpsjax.fds(q, g, **kw))
times = []
for _ in range(9):
    t = time.perf_counter()
    s = jax.block_until_ready(rpsjax.fds(q, g, **kw))
    times.append(time.perf_counter() - t)
print(json.dumps({"solves_per_s": n / float(np.median(times)), "converged": float(np.mean(np.asarray(s.converged))),
                  "exact_size": bool(kw)}))
"""


def git(*args) -> str:
    return subprocess.run(["git", "-C", ROOT, *args], check=True, capture_output=True, text=True).stdout.strip()


def measure(tree: str, n: int, errors: str, inputs: str, exact_size: bool = False) -> dict:
    env = dict(os.environ, PYTHONPATH=tree)
    out = subprocess.run(
        [sys.executable, "-c", MEASURE, str(n), errors, inputs, str(int(exact_size))],
        env=env,
        check=True,
        capture_output=True,
        text=True,
        cwd=tree,
    ).stdout
    return json.loads(out.strip().splitlines()[-1])


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("a", help="the reference commit")
    p.add_argument("b", help="the commit compared with it")
    p.add_argument("--runs", type=int, default=5, help="fresh processes per commit and row")
    p.add_argument("--rows", default="20000:per,20000:shared,16384:per", help="problems:per|shared, comma-separated")
    p.add_argument("--inputs", choices=("jnp", "numpy"), default="jnp")
    p.add_argument(
        "--exact-size",
        action="store_true",
        help="call fds(..., exact_size=True) where the commit has it (the solver compiled for the size)",
    )
    p.add_argument("--json", default=os.path.join(HERE, "results", "ab_cpu.json"))
    args = p.parse_args(argv)
    rows = [(int(r.split(":")[0]), r.split(":")[1]) for r in args.rows.split(",")]
    commits = {name: git("rev-parse", "--short", name) for name in (args.a, args.b)}
    result = {
        "command": "python benchmarks/ab.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "commits": commits,
        "inputs": args.inputs,
        "exact_size": args.exact_size,
        "runs": args.runs,
        "rows": [],
    }
    with tempfile.TemporaryDirectory() as tmp:
        trees = {}
        for name, sha in commits.items():
            trees[name] = os.path.join(tmp, sha)
            git("worktree", "add", "--detach", trees[name], sha)
        try:
            for n, errors in rows:
                rates = {name: [] for name in commits}
                for run in range(args.runs):
                    for name in commits:
                        rates[name].append(measure(trees[name], n, errors, args.inputs, args.exact_size)["solves_per_s"])
                        print(f"{n} {errors} run {run + 1} {name}: {rates[name][-1]:,.0f}/s", flush=True)
                med = {name: statistics.median(v) for name, v in rates.items()}
                row = {
                    "problems": n,
                    "errors": errors,
                    "solves_per_s": rates,
                    "median": med,
                    "ratio_b_over_a": med[args.b] / med[args.a],
                }
                result["rows"].append(row)
                print(f"{n} {errors}: {args.b} / {args.a} = {row['ratio_b_over_a']:.2f}", flush=True)
        finally:
            for tree in trees.values():
                git("worktree", "remove", "--force", tree)
    os.makedirs(os.path.dirname(args.json), exist_ok=True)
    with open(args.json, "w") as f:
        json.dump(result, f, indent=1)
        f.write("\n")


if __name__ == "__main__":
    main()
