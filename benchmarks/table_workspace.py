"""Print the docs' workspace table from benchmarks/results/workspace_cpu.json and workspace_study_cpu.json."""

import json
import os

here = os.path.join(os.path.dirname(__file__), "results")
w = json.load(open(os.path.join(here, "workspace_cpu.json")))
s = json.load(open(os.path.join(here, "workspace_study_cpu.json")))
met = lambda ok: "met" if ok else "**missed**"  # noqa: E731
print(
    f"`{w['command']}` ({w['device']}): {w['points']:,} grid points in {w['seconds']:.2f} s "
    f"({w['points_per_s']:,.0f}/s; target {w['target_s']:g} s: {met(w['seconds'] <= w['target_s'])}).\n"
)
print(
    f"`{s['command']}` ({s['device']}; the paper's error box, {s['samples']:,} manipulators, {s['points']:,} grid points; "
    "solves/s, medians of the runs; the Monte Carlo engine on 16 of the grid's configurations with as many solves, "
    f"and on all of them with {s['mc_samples_all']} samples):\n"
)
print(
    "| commanded | reached by the nominal | by 50 % of the machines | by 99 % | 99 % volume (m rad^2) | "
    "study (solves/s) | montecarlo, 16 configurations | montecarlo, every grid point | "
    "overhead over montecarlo (target 25 %) |"
)
print("|---|---|---|---|---|---|---|---|---|")
for key, label in (("nominal", "at the nominal legs (uncalibrated)"), ("own", "by its own IDS (calibrated)")):
    r, v = s[key], s[key]["solves_per_s"]
    print(
        f"| {label} | {r['nominal_points']:,} ({r['nominal_volume_m_rad2']:.3f} m rad^2) | {r['points_50']:,} | "
        f"{r['points_99']:,} | {r['volume_99_m_rad2']:.3f} | {v['study']:,.0f} | {v['montecarlo_16']:,.0f} | "
        f"{v['montecarlo_all']:,.0f} | {100 * r['overhead']:.0f} %: {met(r['overhead'] <= 0.25)} |"
    )
