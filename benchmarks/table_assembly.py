"""Print the docs' assembly-modes table from benchmarks/results/assembly_cpu.json."""

import json
import os

with open(os.path.join(os.path.dirname(__file__), "results", "assembly_cpu.json")) as f:
    d = json.load(f)
r = d["rpsjax"]
print(f"`{d['command']}` ({d['device']}, one process; {d['problems']:,} problems, random error set each):\n")
print("| solver | starts per problem | problems/s | mean share of the solutions found | problems with all found |")
print("|---|---|---|---|---|")
print(f"| rpsjax.fds_all | (polynomial) | {r['problems_per_second']:,.0f} | 1 (reference) | 1 |")
for name, label in (
    ("jax_fds_multistart", "rpsjax.fds multi-start (batched LM)"),
    ("scipy", "scipy least_squares(lm), analytic Jacobian"),
):
    for k, v in d[name].items():
        print(
            f"| {label} | {k} | {v['problems_per_second']:,.1f} | {v['completeness_mean']:.3f} | {v['all_found_fraction']:.2f} |"
        )
missed = sum(v["solutions_fds_all_missed"] for name in ("scipy", "jax_fds_multistart") for v in d[name].values())
print(
    f"\nSolutions any multi-start found that fds_all missed: {missed}. Largest loop residual of fds_all's "
    f"solutions: {r['max_residual_m']:.1e} m. At equal completeness (every solution of every problem): "
    f"x{d['scipy_equal_completeness']['ratio']:.0f} scipy ({d['scipy_equal_completeness']['starts']} starts; target 100x: "
    f"{'met' if d['scipy_equal_completeness']['ratio'] >= 100 else '**missed**'}), "
    f"x{d['jax_fds_multistart_equal_completeness']['ratio']:.1f} the batched multi-start "
    f"({d['jax_fds_multistart_equal_completeness']['starts']} starts). "
    f"{r['problems_per_second']:,.0f} problems/s (target 20,000: {'met' if r['problems_per_second'] >= 20000 else '**missed**'}); "
    f"first call {r['first_call_seconds']:.0f} s with compile."
)
