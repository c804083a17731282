"""Throughput of rpsjax's batched FDS/IDS against optimistix, jaxopt and scipy, same process.

Problems have known answers: random poses in the box z in [1.6, 2.1] m, psi, theta in
[-15, 15] deg; q made from them by rpsjax's IDS and checked by the NumPy loop equations
(rpsjax.testing.numpy_loop). Two settings: one random error set shared by the batch, and a
random error set per problem (inside +-2.5 deg / +-1.3 mm). Every solver gets the same start
points (rpsjax's default estimates) and is judged by the same rule, on a random sample of
``--check`` problems with the NumPy loop equations (independent of every solver timed):
success = max residual <= 1e-12 m, and the pose within 1e-9 of the one the FDS problem was made
from, or (IDS) within 0.05 of the closed-form ideal pose (the same assembly).

Each peer runs in the configurations its documentation recommends for small dense problems,
tried here, and the fastest that succeeds is reported (all are in the JSON):
- jaxopt ``LevenbergMarquardt``: its default (matrix-free CG on the normal equations) and
  ``solver="cholesky", materialize_jac=True``;
- optimistix ``LevenbergMarquardt``: (rtol, atol) from a small grid, stopping soonest at a
  1e-12 m residual;
- scipy, NumPy residual with its analytic Jacobian: ``least_squares(method="lm")`` and MINPACK's
  ``root(method="hybr")``; and, labelled apart, ``least_squares`` on a jitted JAX residual as
  a user of JAX would first write it.
Times are medians over the repeats; the scipy loops' over as many passes over their sample.
The JAX peers evaluate the loop equations of :func:`loop_equations`, written here with jnp.cos and
jnp.sin as a user without rpsjax would.

The size sweep times rpsjax alone at sizes that are and are not its compiled buckets, from
NumPy and from jnp inputs (``--sizes-only`` runs just that, for a quick check of a change; the
JSON records the commit).

    python benchmarks/bench_solve.py [--n 100000] [--repeats 3] [--scipy 200] [--check 5000] [--sizes-only]
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from timing import in_turn  # (benchmarks/, the folder of the script)

import rpsjax
from rpsjax import _batching as batching
from rpsjax import _solve as S
from rpsjax import testing
from rpsjax._geometry import FIELDS

TOL = 1e-12


def random_problems(rng, n, per_problem):
    """``n`` tasks in rpsjax.testing's workspace box, with one error set per problem or one shared."""
    task = testing.random_tasks(rng, n)
    return task, testing.random_errors(rng, n if per_problem else None)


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
    problem = S.problem(kind)
    sy = S.reduced_system(problem, known, geom)
    v = sy.v0
    if kind == "ids":
        return problem.pack(*(jnp.stack(jnp.broadcast_arrays(*x), -1) for x in problem.recover(v, sy.known, sy.branches)))
    return jnp.concatenate([rpsjax.fds_start_pose(known, geom), v.T], -1)


def _rotate(angle, axis, v):
    """The vector ``v`` (3 arrays) rotated by ``angle`` (rad) about a coordinate axis."""
    c, s = jnp.cos(angle), jnp.sin(angle)
    x, y, z = v
    if axis == "x":
        return x, c * y - s * z, s * y + c * z
    if axis == "y":
        return c * x + s * z, y, c * z - s * x
    return c * x - s * y, s * x + c * y, z


