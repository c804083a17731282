"""Print the docs' compensation tables from benchmarks/results/compensate_cpu.json,
single_call_cpu.json and compensation_figure.json."""

import json
import os

here = os.path.join(os.path.dirname(__file__), "results")
load = lambda name: json.load(open(os.path.join(here, name)))  # noqa: E731
b, s, f = load("compensate_cpu.json"), load("single_call_cpu.json"), load("compensation_figure.json")
met = lambda ok: "met" if ok else "**missed**"  # noqa: E731
print(f"`{b['command']}` ({b['device']}; medians):\n")
print("| | per second | ratio | target |")
print("|---|---|---|---|")
print(
    f"| `rpsjax.compensate`, {b['n']:,} targets | {b['compensate_per_s']:,.0f} | {b['compensate_over_ids_time']:.2f}x "
    f"the time of `ids` | 1.5x: {met(b['compensate_over_ids_time'] <= 1.5)} |"
)
print(f"| `rpsjax.ids`, the same tasks | {b['ids_per_s']:,.0f} | | |")
print(
    f"| scipy `root` (hybr), one target at a time | {b['scipy_per_s']:,.0f} | rpsjax {b['rpsjax_over_scipy']:,.0f}x "
    f"faster | 1000x: {met(b['rpsjax_over_scipy'] >= 1000)} |"
)
print(
    f"\nWorking-mode commands (within 1e-9 m of the IDS's legs): {100 * b['compensate_success']:.1f} % "
    f"(scipy from a start 1 mm and 10 mrad off: {100 * b['scipy_success']:.1f} %); first call in a fresh process "
    f"{b['first_call_s']:.0f} s.\n"
)
print(f"One problem per call, `{s['command']}` (public call and the same call inside `jax.jit` alternating; medians):\n")
print("| call | from Python (us) | inside `jax.jit` (us) | ratio | target 3x |")
print("|---|---|---|---|---|")
for name, r in s["calls"].items():
    print(
        f"| `rpsjax.{name}` | {r['public_us']:.0f} | {r['jitted_us']:.0f} | {r['public_over_jitted']:.1f}x "
        f"| {met(r['public_over_jitted'] <= 3)} |"
    )
print(f"\nscipy's `root` on one compensation: {s['calls']['compensate']['scipy_root_us']:.0f} us.\n")
print(f"Commanded on a simulated machine (`{f['command']}`, {f['targets']} targets, figure below):\n")
print("| commanded through | height error, median / max | tilt error, median / max |")
print("|---|---|---|")
for name in ("nominal model", "calibrated model"):
    r = f[name]
    print(
        f"| {name} | {1e6 * r['height_m']['median']:,.0f} / {1e6 * r['height_m']['max']:,.0f} um "
        f"| {1e3 * r['tilt_rad']['median']:.3f} / {1e3 * r['tilt_rad']['max']:.3f} mrad |"
    )
