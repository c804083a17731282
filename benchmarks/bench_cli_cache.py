"""Wall time of the ``rpsjax`` command in a fresh process: without the compilation cache, with
an empty one (it is filled), and with a warm one (medians of --repeats runs).

    python benchmarks/bench_cli_cache.py [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time

ROWS = "q1,q2,q3\n1.9,2.0,2.1\n1.8,1.9,2.0\n2.0,2.0,2.0\n1.95,1.95,1.95\n1.85,2.1,1.9\n"
COMMANDS = {"fds, 5 rows": ["fds"], "fds --all, 5 rows": ["fds", "--all"]}


def wall(cmd, env):
    t = time.perf_counter()
    subprocess.run(cmd, env=env, check=True, capture_output=True)
    return time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--output", default=os.path.join(os.path.dirname(__file__), "results", "cli_cache_cpu.json"))
    args = ap.parse_args()
    work = tempfile.mkdtemp()
    src = os.path.join(work, "q.csv")
    with open(src, "w") as f:
        f.write(ROWS)
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_")}
    rows = {}
    import_s = sorted(wall([sys.executable, "-c", "import rpsjax.cli"], env) for _ in range(args.repeats))[args.repeats // 2]
    for name, sub in COMMANDS.items():
        cache = os.path.join(work, "cache_" + sub[-1].strip("-"))
        cmd = lambda *flags: [sys.executable, "-m", "rpsjax.cli", *flags, *sub, "--input", src, "--output", os.path.join(work, "o.csv")]  # noqa: E731
        e = dict(env, RPSJAX_CACHE_DIR=cache)
        no = sorted(wall(cmd("--no-cache"), e) for _ in range(args.repeats))[args.repeats // 2]
        cold = wall(cmd(), e)
        warm = sorted(wall(cmd(), e) for _ in range(args.repeats))[args.repeats // 2]
        rows[name] = {"no_cache_s": no, "empty_cache_s": cold, "warm_cache_s": warm}
    shutil.rmtree(work)
    result = {"command": f"python benchmarks/bench_cli_cache.py --repeats {args.repeats}",
              "cpu_cores": os.cpu_count(), "import_rpsjax_cli_s": import_s, "rows": rows}
    with open(args.output, "w") as f:
        json.dump(result, f, indent=1)
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
