"""Print the README's command start-up table from benchmarks/results/cli_cache_cpu.json."""

import json
import os

with open(os.path.join(os.path.dirname(__file__), "results", "cli_cache_cpu.json")) as f:
    d = json.load(f)
print(f"`{d['command']}` ({d['cpu_cores']} cores; wall seconds of a fresh process, medians):\n")
print("| command | `--no-cache` | empty cache (filled) | warm cache |")
print("|---|---|---|---|")
for name, r in d["rows"].items():
    cmd, rows_text = name.split(', ')
    print(f"| `rpsjax {cmd}` ({rows_text}) | {r['no_cache_s']:.1f} | {r['empty_cache_s']:.1f} | {r['warm_cache_s']:.1f} |")
print(f"\nOf a warm run, {d['import_rpsjax_cli_s']:.1f} s is importing JAX and rpsjax; most of the rest is tracing "
      "the solver in Python, which JAX does before it can look the program up in the cache.")
