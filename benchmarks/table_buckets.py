"""Print the README's batch-size table from benchmarks/results/buckets_cpu.json."""

import json
import os

with open(os.path.join(os.path.dirname(__file__), "results", "buckets_cpu.json")) as f:
    d = json.load(f)
m = d["many_sizes"]
print(f"`{d['command']}` ({d['device']}, Case 2 errors):\n")
print(f"{m['sizes']} distinct batch sizes up to {m['largest']:,} ({m['problems']:,} FDS problems) in one process: "
      f"**{m['compiled_programs']} compiled programs**, {m['seconds']:.0f} s in all.\n")
print("| problems | solved as | exact-size program (s) | bucketed (s) | ratio |")
print("|---|---|---|---|---|")
for r in d["padding"]:
    print(f"| {r['n']:,} | {' + '.join(f'{s:,}' for s in r['solved_as'])} | {r['exact_size_s']:.4f} | {r['bucketed_s']:.4f} | {r['ratio']:.2f} |")