def loop_equations(kind, u, known, g):
    """The paper's 9 loop equations of one problem (m), leg side minus platform side, as the JAX
    peers' residual: written with jnp from the paper, as a user without rpsjax would (rotations
    applied to vectors, elementwise: XLA runs tiny batched matrix products slowly on the CPU).
    ``u (9,)``: the pose and ``lam`` (FDS) or ``(x, y, phi)``, ``q`` and ``lam`` (IDS);
    ``known (3,)``: ``q`` or ``(z, psi, theta)``; ``g`` a Geometry of one problem (fields ``(3,)``)."""
    if kind == "fds":
        (x, y, z, psi, theta, phi), q = u[:6], known
    else:
        (x, y, phi), (z, psi, theta), q = u[:3], known, u[3:6]
    legs = []
    for i in range(3):
        a = (g.r_p[i] * jnp.cos(g.alpha[i]), g.r_p[i] * jnp.sin(g.alpha[i]), 0.0)
        ta = _rotate(theta, "y", _rotate(psi, "x", _rotate(phi, "z", a)))  # Ry(theta) Rx(psi) Rz(phi) a'_i
        d = _rotate(jnp.pi / 2 + g.gamma[i], "y", (0.0, 0.0, 1.0))
        for angle, axis in ((u[6 + i], "z"), (g.kappa[i], "y"), (jnp.pi / 2 + g.zeta[i], "x"), (g.beta[i], "z")):
            d = _rotate(angle, axis, d)  # Rz(beta) Rx(pi/2 + zeta) Ry(kappa) Rz(lam) Ry(pi/2 + gamma) e_z
        b = (g.r_b[i] * jnp.cos(g.beta[i]), g.r_b[i] * jnp.sin(g.beta[i]))
        length = q[i] + g.dq[i]
        legs += [b[0] + d[0] * length - x - ta[0], b[1] + d[1] * length - y - ta[1], d[2] * length - z - ta[2]]
    return jnp.stack(legs)


OPTX_TOLERANCES = ((0.0, 1e-12), (1e-10, 1e-12), (1e-8, 1e-12), (1e-8, 1e-10), (1e-6, 1e-10))
JAXOPT_CONFIGS = (("default (CG)", {}), ("cholesky, materialised Jacobian", {"solver": "cholesky", "materialize_jac": True}))


def peer_solvers(kind, known, geom, u0, max_steps=100):
    """optimistix and jaxopt LM under vmap, on rpsjax's residual and start points, in every
    configuration tried: ``{peer: {configuration: jitted solver}}``."""
    import jaxopt
    import optimistix as optx

    axes = rpsjax.Geometry(**{f: (None if getattr(geom, f).ndim == 1 else 0) for f in FIELDS})

    def optx_one(rtol, atol):
        def one(u, k, g):
            fn = lambda v, args: loop_equations(kind, v, args[0], args[1])  # noqa: E731
            sol = optx.least_squares(
                fn, optx.LevenbergMarquardt(rtol=rtol, atol=atol), u, args=(k, g), max_steps=max_steps, throw=False
            )
            return sol.value, sol.stats["num_steps"]

        return one

    def jaxopt_one(options):
        def one(u, k, g):
            lm = jaxopt.LevenbergMarquardt(
                lambda v, k, g: loop_equations(kind, v, k, g), maxiter=max_steps, tol=1e-14, xtol=1e-15, gtol=1e-15, **options
            )
            res = lm.run(u, k, g)
            return res.params, res.state.iter_num

        return one

    vm = lambda f: jax.jit(jax.vmap(f, in_axes=(0, 0, axes)))  # noqa: E731
    return {
        "optimistix": {f"rtol={r:g}, atol={a:g}": vm(optx_one(r, a)) for r, a in OPTX_TOLERANCES},
        "jaxopt": {name: vm(jaxopt_one(opts)) for name, opts in JAXOPT_CONFIGS},
    }


