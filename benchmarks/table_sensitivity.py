"""Docs table of benchmarks/results/sensitivity_cpu.json (implicit derivatives against finite differences)."""

import json
import os

r = json.load(open(os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "sensitivity_cpu.json")))
print(
    f"`{r['command']}` ({r['device']}, {r['n']:,} configurations of the paper's Case 2, the pose's Jacobian "
    "with respect to the 22 error parameters, one solve included):\n"
)
print("| method | matrices per second | implicit's speed over it |")
print("|---|---|---|")
print(f"| rpsjax implicit, pose and joints | {r['implicit_with_joints_per_s']:,.0f} | |")
print(f"| rpsjax implicit, pose only (`joints=False`) | {r['implicit_pose_only_per_s']:,.0f} | |")
print(
    f"| central differences with rpsjax's batched FDS (44 solves) | {r['central_fd_rpsjax_per_s']:,.0f} | "
    f"x{r['ratio_with_joints']:.1f} (pose and joints), x{r['ratio_pose_only']:.1f} (pose only) |"
)
print(
    f"| central differences with scipy `least_squares`, {r['scipy_configurations']} configurations | {r['scipy_fd_per_s']:,.2f} | "
    f"x{r['implicit_with_joints_per_s'] / r['scipy_fd_per_s']:,.0f} |"
)
print(
    f"\nLargest difference between implicit and finite-difference matrices: {r['max_abs_difference_fd']:.1e} "
    f"(entries up to {r['largest_entry']:.2f}). Target 10x the finite differences with the joints' Jacobian: "
    f"{'met' if r['ratio_with_joints'] >= 10 else 'missed'} (x{r['ratio_with_joints']:.1f})."
)
