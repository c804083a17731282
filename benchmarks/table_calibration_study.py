"""Docs table of benchmarks/results/calibration_study_cpu.json (a study's rate against plain calibrate)."""

import json
import os

path = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "calibration_study_cpu.json")
r = json.load(open(path))
p, s = r["plain_calibrate"], r["study"]
print(f"`{r['command']}` ({r['device']}; batches of {r['chunk']} calibrations, {r['configurations']} pose measurements each):\n")
print("| | calibrations/s (median) | first call (s; the persistent compilation cache on, as left by earlier runs) |")
print("|---|---|---|")
print(f"| `rpsjax.calibrate`, measurements given | {p['calibrations_per_second']:.1f} | {p['first_call_seconds']:.1f} |")
print(
    f"| `rpsjax.calibration_study`, {s['samples']} samples, everything included | {s['calibrations_per_second']:.1f} | {s['first_call_seconds']:.1f} |"
)
mem = r["peak_rss_mib"]
sizes = sorted(mem, key=int)
print(
    f"\nOverhead of the study: {r['overhead']:.0%} (target 20%: {'met' if r['overhead'] <= 0.2 else 'missed'}). "
    f"Peak memory of a fresh process: {mem[sizes[0]]:.0f} MiB for {int(sizes[0]):,} samples, "
    f"{mem[sizes[-1]]:.0f} MiB for {int(sizes[-1]):,}."
)