def _numpy_problem(kind, known, g):
    """The residual and analytic Jacobian of one problem in NumPy, written for speed (the
    geometry's constant factors computed once; the same equations as
    rpsjax.testing.numpy_loop_jacobian, which checks it)."""
    known = np.asarray(known, float)
    rot = testing.numpy_rotation
    b = np.stack([g["r_b"] * np.cos(g["beta"]), g["r_b"] * np.sin(g["beta"]), np.zeros(3)], -1)  # (3, 3)
    a = np.stack([g["r_p"] * np.cos(g["alpha"]), g["r_p"] * np.sin(g["alpha"]), np.zeros(3)], -1)
    frame = np.stack([rot(g["beta"][i], "z") @ rot(np.pi / 2 + g["zeta"][i], "x") @ rot(g["kappa"][i], "y") for i in range(3)])
    axis = np.stack([rot(np.pi / 2 + g["gamma"][i], "y")[:, 2] for i in range(3)])  # (3, 3)
    dq = g["dq"]
    fds_kind = kind == "fds"

    def parts(u):
        if fds_kind:
            x, y, z, psi, theta, phi = u[:6]
            q = known
        else:
            x, y, phi = u[:3]
            z, psi, theta = known
            q = u[3:6]
        lam = u[6:9]
        cps, sps, cth, sth, cph, sph = np.cos(psi), np.sin(psi), np.cos(theta), np.sin(theta), np.cos(phi), np.sin(phi)
        t = np.array(
            [
                [cth * cph + sps * sth * sph, -cth * sph + sps * sth * cph, cps * sth],
                [cps * sph, cps * cph, -sps],
                [-sth * cph + sps * cth * sph, sth * sph + sps * cth * cph, cps * cth],
            ]
        )
        cl, sl = np.cos(lam), np.sin(lam)
        w = np.stack([cl * axis[:, 0] - sl * axis[:, 1], sl * axis[:, 0] + cl * axis[:, 1], axis[:, 2]], -1)  # Rz(lam) axis
        dw = np.stack([-sl * axis[:, 0] - cl * axis[:, 1], cl * axis[:, 0] - sl * axis[:, 1], np.zeros(3)], -1)
        direction = np.einsum("bij,bj->bi", frame, w)
        length = q + dq
        return (x, y, z, cps, sps, cth, sth, cph, sph, t, direction, np.einsum("bij,bj->bi", frame, dw), length)

    def fun(u):
        x, y, z, *_, t, direction, _, length = parts(u)
        return (b + direction * length[:, None] - (np.array([x, y, z]) + a @ t.T)).reshape(-1)

    def jac(u):
        x, y, z, cps, sps, cth, sth, cph, sph, t, direction, ddir, length = parts(u)
        ry = np.array([[cth, 0, sth], [0, 1, 0], [-sth, 0, cth]])
        rx = np.array([[1, 0, 0], [0, cps, -sps], [0, sps, cps]])
        rz = np.array([[cph, -sph, 0], [sph, cph, 0], [0, 0, 1]])
        drx = np.array([[0, 0, 0], [0, -sps, -cps], [0, cps, -sps]])
        dry = np.array([[-sth, 0, cth], [0, 0, 0], [-cth, 0, -sth]])
        drz = np.array([[-sph, -cph, 0], [cph, -sph, 0], [0, 0, 0]])
        dts = (ry @ drx @ rz, dry @ rx @ rz, ry @ rx @ drz)  # d T / d psi, theta, phi
        j = np.zeros((9, 9))
        for i in range(3):
            rows = slice(3 * i, 3 * i + 3)
            cols_xyz = [0, 1] if not fds_kind else [0, 1, 2]
            for c, col in enumerate(cols_xyz):
                j[3 * i + c, col] = -1.0
            ang = [(2, dts[2])] if not fds_kind else [(3, dts[0]), (4, dts[1]), (5, dts[2])]
            for col, dt in ang:
                j[rows, col] = -(dt @ a[i])
            if not fds_kind:
                j[rows, 3 + i] = direction[i]
            j[rows, 6 + i] = ddir[i] * length[i]
        return j

    return fun, jac


def numpy_scipy_loop(kind, known, geom, u0, count, repeats, method):
    """scipy on NumPy residuals with analytic Jacobians: ``least_squares(method="lm")`` or
    ``root(method="hybr")``, one problem at a time; solutions and median seconds per solve."""
    from scipy.optimize import least_squares, root

    shared = getattr(geom, "r_b").ndim == 1
    problems = [
        (np.asarray(u0[i]), _numpy_problem(kind, known[i], testing.numpy_geometry(geom, None if shared else i)))
        for i in range(count)
    ]
    times = []
    for _ in range(max(repeats, 1)):
        out = []
        t0 = time.perf_counter()
        for u, (fun, jac) in problems:
            if method == "lm":
                sol = least_squares(fun, u, jac=jac, method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15)
            else:
                sol = root(fun, u, jac=jac, method="hybr", tol=1e-15)
            out.append(sol.x)
        times.append((time.perf_counter() - t0) / count)
    return np.asarray(out), float(np.median(times))


