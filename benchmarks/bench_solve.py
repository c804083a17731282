"""Throughput of rpsjax's batched FDS/IDS against optimistix, jaxopt and scipy, same process.

Problems have known answers: random poses in the box z in [1.6, 2.1] m, psi, theta in
[-15, 15] deg; q made from them by rpsjax's IDS. Two settings: one random error set shared by
the batch, and a random error set per problem (inside +-2.5 deg / +-1.3 mm). Every solver
gets the same start points (rpsjax's default estimates) and is judged by the same rule:
success = max residual <= 1e-12 m and pose within 1e-9 of the one the problem was made from.
Times are medians over the repeats; the scipy loop's over as many passes over its sample.
The peers evaluate the loop equations with jnp.cos and jnp.sin, as a residual written without
rpsjax would (rpsjax.fusion.plain_cos_sin).

    python benchmarks/bench_solve.py [--n 100000] [--repeats 3] [--scipy 200]
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

import rpsjax
from rpsjax import solve as S
from rpsjax.fusion import plain_cos_sin
from rpsjax.geometry import FIELDS

TOL = 1e-12


def random_problems(rng, n, per_problem):
    task = np.stack([rng.uniform(1.6, 2.1, n), np.deg2rad(rng.uniform(-15, 15, n)), np.deg2rad(rng.uniform(-15, 15, n))], -1)
    m = n if per_problem else 1
    a, l = np.deg2rad(2.5), 1.3e-3
    d = lambda s: rng.uniform(-s, s, (m, 3))  # noqa: E731
    frame = np.array([0.0, 1.0, 1.0])
    g = rpsjax.with_errors(rpsjax.Geometry.nominal(), zeta=d(a), kappa=d(a), gamma=d(a), alpha=d(a) * frame,
                           beta=d(a) * frame, r_p=d(l), r_b=d(l), dq=d(l))
    if not per_problem:
        g = jax.tree_util.tree_map(lambda x: x[0], g)
    return task, g


def timed(fn, repeats):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    med = float(np.median(times))
    return out, med, max(first - med, 0.0)


def start_unknowns(kind, known, geom):
    """rpsjax's start point as the peers' 9 unknowns: its start pose (FDS) or the closed-form
    leg variables there (IDS), and its start lam (FDS)."""
    k, gl = known.T, S._batch_last(geom)
    brs = rpsjax.kinematics.branches(gl, axis=0)
    v = S._start_unknowns(kind, k, gl, brs, None)
    if kind == "ids":
        return S._PROBLEMS[kind][1](*(jnp.stack(jnp.broadcast_arrays(*x), -1) for x in S._recover(kind, v, k, brs)))
    return jnp.concatenate([rpsjax.fds_start_pose(known, geom), v.T], -1)


def peer_solvers(kind, known, geom, u0, max_steps=100):
    """optimistix and jaxopt LM under vmap, on rpsjax's residual and start points."""
    import jaxopt
    import optimistix as optx

    axes = rpsjax.Geometry(**{f: (None if getattr(geom, f).ndim == 1 else 0) for f in FIELDS})

    def optx_one(u, k, g):
        fn = lambda v, args: S._residual(kind, v, args[0], args[1])  # noqa: E731
        sol = optx.least_squares(fn, optx.LevenbergMarquardt(rtol=0.0, atol=1e-12), u, args=(k, g),
                                 max_steps=max_steps, throw=False)
        return sol.value, sol.stats["num_steps"]

    def jaxopt_one(u, k, g):
        lm = jaxopt.LevenbergMarquardt(lambda v, k, g: S._residual(kind, v, k, g), maxiter=max_steps, tol=1e-14, xtol=1e-15, gtol=1e-15)
        res = lm.run(u, k, g)
        return res.params, res.state.iter_num

    return {
        "optimistix": jax.jit(jax.vmap(optx_one, in_axes=(0, 0, axes))),
        "jaxopt": jax.jit(jax.vmap(jaxopt_one, in_axes=(0, 0, axes))),
    }


def scipy_loop(kind, known, geom, u0, count, repeats):
    """``least_squares`` one problem at a time over the first ``count`` problems, ``repeats``
    passes; returns the solutions and the median seconds per solve of the passes."""
    from scipy.optimize import least_squares

    res_fn = jax.jit(lambda u, k, g: S._residual(kind, u, k, g))
    jac_fn = jax.jit(jax.jacfwd(lambda u, k, g: S._residual(kind, u, k, g)))
    shared = getattr(geom, "r_b").ndim == 1
    take = lambda i: geom if shared else jax.tree_util.tree_map(lambda x: x[i], geom)  # noqa: E731
    problems = [(np.asarray(u0[i]), known[i], take(i)) for i in range(count)]
    res_fn(*problems[0])
    jac_fn(*problems[0])
    times = []
    for _ in range(max(repeats, 1)):
        out = []
        t0 = time.perf_counter()
        for u, k, g in problems:
            sol = least_squares(lambda u: np.asarray(res_fn(u, k, g)), u, jac=lambda u: np.asarray(jac_fn(u, k, g)),
                                method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15)
            out.append(sol.x)
        times.append((time.perf_counter() - t0) / count)
    return np.asarray(out), float(np.median(times))


