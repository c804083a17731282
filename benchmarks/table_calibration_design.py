"""Docs table of benchmarks/results/calibration_design.json (designed vs random configurations)."""

import json
import os

path = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "calibration_design.json")
r = json.load(open(path))
print(
    f"`{r['command']}` (95th percentile of the measured frame's position error after calibration, um;"
    " median / worst over 75 validation configurations; in brackets the calibrations that converged within"
    " 50 Levenberg steps and count):\n"
)
noises = sorted({tuple(x["noise"]) for x in r["rows"]})
head = "| n | noise amplification, designed / random |" + "".join(
    f" {n[0] * 1e6:g} um, {n[1] * 1e3:g} mrad: designed | random | ratio |" for n in noises
)
print(head)
print("|---" * (2 + 3 * len(noises)) + "|")
for n in sorted({x["n"] for x in r["rows"]}):
    get = lambda s, noise: next(x for x in r["rows"] if x["n"] == n and x["set"] == s and tuple(x["noise"]) == noise)  # noqa: E731
    cells = [f"{get('designed', noises[0])['noise_amplification']:.3g} / {get('random', noises[0])['noise_amplification']:.3g}"]
    for noise in noises:
        d, q = get("designed", noise), get("random", noise)
        cells += [
            f"{d['p95_position_median_m'] * 1e6:.3g} / {d['p95_position_worst_m'] * 1e6:.3g} ({d['used']} of {d['samples']})",
            f"{q['p95_position_median_m'] * 1e6:.3g} / {q['p95_position_worst_m'] * 1e6:.3g} ({q['used']} of {q['samples']})",
            f"{q['p95_position_median_m'] / d['p95_position_median_m']:.2f}x / {q['p95_position_worst_m'] / d['p95_position_worst_m']:.2f}x",
        ]
    print(f"| {n} | " + " | ".join(cells) + " |")