def scipy_loop(kind, known, geom, u0, count, repeats):
    """``least_squares`` as a JAX user first writes it (a jitted JAX residual and ``jacfwd``), one
    problem at a time over the first ``count`` problems, ``repeats`` passes; returns the
    solutions and the median seconds per solve of the passes."""
    from scipy.optimize import least_squares

    res_fn = jax.jit(lambda u, k, g: loop_equations(kind, u, k, g))
    jac_fn = jax.jit(jax.jacfwd(lambda u, k, g: loop_equations(kind, u, k, g)))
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
            sol = least_squares(
                lambda u: np.asarray(res_fn(u, k, g)),
                u,
                jac=lambda u: np.asarray(jac_fn(u, k, g)),
                method="lm",
                xtol=1e-15,
                ftol=1e-15,
                gtol=1e-15,
            )
            out.append(sol.x)
        times.append((time.perf_counter() - t0) / count)
    return np.asarray(out), float(np.median(times))


def ids_reference(task, geom, check):
    """Independent IDS solutions of the problems ``check``: MINPACK ``hybr`` on the NumPy loop
    equations, started from the closed-form ideal pose (and its leg variables), solved to 1e-15.
    Returns poses ``(n, 6)`` (NaN outside ``check``)."""
    from scipy.optimize import root

    ideal = rpsjax.ids_ideal(task, geom)
    u0 = np.asarray(S.IDS.pack(ideal.pose, ideal.q, ideal.lam))
    shared = getattr(geom, "r_b").ndim == 1
    out = np.full((len(task), 6), np.nan)
    for i in check:
        fun, jac = _numpy_problem("ids", task[i], testing.numpy_geometry(geom, None if shared else i))
        u = root(fun, u0[i], jac=jac, method="hybr", tol=1e-15).x
        if np.max(np.abs(fun(u))) <= TOL:
            out[i] = [u[0], u[1], task[i, 0], task[i, 1], task[i, 2], u[2]]
    return out


def judge(kind, u, known, geom, reference_pose, check):
    """Fraction of the problems ``check`` (indices) that succeed, by the NumPy loop equations."""
    pose, q, lam = (np.asarray(a) for a in S.problem(kind).unpack(jnp.asarray(u), jnp.asarray(known)))
    shared = getattr(geom, "r_b").ndim == 1
    g_shared = testing.numpy_geometry(geom) if shared else None
    ok = []
    for i in check:
        g = g_shared if shared else testing.numpy_geometry(geom, i)
        resid = np.max(np.abs(testing.numpy_loop(pose[i], q[i], lam[i], g)))
        near = np.max(np.abs(pose[i] - reference_pose[i])) <= 1e-9
        ok.append(resid <= TOL and near)
    return float(np.mean(ok))


