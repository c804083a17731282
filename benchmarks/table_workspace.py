"""Print the README's workspace table from benchmarks/results/workspace_cpu.json and workspace_study_cpu.json."""

import json
import os

here = os.path.join(os.path.dirname(__file__), "results")
w = json.load(open(os.path.join(here, "workspace_cpu.json")))
s = json.load(open(os.path.join(here, "workspace_study_cpu.json")))
met = lambda ok: "met" if ok else "**missed**"  # noqa: E731
print(f"`{w['command']}` ({w['device']}): {w['points']:,} grid points in {w['seconds']:.2f} s "
      f"({w['points_per_s']:,.0f}/s; target {w['target_s']:g} s: {met(w['seconds'] <= w['target_s'])}).\n")
print(f"`{s['command']}` ({s['device']}; the paper's error box, {s['samples']:,} manipulators, {s['points']:,} grid points):\n")
print("| commanded | reached by the nominal | by 50 % of the machines | by 99 % | 99 % volume (m rad^2) | "
      "study time (s) | overhead over the bare solves (target 25 %) |")
print("|---|---|---|---|---|---|---|")
for key, label in (("nominal", "at the nominal legs (uncalibrated)"), ("own", "by its own IDS (calibrated)")):
    r = s[key]
    print(f"| {label} | {r['nominal_points']:,} ({r['nominal_volume_m_rad2']:.3f} m rad^2) | {r['points_50']:,} | "
          f"{r['points_99']:,} | {r['volume_99_m_rad2']:.3f} | {r['seconds']:.1f} | "
          f"{100 * r['overhead']:.0f} %: {met(r['overhead'] <= 0.25)} |")
