"""Start-up: wall time of the ``rpsjax`` command in a fresh process without the compilation
cache, with an empty one (it is filled) and with a warm one (medians of --repeats runs; one run
each for the study), and the first ``fds`` / ``ids`` call of a fresh Python process on a new
shape with no cache (the call alone, after the import).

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

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
Q_ROWS = "q1,q2,q3\n1.9,2.0,2.1\n1.8,1.9,2.0\n2.0,2.0,2.0\n1.95,1.95,1.95\n1.85,2.1,1.9\n"
TASK_ROWS = "z,psi,theta\n1.9,0.1,0.0\n1.8,0.0,0.1\n2.0,-0.1,0.05\n1.95,0.0,0.0\n1.85,0.05,-0.1\n"
TOLERANCE = ["tolerance", "--spec", os.path.join(ROOT, "figures", "tolerance_paper_box.json"), "--q", "1.778,2.159,1.956"]
FIRST_CALL = """
import time, numpy as np, jax
jax.config.update("jax_enable_x64", True)
import rpsjax
x = np.array({x})
t = time.perf_counter()
jax.block_until_ready(rpsjax.{fn}(x, rpsjax.Geometry.nominal()).pose)
print(time.perf_counter() - t)
"""


def _measurements(n: int) -> str:
    """A CSV of ``n`` simulated pose readings of the paper's Case 2 manipulator (20 um, 0.1 mrad)."""
    import numpy as np

    import rpsjax
    from rpsjax import testing

    rng = np.random.default_rng(0)
    g = rpsjax.paper_case2()
    q = testing.reachable_q(rng, g, n)
    measured, _ = testing.simulate(q, g, rpsjax.Frames.identity(), noise=(2e-5, 1e-4), rng=rng)
    rows = ["q1,q2,q3,x,y,z,psi,theta,phi"] + [",".join(f"{v:.9f}" for v in (*a, *b)) for a, b in zip(q, measured)]
    return "\n".join(rows) + "\n"


def wall(cmd, env):
    t = time.perf_counter()
    subprocess.run(cmd, env=env, check=True, capture_output=True)
    return time.perf_counter() - t


def median(values):
    values = sorted(values)
    return values[len(values) // 2]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--output", default=os.path.join(ROOT, "benchmarks", "results", "cli_cache_cpu.json"))
    args = ap.parse_args()
    work = tempfile.mkdtemp()
    inputs = {}
    for name, text in (("q", Q_ROWS), ("task", TASK_ROWS)):
        inputs[name] = os.path.join(work, name + ".csv")
        with open(inputs[name], "w") as f:
            f.write(text)
    inputs["measurements"] = os.path.join(work, "measurements.csv")
    with open(inputs["measurements"], "w") as f:
        f.write(_measurements(40))
    out = os.path.join(work, "out")
    commands = {  # name: (arguments, runs)
        "fds, 5 rows": (["fds", "--input", inputs["q"], "--output", out + ".csv"], args.repeats),
        "ids, 5 rows": (["ids", "--input", inputs["task"], "--output", out + ".csv"], args.repeats),
        "fds --all, 5 rows": (["fds", "--all", "--input", inputs["q"], "--output", out + ".csv"], args.repeats),
        "tolerance, one configuration": (TOLERANCE + ["--output", out + ".json"], args.repeats),
        "calibrate, 40 pose rows": (
            ["calibrate", "--measurements", inputs["measurements"], "--sigma", "2e-5,1e-4", "--output", out + ".json"],
            args.repeats,
        ),
        "study, the paper's": (["study", "--out", os.path.join(work, "study")], 1),
    }
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_")}
    rows = {}
    import_s = median(wall([sys.executable, "-c", "import rpsjax.cli"], env) for _ in range(args.repeats))
    for name, (sub, runs) in commands.items():
        e = dict(env, RPSJAX_CACHE_DIR=os.path.join(work, "cache_" + name.split(",")[0].replace(" ", "")))
        cmd = lambda *flags: [sys.executable, "-m", "rpsjax.cli", *flags, *sub]  # noqa: E731
        no = median(wall(cmd("--no-cache"), e) for _ in range(runs))
        cold = wall(cmd(), e)
        warm = median(wall(cmd(), e) for _ in range(runs))
        rows[name] = {"no_cache_s": no, "empty_cache_s": cold, "warm_cache_s": warm, "runs": runs}
        print(name, rows[name], flush=True)
    first = {}
    for fn, x in (("fds", [[1.9, 2.0, 2.1]] * 5), ("ids", [[1.9, 0.1, 0.0]] * 5)):
        code = FIRST_CALL.format(fn=fn, x=x)
        first[fn] = median(
            float(
                subprocess.run(
                    [sys.executable, "-c", code], env=dict(env, RPSJAX_NO_CACHE="1"), check=True, capture_output=True, text=True
                ).stdout.split()[-1]
            )
            for _ in range(args.repeats)
        )
    shutil.rmtree(work)
    result = {
        "command": f"python benchmarks/bench_cli_cache.py --repeats {args.repeats}",
        "cpu_cores": os.cpu_count(),
        "import_rpsjax_cli_s": import_s,
        "rows": rows,
        "first_call_no_cache_s": first,
    }
    with open(args.output, "w") as f:
        json.dump(result, f, indent=1)
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
