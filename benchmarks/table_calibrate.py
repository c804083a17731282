"""Print the docs' calibration table from benchmarks/results/calibrate_cpu.json."""

import json
import os

with open(os.path.join(os.path.dirname(__file__), "results", "calibrate_cpu.json")) as f:
    d = json.load(f)
r, s = d["rpsjax"], d["scipy"]
print(f"`{d['command']}` ({d['device']}, one process):\n")
print("| solver | calibrations | seconds | calibrations/s | iterations (median / max) | final cost |")
print("|---|---|---|---|---|---|")
print(
    f"| rpsjax, one batch | {d['calibrations']} | {r['seconds_median']:.1f} (median of {len(r['seconds_all'])}; "
    f"first call {r['first_call_seconds']:.0f} with compile) | {r['calibrations_per_second']:.1f} | "
    f"{r['iterations_median']:.0f} / {r['iterations_max']} | converged {r['converged']:.2%} |"
)
for i, c in enumerate(s["calibrations"]):
    print(
        f"| scipy least_squares(lm) + root(hybr), calibration {i} | 1 | {c['seconds']:.1f} | {1 / c['seconds']:.3f} | "
        f"{c['fds_solves']:,} FDS solves | {c['cost']:.6f} (rpsjax {c['rpsjax_cost']:.6f}; parameters within "
        f"{c['max_parameter_difference_in_std']:.1e} std) |"
    )
verdict = lambda ok: "met" if ok else "**missed**"  # noqa: E731
print(
    f"\nrpsjax / scipy: **x{d['ratio']:.0f}** (scipy's median time per calibration times rpsjax's rate; target 1000x: "
    f"{verdict(d['ratio'] >= 1000)}). A batch of {d['calibrations']} in {r['seconds_median']:.1f} s (target 5 s: "
    f"{verdict(r['seconds_median'] < 5)}), its first call in {r['first_call_seconds']:.0f} s (target 20 s: "
    f"{verdict(r['first_call_seconds'] < 20)})."
)
