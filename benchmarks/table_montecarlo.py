"""Docs table of benchmarks/results/montecarlo_cpu.json (Monte Carlo against the plain batched FDS)."""

import json
import os

r = json.load(open(os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "montecarlo_cpu.json")))
t = r["throughput"]
print(
    f"`{r.get('command', 'python benchmarks/bench_montecarlo.py --repeats 9 --output benchmarks/results/montecarlo_cpu.json')}` "
    f"({r['device']}; {t['configs']} configuration, chunks of {t['chunk_samples']:,} samples):\n"
)
print("| | solves per second (median) |")
print("|---|---|")
print(f"| plain `rpsjax.fds`, {t['chunk_samples']:,} problems per call | {t['plain_fds_solves_per_s']:,.0f} |")
print(f"| `rpsjax.montecarlo` (sampling, statistics, checkpoints) | {t['montecarlo_solves_per_s']:,.0f} |")
print(f"| overhead | {t['overhead']:.1%} (target 15%: {'met' if t['overhead'] <= 0.15 else 'missed'}) |")
if len(r.get("memory", [])) >= 2:
    a, b = r["memory"][0], r["memory"][-1]
    print(
        f"\nPeak resident memory of a whole run in a fresh process: {a['peak_rss_mib']:,.0f} MiB for {a['samples']:,} samples, "
        f"{b['peak_rss_mib']:,.0f} MiB for {b['samples']:,}."
    )