def judge(kind, u, known, geom, truth_pose):
    pose, q, lam = S._PROBLEMS[kind][0](jnp.asarray(u), jnp.asarray(known))
    g = geom
    resid = np.asarray(jnp.max(jnp.abs(rpsjax.loop_residual(pose, q, lam, g)), -1))
    ok = (resid <= TOL) & (np.max(np.abs(np.asarray(pose) - truth_pose), -1) <= 1e-9)
    return float(np.mean(ok))


def bench(kind, per_problem, n, repeats, scipy_count, seed=0):
    rng = np.random.default_rng(seed)
    task, geom = random_problems(rng, n, per_problem)
    truth = rpsjax.ids(task, geom)
    assert bool(jnp.all(truth.converged))
    known = jnp.asarray(task) if kind == "ids" else truth.q
    call = (lambda: rpsjax.ids(known, geom)) if kind == "ids" else (lambda: rpsjax.fds(known, geom))
    sol, t, compile_s = timed(call, repeats)
    row = {"kind": kind, "errors": "per problem" if per_problem else "shared", "n": n}
    it = np.asarray(sol.iterations)
    row["rpsjax"] = dict(per_s=n / t, compile_s=compile_s, success=float(np.mean(np.asarray(sol.converged) &
                         (np.max(np.abs(np.asarray(sol.pose) - np.asarray(truth.pose)), -1) <= 1e-9))),
                         iterations=dict(median=float(np.median(it)), p99=float(np.percentile(it, 99)), max=int(it.max())))
    # Peers start where rpsjax starts.
    flat_g = geom
    u0 = jax.jit(lambda k, g: start_unknowns(kind, k, g))(known, flat_g)
    for name, fn in peer_solvers(kind, known, flat_g, u0).items():
        with plain_cos_sin():
            (u, steps), tp, cp = timed(lambda: fn(u0, known, flat_g), repeats)
        steps = np.asarray(steps)
        row[name] = dict(per_s=n / tp, compile_s=cp, success=judge(kind, u, known, flat_g, np.asarray(truth.pose)),
                         iterations=dict(median=float(np.median(steps)), p99=float(np.percentile(steps, 99)), max=int(steps.max())))
    with plain_cos_sin():
        u, per = scipy_loop(kind, known, flat_g, u0, scipy_count, repeats)
    sub = lambda x: x[:scipy_count]  # noqa: E731
    gsub = flat_g if not per_problem else jax.tree_util.tree_map(sub, flat_g)
    row["scipy"] = dict(per_s=1.0 / per, compile_s=0.0, success=judge(kind, u, sub(known), gsub, sub(np.asarray(truth.pose))),
                        sample=scipy_count)
    return row


def bench_stragglers(n, repeats, seed=1, injected=5):
    """Random leg lengths in [1.75, 2.15] m with per-problem errors (about 1 in 30,000 folds
    away), plus ``injected`` copies of a known straggler, against the same batch with every
    straggler replaced by a reachable problem."""
    rng = np.random.default_rng(seed)
    q = rng.uniform(1.75, 2.15, (n, 3))
    _, geom = random_problems(rng, n, True)
    with open(os.path.join(os.path.dirname(__file__), "..", "tests", "straggler.json")) as f:
        known = json.load(f)
    at = rng.choice(n, injected, replace=False)
    q[at] = known["q"]
    geom = rpsjax.Geometry(**{k: getattr(geom, k).at[at].set(jnp.asarray(known["geometry"][k])) for k in FIELDS})
    sol, t_rand, _ = timed(lambda: rpsjax.fds(q, geom), repeats)
    bad = ~np.asarray(sol.converged)
    q_clean = np.where(bad[:, None], 1.95, q)  # replace the stragglers by a reachable problem
    g_clean = rpsjax.Geometry(**{k: jnp.where(bad[:, None], 0.0 if k not in ("r_b", "r_p", "alpha", "beta") else
                                              getattr(rpsjax.Geometry.nominal(), k), getattr(geom, k)) for k in FIELDS})
    clean, t_clean, _ = timed(lambda: rpsjax.fds(q_clean, g_clean), repeats)
    statuses = {rpsjax.Status(s).name: int(c) for s, c in zip(*np.unique(np.asarray(sol.status), return_counts=True))}
    return dict(n=n, stragglers=int(bad.sum()), statuses=statuses, clean_converged=bool(np.all(clean.converged)),
                cost_ratio=t_rand / t_clean)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--n", type=int, default=100_000)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--scipy", type=int, default=200)
    p.add_argument("--json", default=None, help="write the results here")
    args = p.parse_args()
    rows = []
    for kind in ("fds", "ids"):
        for per_problem in (False, True):
            row = bench(kind, per_problem, args.n, args.repeats, args.scipy)
            rows.append(row)
            r = row["rpsjax"]["per_s"]
            print(f"{kind} errors {row['errors']:>11}: " + "  ".join(
                f"{k} {row[k]['per_s']:,.0f}/s (x{r / row[k]['per_s']:.1f}, ok {row[k]['success']:.4f}, "
                f"compile {row[k]['compile_s']:.1f}s, it med {row[k].get('iterations', {}).get('median', '-')} "
                f"max {row[k].get('iterations', {}).get('max', '-')})"
                for k in ("rpsjax", "optimistix", "jaxopt", "scipy")), flush=True)
    s = bench_stragglers(args.n, args.repeats)
    print(f"stragglers: {s}", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(dict(rows=rows, stragglers=s), f, indent=1)


if __name__ == "__main__":
    main()