def bench(kind, per_problem, n, repeats, scipy_count, check_count, sizes=(), theseus=0, seed=0):
    rng = np.random.default_rng(seed)
    task, geom = random_problems(rng, n, per_problem)
    truth = rpsjax.ids(task, geom)
    assert bool(jnp.all(truth.converged))
    known = jnp.asarray(task) if kind == "ids" else truth.q
    # The reference: scipy on the NumPy loop equations from the ideal closed form (IDS); for the
    # FDS, the pose the problem was made from, checked to be that reference.
    check = np.sort(rng.choice(n, min(check_count, n), replace=False))
    reference = ids_reference(np.asarray(task), geom, check)
    assert np.all(np.isfinite(reference[check]))
    if kind == "fds":
        assert np.max(np.abs(np.asarray(truth.pose)[check] - reference[check])) <= 1e-9
        reference = np.asarray(truth.pose)
    # rpsjax is called as users call it: with NumPy arrays.
    known_np, geom_np = np.asarray(known), jax.tree_util.tree_map(np.asarray, geom)
    call = (lambda: rpsjax.ids(known_np, geom_np)) if kind == "ids" else (lambda: rpsjax.fds(known_np, geom_np))
    sol, t, compile_s = timed(call, repeats)
    row = {"kind": kind, "errors": "per problem" if per_problem else "shared", "n": n, "checked": len(check)}
    it = np.asarray(sol.iterations)
    u_rpsjax = S.problem(kind).pack(sol.pose, sol.q, sol.lam)
    row["rpsjax"] = dict(
        per_s=n / t,
        compile_s=compile_s,
        success=judge(kind, u_rpsjax, known, geom, reference, check),
        iterations=dict(median=float(np.median(it)), p99=float(np.percentile(it, 99)), max=int(it.max())),
    )
    # Peers start where rpsjax starts.
    u0 = jax.jit(lambda k, g: start_unknowns(kind, k, g))(known, geom)
    chosen = {}
    for name, configs in peer_solvers(kind, known, geom, u0).items():
        tried = {}
        for label, fn in configs.items():
            (u, steps), tp, cp = timed(lambda: fn(u0, known, geom), repeats)
            steps = np.asarray(steps)
            tried[label] = dict(
                per_s=n / tp,
                compile_s=cp,
                success=judge(kind, u, known, geom, reference, check),
                iterations=dict(median=float(np.median(steps)), p99=float(np.percentile(steps, 99)), max=int(steps.max())),
            )
        good = {k: v for k, v in tried.items() if v["success"] >= 0.999} or tried
        best = max(good, key=lambda k: good[k]["per_s"])
        row[name] = dict(tried[best], configuration=best, tried=tried)
        chosen[name] = configs[best]
    if theseus:
        row["theseus"], chosen["theseus"] = theseus_rows(
            kind, known_np, geom_np, np.asarray(u0), reference, check, repeats, theseus
        )
    if kind == "ids":  # the small batches are checked whole: their references too
        first = np.arange(min(n, 1000))
        missing = first[~np.isfinite(reference[first, 0])]
        reference[missing] = ids_reference(np.asarray(task), geom, missing)[missing]
    row["batch_sizes"] = [
        batch_size_row(kind, m, known_np, geom_np, u0, reference, check, repeats, chosen) for m in sizes if m <= n
    ]
    sub = lambda x: x[:scipy_count]  # noqa: E731
    gsub = geom if not per_problem else jax.tree_util.tree_map(sub, geom)
    first = np.arange(scipy_count)
    if kind == "ids":  # the scipy sample needs its references too
        missing = first[~np.isfinite(reference[first, 0])]
        reference[missing] = ids_reference(np.asarray(task), geom, missing)[missing]
    tried = {}
    for method in ("lm", "hybr"):
        u, per = numpy_scipy_loop(kind, known, geom, u0, scipy_count, repeats, method)
        label = 'least_squares(method="lm")' if method == "lm" else 'root(method="hybr")'
        tried[label] = dict(
            per_s=1.0 / per, compile_s=0.0, sample=scipy_count, success=judge(kind, u, sub(known), gsub, sub(reference), first)
        )
    good = {k: v for k, v in tried.items() if v["success"] >= 0.99} or tried
    best = max(good, key=lambda k: good[k]["per_s"])
    row["scipy"] = dict(tried[best], configuration=best + ", NumPy residual, analytic Jacobian", tried=tried)
    u, per = scipy_loop(kind, known, geom, u0, scipy_count, repeats)
    row["scipy_as_written"] = dict(
        per_s=1.0 / per,
        compile_s=0.0,
        sample=scipy_count,
        configuration='least_squares(method="lm") on a jitted JAX residual and jacfwd',
        success=judge(kind, u, sub(known), gsub, sub(reference), first),
    )
    return row


def _first(m, known, geom, u0):
    """The first ``m`` problems of a batch (a shared geometry stays shared)."""
    cut = lambda x: x if np.ndim(x) < 2 else x[:m]  # noqa: E731
    return cut(known), jax.tree_util.tree_map(cut, geom), cut(u0)


