"""Docs table of benchmarks/results/solve_cpu.json (rpsjax against its best-configured peers)."""

import json
import os

import numpy as np

path = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "solve_cpu.json")
r = json.load(open(path))
peers = ("optimistix", "jaxopt", "theseus", "scipy", "scipy_as_written")
print(
    f"`{r['command']}` ({r['device']}, commit {r.get('commit')}; solves per second, median; `xN`: rpsjax's speed over the peer's; "
    "success on the problems checked by the NumPy loop equations):\n"
)
print(
    "| problem | errors | rpsjax | optimistix (best) | jaxopt (best) | Theseus (best) | scipy, NumPy + analytic Jacobian (best) | scipy on a JAX residual, as first written |"
)
print("|---|---|---|---|---|---|---|---|")
for row in r["rows"]:
    base = row["rpsjax"]["per_s"]
    cells = [f"{base:,.0f}/s (ok {row['rpsjax']['success']:.4f})"]
    for p in peers:
        v = row[p]
        cells.append(f"{v['per_s']:,.0f}/s (x{base / v['per_s']:,.1f}, ok {v['success']:.4f})")
    print(f"| {row['kind'].upper()} | {row['errors']} | " + " | ".join(cells) + " |")
print("\nConfigurations chosen (the fastest that succeeds; all tried are in the JSON):\n")
for row in r["rows"]:
    print(
        f"- {row['kind'].upper()}, {row['errors']}: optimistix {row['optimistix']['configuration']}; "
        f"jaxopt {row['jaxopt']['configuration']}; Theseus {row['theseus']['configuration']} "
        f"(tried on {row['theseus']['tried_on']:,} problems); scipy {row['scipy']['configuration']}"
    )
fast_jax = min(min(row["rpsjax"]["per_s"] / row[p]["per_s"] for p in ("optimistix", "jaxopt")) for row in r["rows"])
fast_scipy = min(row["rpsjax"]["per_s"] / row["scipy"]["per_s"] for row in r["rows"])
as_written = min(row["rpsjax"]["per_s"] / row["scipy_as_written"]["per_s"] for row in r["rows"])
print(
    f"\nTargets: at least 5x the faster JAX peer: x{fast_jax:.1f} at the thinnest ({'met' if fast_jax >= 5 else 'MISSED'}); "
    f"1000x scipy as a user writes it: x{as_written:,.0f} at the thinnest ({'met' if as_written >= 1000 else 'MISSED'}); "
    f"against scipy with NumPy and an analytic Jacobian: x{fast_scipy:,.0f} at the thinnest."
)
print(
    "\nEvery solver in its chosen configuration at each batch size, timed in turn (rounds in which each solver is "
    "first called for 0.1 s without being counted, then a few times in a row, counted; solves per second, median; `xN`: "
    "rpsjax's speed over the peer's; scipy solves one problem at a time, so its rate above holds at every size):\n"
)
print("| problem | errors | problems per call | rpsjax | optimistix | jaxopt | Theseus |")
print("|---|---|---|---|---|---|---|")
for row in r["rows"]:
    for b in row.get("batch_sizes", []):
        base = b["rpsjax"]["per_s"]
        cells = [f"{base:,.0f}/s (ok {b['rpsjax']['success']:.3f})"]
        cells += [
            f"{b[p]['per_s']:,.0f}/s (x{base / b[p]['per_s']:,.1f}, ok {b[p]['success']:.3f})"
            for p in ("optimistix", "jaxopt", "theseus")
        ]
        print(f"| {row['kind'].upper()} | {row['errors']} | {b['n']:,} | " + " | ".join(cells) + " |")
sized = [(row, b) for row in r["rows"] for b in row.get("batch_sizes", [])]
if sized:
    jax_min = min(b["rpsjax"]["per_s"] / max(b["optimistix"]["per_s"], b["jaxopt"]["per_s"]) for _, b in sized if b["n"] >= 1000)
    th_min = min(b["rpsjax"]["per_s"] / b["theseus"]["per_s"] for _, b in sized if b["n"] in (1000, 10000))
    print(
        f"\nTargets: at least 5x the best JAX peer at every size from 1,000 up: x{jax_min:.1f} at the thinnest "
        f"({'met' if jax_min >= 5 else 'MISSED'}); at least 5x the best Theseus configuration at 1,000 and 10,000: "
        f"x{th_min:.1f} at the thinnest ({'met' if th_min >= 5 else 'MISSED'})."
    )
s = r["stragglers"]
print(
    f"\nStragglers: {s['n']:,} random leg lengths with per-problem errors and injected folded-away problems: "
    f"{s['stragglers']} end {', '.join(k for k in s['statuses'] if k != 'CONVERGED')}, the rest converge; the batch costs "
    f"{s['cost_ratio']:.2f}x the same batch with the stragglers replaced by reachable problems."
)
# The cost of a pause: from its own run in a fresh process (bench_solve.py --warm-up-only) where there is one.
warm_path = os.path.join(os.path.dirname(path), "solve_warm_up_cpu.json")
w = json.load(open(warm_path))["warm_up"] if os.path.exists(warm_path) else r.get("warm_up")
if w:
    loop = np.median(w["ms_by_call"]["0"])
    after = ", ".join(
        f"after {g} s: {ms[0]:.2f} ms, the 10th call {ms[9]:.2f} ms" for g, ms in w["ms_by_call"].items() if g != "0"
    )
    print(
        f"\nWhy each solver is warmed up before it is timed: `rpsjax.ids` on {w['n']:,} problems with per-problem errors "
        f"takes {loop:.2f} ms a call in a loop, and after a pause ({after}; median of {w['rounds']} rounds). "
        "A program that calls a solver now and then sees the slower times."
    )
# The size sweep: from its own quicker run (bench_solve.py --sizes-only) where there is one.
sweep = os.path.join(os.path.dirname(path), "solve_sizes_cpu.json")
if os.path.exists(sweep):
    r = json.load(open(sweep))
if r.get("sizes"):
    print(
        f"\nrpsjax alone at batch sizes that are and are not its compiled buckets (`{r['command']}`, commit "
        f"{r.get('commit')}; solves per second, median; inputs as NumPy arrays and as jnp arrays; the chunks each size "
        "is solved in):\n"
    )
    print("| problem | errors | problems per call | chunks | NumPy inputs | jnp inputs |")
    print("|---|---|---|---|---|---|")
    for row in r["sizes"]:
        print(
            f"| {row['kind'].upper()} | {row['errors']} | {row['n']:,} | {' + '.join(f'{c:,}' for c in row['chunks'])} | "
            f"{row['numpy']['per_s']:,.0f}/s | {row['jnp']['per_s']:,.0f}/s |"
        )
