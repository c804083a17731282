"""Print the docs' start-up table from benchmarks/results/cli_cache_cpu.json."""

import json
import os

with open(os.path.join(os.path.dirname(__file__), "results", "cli_cache_cpu.json")) as f:
    d = json.load(f)
TARGETS = {
    "fds, 5 rows": (None, 1.5),
    "tolerance, one configuration": (10, 3),
    "calibrate, 40 pose rows": (10, 3),
    "study, the paper's": (25, 10),
}
print(f"`{d['command']}` ({d['cpu_cores']} cores; wall seconds of a fresh process, medians):\n")
print("| command | `--no-cache` | empty cache (filled) | warm cache | target (no cache / warm) |")
print("|---|---|---|---|---|")


def verdict(value, target):
    return "" if target is None else f"{target} s: {'met' if value <= target else '**missed**'}"


for name, r in d["rows"].items():
    cmd, what = name.split(", ")
    cold, warm = TARGETS.get(name, (None, None))
    goal = " / ".join(v for v in (verdict(r["no_cache_s"], cold), verdict(r["warm_cache_s"], warm)) if v)
    print(f"| `rpsjax {cmd}` ({what}) | {r['no_cache_s']:.1f} | {r['empty_cache_s']:.1f} | {r['warm_cache_s']:.1f} | {goal} |")
first = d["first_call_no_cache_s"]
print(
    f"\nOf a warm run, {d['import_rpsjax_cli_s']:.1f} s is importing JAX and rpsjax; most of the rest is loading "
    "the programs: the stored traced ones (`rpsjax-programs/` in the cache folder) lowered again, the compiled ones "
    "read from the cache. "
    f"In Python, the first call on a new shape in a fresh process without the cache (the call alone): "
    f"`fds` {first['fds']:.1f} s, `ids` {first['ids']:.1f} s (target 3 s: "
    f"{'met' if max(first.values()) <= 3 else '**missed**'})."
)