def _checked(m, check, count, reference):
    """The checked problems among the first ``m`` (all of them in a small batch) that have a reference."""
    idx = np.arange(m) if m <= count else check[check < m]
    return idx[np.isfinite(reference[idx, 0])]


def theseus_rows(kind, known, geom, u0, reference, check, repeats, search):
    """Theseus: every configuration of ``theseus_peer.CONFIGS`` on the first ``search`` problems,
    then the fastest that succeeds on the whole batch. Returns its row and its configuration."""
    import theseus_peer as tp

    fields = lambda g: {f: np.asarray(getattr(g, f)) for f in FIELDS}  # noqa: E731
    k_s, g_s, u_s = _first(search, known, geom, u0)
    chk = _checked(search, check, search, reference)
    tried = {}
    for config in tp.CONFIGS:
        label = ", ".join(f"{k}={v}" for k, v in config.items())
        solve = tp.solver(kind, k_s, fields(g_s), config)
        (u, it), t, c = timed(lambda: solve(u_s), repeats)
        tried[label] = dict(
            config=config,
            per_s=search / t,
            compile_s=c,
            success=judge(kind, u, k_s, g_s, reference[:search], chk),
            iterations=dict(median=float(np.median(it)), max=int(it.max())),
        )
        print(f"  theseus {kind} {label}: {tried[label]['per_s']:,.0f}/s ok {tried[label]['success']:.4f}", flush=True)
    good = {k: v for k, v in tried.items() if v["success"] >= 0.999} or tried
    best = max(good, key=lambda k: good[k]["per_s"])
    config = tried[best]["config"]
    solve = tp.solver(kind, known, fields(geom), config)
    (u, it), t, c = timed(lambda: solve(u0), repeats)
    row = dict(
        per_s=len(known) / t,
        compile_s=c,
        success=judge(kind, u, known, geom, reference, check),
        iterations=dict(median=float(np.median(it)), max=int(it.max())),
        configuration=best,
        tried_on=search,
        tried=tried,
    )
    return row, config


def batch_size_row(kind, m, known, geom, u0, reference, check, repeats, chosen):
    """Every solver in its chosen configuration on the first ``m`` problems, timed in turn
    (``timing.in_turn``): solves per second and success."""
    k, g, u_m = _first(m, known, geom, np.asarray(u0))
    chk = _checked(m, check, 1000, reference)
    fn = rpsjax.ids if kind == "ids" else rpsjax.fds
    calls = {"rpsjax": lambda: fn(k, g)}
    for name in ("optimistix", "jaxopt"):
        if name in chosen:
            calls[name] = lambda f=chosen[name]: f(jnp.asarray(u_m), jnp.asarray(k), g)
    if "theseus" in chosen:
        import theseus_peer as tp

        solve = tp.solver(kind, k, {f: np.asarray(getattr(g, f)) for f in FIELDS}, chosen["theseus"])
        calls["theseus"] = lambda: solve(u_m)
    outs, times = in_turn(calls, max(repeats, 5), 10 if m <= 32 else 4 if m <= 10_000 else 1)
    out: dict = {"n": m}
    for name, o in outs.items():
        u = S.problem(kind).pack(o.pose, o.q, o.lam) if name == "rpsjax" else o[0]
        out[name] = dict(per_s=m / times[name], success=judge(kind, u, k, g, reference, chk))
    print(
        f"  {kind} {m:>7}: " + ", ".join(f"{s} {v['per_s']:,.0f}/s ok {v['success']:.3f}" for s, v in out.items() if s != "n"),
        flush=True,
    )
    return out


