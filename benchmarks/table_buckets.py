"""Print the docs' batch-size table from benchmarks/results/buckets_cpu.json."""

import json
import os

with open(os.path.join(os.path.dirname(__file__), "results", "buckets_cpu.json")) as f:
    d = json.load(f)
m = d["many_sizes"]
print(f"`{d['command']}` ({d['device']}, Case 2 errors):\n")
print(
    f"{m['sizes']} distinct batch sizes up to {m['largest']:,} ({m['problems']:,} FDS problems) in one process: "
    f"**{m['compiled_programs']} compiled programs**, {m['seconds']:.0f} s in all.\n"
)
print("| problems | solved as | exact-size program (s) | bucketed (s) | ratio |")
print("|---|---|---|---|---|")
for r in d["padding"]:
    print(
        f"| {r['n']:,} | {' + '.join(f'{s:,}' for s in r['solved_as'])} | {r['exact_size_s']:.4f} | {r['bucketed_s']:.4f} | {r['ratio']:.2f} |"
    )
if d.get("aliasing_solves_per_s"):
    print(
        "\nExact-size programs (FDS solves per second, median, an error set per problem) at a power of two "
        "and 64 either side of it:\n"
    )
    print("| power of two | solves/s | 64 fewer | solves/s | 64 more (the bucket) | solves/s | more / power |")
    print("|---|---|---|---|---|---|---|")
    for row in d["aliasing_solves_per_s"]:
        (a, ra), (b, rb), (c, rc) = row.items()
        print(f"| {int(a):,} | {ra:,.0f} | {int(b):,} | {rb:,.0f} | {int(c):,} | {rc:,.0f} | {rc / ra:.2f} |")
