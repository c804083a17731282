"""Print the docs' compile-time table from benchmarks/results/compile_cpu.json."""

import json
import os

with open(os.path.join(os.path.dirname(__file__), "results", "compile_cpu.json")) as f:
    d = json.load(f)
options = ", ".join(f"`{k}={v}`" for k, v in d["rpsjax_options"].items())
print(
    f"`{d['command']}` ({d['cpu_cores']} cores, JAX {d['jax']}; one process, medians; XLA's options against rpsjax's, {options}):\n"
)
print("| program | compile (s), XLA's / rpsjax's | run (s), XLA's / rpsjax's | results differ by |")
print("|---|---|---|---|")


def differ(diff):
    if "pose" in diff:
        return f"pose {diff['pose']:.1e} (m, rad)"
    return f"cost {diff['cost_relative']:.1e} (relative), parameters {diff['parameters']:.1e} (m, rad)"


for name, r in d["rows"].items():
    c, t = r["compile_s"], r["run_s"]
    print(
        f"| {name} | {c['xla']:.1f} / {c['rpsjax']:.1f} ({c['rpsjax'] / c['xla']:.2f}x) | "
        f"{t['xla']:.3g} / {t['rpsjax']:.3g} ({t['rpsjax'] / t['xla']:.2f}x) | {differ(r['difference'])} |"
    )