def bench_stragglers(n, repeats, seed=1, injected=5):
    """Random leg lengths in [1.75, 2.15] m with per-problem errors (about 1 in 30,000 folds
    away), plus ``injected`` copies of a known straggler, against the same batch with every
    straggler replaced by a reachable problem, the two timed in turn (``timing.in_turn``)."""
    rng = np.random.default_rng(seed)
    q = rng.uniform(1.75, 2.15, (n, 3))
    _, geom = random_problems(rng, n, True)
    with open(os.path.join(os.path.dirname(__file__), "..", "tests", "straggler.json")) as f:
        known = json.load(f)
    at = rng.choice(n, injected, replace=False)
    q[at] = known["q"]
    geom = rpsjax.Geometry(**{k: getattr(geom, k).at[at].set(jnp.asarray(known["geometry"][k])) for k in FIELDS})
    sol = rpsjax.fds(q, geom)
    bad = ~np.asarray(sol.converged)
    q_clean = np.where(bad[:, None], 1.95, q)  # replace the stragglers by a reachable problem
    g_clean = rpsjax.Geometry(
        **{
            k: jnp.where(
                bad[:, None],
                0.0 if k not in ("r_b", "r_p", "alpha", "beta") else getattr(rpsjax.Geometry.nominal(), k),
                getattr(geom, k),
            )
            for k in FIELDS
        }
    )
    outs, t = in_turn({"stragglers": lambda: rpsjax.fds(q, geom), "clean": lambda: rpsjax.fds(q_clean, g_clean)}, repeats, 2)
    clean, t_rand, t_clean = outs["clean"], t["stragglers"], t["clean"]
    statuses = {rpsjax.Status(s).name: int(c) for s, c in zip(*np.unique(np.asarray(sol.status), return_counts=True))}
    return dict(
        n=n,
        stragglers=int(bad.sum()),
        statuses=statuses,
        clean_converged=bool(np.all(clean.converged)),
        cost_ratio=t_rand / t_clean,
    )


def bench_warm_up(gaps=(0.0, 0.01, 0.1), rounds=15, calls=60, n=1000, seed=3):
    """Why ``timing.in_turn`` warms up: ``rpsjax.ids`` on ``n`` problems with per-problem errors,
    called ``calls`` times in a row after a pause of each of ``gaps`` (s), ``rounds`` times:
    the median ms of the k-th call after the pause, for each k."""
    rng = np.random.default_rng(seed)
    task, geom = random_problems(rng, n, True)
    task, geom = np.asarray(task), jax.tree_util.tree_map(np.asarray, geom)
    jax.block_until_ready(rpsjax.ids(task, geom))
    out = {}
    for gap in gaps:
        ts = np.zeros((rounds, calls))
        for r in range(rounds):
            time.sleep(gap)
            for k in range(calls):
                t0 = time.perf_counter()
                jax.block_until_ready(rpsjax.ids(task, geom))
                ts[r, k] = time.perf_counter() - t0
        out[f"{gap:g}"] = (np.median(ts, 0) * 1e3).tolist()
        print(f"warm-up after {gap:g} s: " + " ".join(f"{v:.2f}" for v in out[f"{gap:g}"][:10]) + " ms ...", flush=True)
    return dict(n=n, errors="per problem", rounds=rounds, ms_by_call=out)


#: Batch sizes of the size sweep: exact buckets (16,448, 32,832), powers of two (16,384, 65,536)
#: and sizes users pick (1,000, 20,000, 50,000, 100,000).
SIZES = (1000, 16384, 16448, 20000, 32832, 50000, 65536, 100000)


def bench_sizes(sizes, repeats, seed=2):
    """rpsjax's FDS and IDS alone over ``sizes``, from NumPy and from jnp inputs, with a shared
    and a per-problem error set: solves per second (median of ``repeats`` calls after a warm-up)
    and the chunks each size is solved in."""
    rng = np.random.default_rng(seed)
    out = []
    for n in sizes:
        for per_problem in (False, True):
            task, geom = random_problems(rng, n, per_problem)
            q = np.asarray(rpsjax.ids(task, geom).q)
            for kind, known in (("fds", q), ("ids", np.asarray(task))):
                fn = rpsjax.fds if kind == "fds" else rpsjax.ids
                row = {
                    "kind": kind,
                    "n": n,
                    "errors": "per problem" if per_problem else "shared",
                    "chunks": [size for _, _, size in batching.chunks(n)],
                }
                for inputs, convert in (("numpy", np.asarray), ("jnp", jnp.asarray)):
                    k, g = convert(known), jax.tree_util.tree_map(convert, geom)
                    sol, t, _ = timed(lambda: fn(k, g), repeats)
                    row[inputs] = dict(per_s=n / t, converged=float(np.mean(np.asarray(sol.converged))))
                out.append(row)
                print(
                    f"sizes {kind} {n:>7} {row['errors']:>11}: numpy {row['numpy']['per_s']:,.0f}/s, "
                    f"jnp {row['jnp']['per_s']:,.0f}/s, chunks {row['chunks']}",
                    flush=True,
                )
    return out


def commit():
    """The commit the benchmark runs on (with ``+`` if the work tree has changes), or None."""
    import subprocess

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    try:
        sha = subprocess.run(
            ["git", "-C", root, "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", root, "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None
    return sha + ("+" if dirty else "")


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--n", type=int, default=100_000)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--scipy", type=int, default=200)
    p.add_argument("--check", type=int, default=5000, help="problems judged by the NumPy loop equations")
    p.add_argument(
        "--json",
        default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "solve_cpu.json"),
        help="write the results here",
    )
    p.add_argument("--sizes", default=",".join(map(str, SIZES)), help="batch sizes of the size sweep ('' for none)")
    p.add_argument(
        "--batch-sizes",
        default="1,32,1000,10000,100000",
        help="problems per call at which every solver runs in its chosen configuration",
    )
    p.add_argument(
        "--theseus", type=int, default=1000, help="problems on which Theseus's configurations are tried (0: no Theseus)"
    )
    p.add_argument("--sizes-only", action="store_true", help="only the size sweep (no peers): a quick check of a change")
    p.add_argument("--warm-up-only", action="store_true", help="only the cost of a pause (bench_warm_up), in a fresh process")
    args = p.parse_args()
    meta = dict(  # the commit before any results file is opened (opening one for writing changes the work tree)
        device=jax.devices()[0].platform, commit=commit(), command="python benchmarks/bench_solve.py " + shlex.join(sys.argv[1:])
    )

    def save(name, **results):  # beside --json, or as it (nothing without it)
        if args.json:
            with open(os.path.join(os.path.dirname(args.json), name or os.path.basename(args.json)), "w") as f:
                json.dump({**results, **meta}, f, indent=1)

    warm = None if args.sizes_only else bench_warm_up()  # first, in a process that has run nothing else
    if args.warm_up_only:
        return save("solve_warm_up_cpu.json", warm_up=warm)
    sizes = bench_sizes([int(n) for n in args.sizes.split(",") if n], max(args.repeats, 5)) if args.sizes else []
    if args.sizes_only:
        return save("solve_sizes_cpu.json", sizes=sizes)
    rows = []
    for kind in ("fds", "ids"):
        for per_problem in (False, True):
            row = bench(
                kind,
                per_problem,
                args.n,
                args.repeats,
                args.scipy,
                args.check,
                [int(m) for m in args.batch_sizes.split(",") if m],
                args.theseus,
            )
            rows.append(row)
            r = row["rpsjax"]["per_s"]
            print(
                f"{kind} errors {row['errors']:>11}: "
                + "  ".join(
                    f"{k} {row[k]['per_s']:,.0f}/s (x{r / row[k]['per_s']:.1f}, ok {row[k]['success']:.4f}, "
                    f"compile {row[k]['compile_s']:.1f}s, it med {row[k].get('iterations', {}).get('median', '-')} "
                    f"max {row[k].get('iterations', {}).get('max', '-')})"
                    for k in ("rpsjax", "optimistix", "jaxopt", "theseus", "scipy", "scipy_as_written")
                    if k in row
                ),
                flush=True,
            )
    s = bench_stragglers(args.n, args.repeats)
    print(f"stragglers: {s}", flush=True)
    save(None, rows=rows, stragglers=s, warm_up=warm, sizes=sizes)


if __name__ == "__main__":
    main()
