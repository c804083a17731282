"""Extended IDS/FDS against the closed form, scipy on the same equations, and themselves."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import STRAGGLER_GEOMETRY, STRAGGLER_Q, random_errors, random_tasks, take
from scipy.optimize import least_squares

import rpsjax
from rpsjax import _batching as batching
from rpsjax import _kinematics as kin
from rpsjax import testing


@pytest.fixture(scope="module")
def tasks1000():
    return random_tasks(np.random.default_rng(0), 1000)


def test_extended_ids_matches_closed_form(tasks1000, nominal):
    exact = rpsjax.ids_ideal(tasks1000, nominal)
    crude = np.concatenate([np.zeros((1000, 2)), tasks1000, np.zeros((1000, 1))], -1)  # x = y = phi = 0
    sol = rpsjax.ids(tasks1000, nominal, start=crude)
    assert bool(jnp.all(sol.converged))
    assert int(jnp.min(sol.iterations)) >= 2  # the LM really had work to do
    err = rpsjax.joint_displacement(rpsjax.spherical_joints(sol.pose, nominal), rpsjax.spherical_joints(exact.pose, nominal))
    assert float(jnp.max(err)) <= 1e-12
    assert float(jnp.max(sol.residual)) <= 1e-12


def test_ids_fds_round_trip(tasks1000, nominal):
    sol = rpsjax.ids(tasks1000, nominal)
    back = rpsjax.fds(sol.q, nominal)
    assert bool(jnp.all(back.converged))
    err = rpsjax.joint_displacement(rpsjax.spherical_joints(back.pose, nominal), rpsjax.spherical_joints(sol.pose, nominal))
    assert float(jnp.max(err)) <= 1e-11
    np.testing.assert_allclose(back.pose[:, 2:5], tasks1000, atol=1e-12)


def test_round_trip_with_random_errors(batch):
    task, geom, sol = batch
    assert bool(jnp.all(sol.converged)) and float(jnp.max(sol.residual)) <= 1e-12
    back = rpsjax.fds(sol.q, geom)
    assert bool(jnp.all(back.converged)) and float(jnp.max(back.residual)) <= 1e-12
    np.testing.assert_allclose(back.pose, sol.pose, atol=1e-11)
    np.testing.assert_allclose(back.lam, sol.lam, atol=1e-11)


def _scipy_solve(kind, known, g, u0):
    """scipy's LM on the 9 loop equations as the NumPy reference model writes them; ``g`` a
    :func:`rpsjax.testing.numpy_geometry`."""

    def fun(u):
        if kind == "ids":
            pose = np.array([u[0], u[1], *known, u[2]])
            q, lam = u[3:6], u[6:9]
        else:
            pose, q, lam = u[:6], known, u[6:9]
        return testing.numpy_loop(pose, q, lam, g)

    return least_squares(fun, u0, method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=2000).x


@pytest.mark.parametrize("kind", ["ids", "fds"])
def test_agrees_with_scipy_least_squares(batch, kind):
    task, geom, sol = batch
    ref_sol = sol if kind == "ids" else rpsjax.fds(sol.q, geom)
    for i in range(8):
        g = take(geom, i)
        pose0 = np.asarray(rpsjax.ids_ideal(task[i], g).pose)  # scipy's own start: the ideal model
        q0, lam0 = (np.asarray(x) for x in kin.leg_variables(pose0, g))
        gd = testing.numpy_geometry(g)
        if kind == "ids":
            u = _scipy_solve("ids", task[i], gd, np.concatenate([pose0[[0, 1, 5]], q0, lam0]))
            mine = np.concatenate([ref_sol.pose[i, [0, 1, 5]], ref_sol.q[i], ref_sol.lam[i]])
        else:
            u = _scipy_solve("fds", np.asarray(sol.q[i]), gd, np.concatenate([pose0, lam0]))
            mine = np.concatenate([ref_sol.pose[i], ref_sol.lam[i]])
        np.testing.assert_allclose(mine, u, atol=1e-10, rtol=0)


def test_batch_equals_one_by_one(batch):
    task, geom, sol = batch
    for i in range(4):
        one = rpsjax.ids(task[i], take(geom, i))
        assert one.pose.shape == (6,)
        np.testing.assert_allclose(one.pose, sol.pose[i], atol=1e-14, rtol=0)
        assert int(one.iterations) == int(sol.iterations[i])


def test_a_solve_of_constants_inside_a_callers_jit(batch):
    """With the compilation cache on (as in the suite) a solve of concrete inputs runs rpsjax's
    kept program; inside a caller's jit that program becomes part of the caller's, which takes
    no compiler options of rpsjax's own."""
    task, geom, sol = batch
    one = take(geom, 0)
    inside = jax.jit(lambda s: rpsjax.ids(task[0], one).pose * s)(1.0)
    np.testing.assert_allclose(inside, sol.pose[0], atol=1e-14, rtol=0)


def test_broadcasting_and_shapes(nominal):
    q = np.full((2, 5, 3), 1.9)
    g = random_errors(np.random.default_rng(3), 5)
    sol = rpsjax.fds(q, g)
    assert sol.pose.shape == (2, 5, 6) and sol.status.shape == (2, 5) and sol.lam.shape == (2, 5, 3)
    np.testing.assert_allclose(sol.pose[0], sol.pose[1], atol=0)
    assert rpsjax.fds(np.zeros((0, 3)), nominal).pose.shape == (0, 6)


def test_warm_start_from_previous_solution(nominal):
    q = np.array([[1.90, 1.95, 2.0], [1.901, 1.951, 2.001]])
    cold = rpsjax.fds(q[1], nominal)
    warm = rpsjax.fds(q[1], nominal, start=rpsjax.fds(q[0], nominal))
    np.testing.assert_allclose(warm.pose, cold.pose, atol=1e-13)
    assert int(warm.iterations) <= int(cold.iterations)
    # A start in the other rotation mode (phi + pi) is followed, not overridden.
    flipped = np.asarray(cold.pose).copy()
    flipped[5] += np.pi
    other = rpsjax.fds(q[1], nominal, start=flipped)
    assert other.converged and abs(float(other.pose[5]) - float(cold.pose[5])) > 1.0


def test_fds_start_point_selects_working_mode(batch):
    task, geom, sol = batch
    back = rpsjax.fds(sol.q, geom)
    assert float(jnp.max(jnp.abs(back.pose[:, 5]))) < 0.5 and float(jnp.min(back.pose[:, 2])) > 1.0


def test_straggler_reports_stationary_point():
    g = rpsjax.Geometry(**{k: np.asarray(v) for k, v in STRAGGLER_GEOMETRY.items()})
    sol = rpsjax.fds(np.asarray(STRAGGLER_Q), g)
    assert not bool(sol.converged)
    assert int(sol.status) == rpsjax.Status.STATIONARY
    assert float(sol.residual) > 1e-6 and int(sol.iterations) < 100
    # scipy from the same start finds no zero either: the residual stays far above tolerance.
    u0 = np.concatenate(
        [
            np.asarray(rpsjax.fds_start_pose(np.asarray(STRAGGLER_Q), g)),
            np.asarray(kin.leg_variables(rpsjax.fds_start_pose(np.asarray(STRAGGLER_Q), g), g)[1]),
        ]
    )
    u = _scipy_solve("fds", np.asarray(STRAGGLER_Q), testing.numpy_geometry(g), u0)
    res = np.asarray(rpsjax.loop_residual(u[:6], np.asarray(STRAGGLER_Q), u[6:], g))
    assert np.max(np.abs(res)) > 1e-6


def test_straggler_does_not_slow_the_batch(batch):
    """The straggler's lane is compacted: the good problems keep their iteration counts."""
    task, geom, sol = batch
    n = 128
    q = np.concatenate([np.asarray(sol.q)] * 2)
    g = jax.tree_util.tree_map(lambda x: jnp.concatenate([x, x]), geom)
    g = jax.tree_util.tree_map(lambda x, v: x.at[n - 1].set(jnp.asarray(v)), g, rpsjax.Geometry(**STRAGGLER_GEOMETRY))
    q[n - 1] = STRAGGLER_Q
    mixed = rpsjax.fds(q, g)
    assert int(mixed.status[n - 1]) == rpsjax.Status.STATIONARY
    assert bool(jnp.all(mixed.converged[: n - 1]))
    clean = rpsjax.fds(np.asarray(sol.q), geom)
    np.testing.assert_allclose(mixed.pose[:64], clean.pose, atol=1e-14, rtol=0)
    np.testing.assert_array_equal(mixed.iterations[:64], clean.iterations)
    np.testing.assert_array_equal(mixed.iterations[64 : n - 1], clean.iterations[:63])
    assert int(mixed.iterations[n - 1]) > int(np.max(clean.iterations))  # it did iterate longer
    # The loop itself: with compaction the full-width loop stops once few problems run (the
    # straggler finishes in the small one); turned off, it runs as long as the straggler, and
    # no problem's steps, and no converged problem's unknowns, differ between the two. The
    # straggler's search ends in a flat valley, where the two programs' rounding (XLA fuses
    # each loop on its own and contracts multiply-adds into FMAs per fusion) moves its end
    # point: its cost agrees to what the stall rule leaves open (4 steps of at most 1e-6).
    from rpsjax import _lm as lm
    from rpsjax import _solve as solve

    @functools.partial(jax.jit, static_argnums=0)
    def run(ratio, q, g):
        system = solve.reduced_system(solve.FDS, q, g)
        return lm.least_squares(
            system.fun, system.v0, system.args, system.axes, atol=system.atol, max_steps=100, compact_ratio=ratio
        )

    on, off = run(32, jnp.asarray(q), g), run(10**6, jnp.asarray(q), g)
    np.testing.assert_array_equal(np.asarray(on.steps), np.asarray(off.steps))
    conv = np.asarray(mixed.converged)
    np.testing.assert_array_equal(np.asarray(on.u)[:, conv], np.asarray(off.u)[:, conv])
    cost_on, cost_off = (float(np.sum(np.asarray(r.r)[:, n - 1] ** 2)) for r in (on, off))
    assert abs(cost_on - cost_off) <= 4e-6 * cost_off
    np.testing.assert_array_equal(np.asarray(on.steps), np.asarray(mixed.iterations))
    # (each trip decides on one step of every running problem)
    assert int(off.trips[0]) == int(np.max(off.steps)) and int(off.trips[1]) == 0
    assert int(on.trips[0]) <= int(np.max(clean.iterations)) < int(off.trips[0])
    assert int(on.trips[0]) + int(on.trips[1]) == int(off.trips[0])


def test_repeated_calls_do_not_recompile(batch):
    from rpsjax.testing import compiled_solvers

    task, geom, sol = batch
    rpsjax.ids(task + 1e-3, geom)
    before = compiled_solvers()
    for k in range(3):
        rpsjax.ids(task + 1e-4 * k, geom)
    assert compiled_solvers() == before


def test_new_batch_sizes_reuse_compiled_buckets_and_padding_changes_nothing(nominal, monkeypatch):
    """Sizes within one bucket share a compiled program; the padded lanes do not change any real
    problem's result or iterations, nor does a solver compiled for the exact size (``exact_size``,
    one program more); a batch over BUCKET_MAX is solved in chunks with the same answers; chunks
    pad by at most a quarter or BUCKET_MIN problems."""
    from rpsjax.testing import compiled_solvers

    q = np.random.default_rng(3).uniform(1.75, 2.15, (732, 3))
    ref = rpsjax.fds(q[:256], nominal)  # exactly one bucket: no padding
    before = compiled_solvers()
    for n in (205, 230, 255):  # each one chunk of 256 (padded by at most a quarter)
        s = rpsjax.fds(q[:n], nominal)
        np.testing.assert_array_equal(np.asarray(s.pose), np.asarray(ref.pose)[:n])
        np.testing.assert_array_equal(np.asarray(s.iterations), np.asarray(ref.iterations)[:n])
    assert compiled_solvers() == before
    exact = rpsjax.fds(jnp.asarray(q[:230]), nominal, exact_size=True)  # the solver compiled for 230
    assert compiled_solvers() == before + 1
    for field in ("pose", "lam", "status", "iterations", "residual", "cond"):
        np.testing.assert_array_equal(np.asarray(getattr(exact, field)), np.asarray(getattr(ref, field))[:230])
    before = compiled_solvers()
    monkeypatch.setattr(batching, "BUCKET_MAX", 256)
    assert batching.chunks(732) == [(0, 256, 256), (256, 256, 256), (512, 220, 256)]
    whole = rpsjax.fds(q, nominal)
    assert compiled_solvers() == before
    for lo in (0, 256, 512):
        part = rpsjax.fds(q[lo : lo + 256], nominal)
        np.testing.assert_array_equal(np.asarray(whole.pose)[lo : lo + 256], np.asarray(part.pose))
        np.testing.assert_array_equal(np.asarray(whole.iterations)[lo : lo + 256], np.asarray(part.iterations))
    monkeypatch.setattr(batching, "BUCKET_MAX", 65536)
    for n in range(1, 300_000, 997):
        plan = batching.chunks(n)
        assert sum(m for _, m, _ in plan) == n and all(size == m for _, m, size in plan[:-1])
        assert (
            plan[-1][1] <= plan[-1][2] <= max(plan[-1][1] + batching.BUCKET_MIN, 1.25 * plan[-1][1])
            and len(plan) <= n // 65536 + 12
        )


def test_the_fds_jacobian_in_closed_form_is_the_forward_mode_one(batch, nominal):
    """The FDS's reduced Jacobian as its LM takes it (stored joints with an error set per
    problem, recomputed with a shared geometry) equals forward-mode autodiff of its reduced
    equations, and the entries it leaves out are exactly zero there."""
    from rpsjax import _lm as lm
    from rpsjax import _solve as solve

    task, geom, sol = batch
    tile = lambda x: jnp.concatenate([x] * 5)  # noqa: E731  (320 problems: above fusion.MIN_SIZE, so stored)
    for g in (jax.tree_util.tree_map(tile, geom), nominal):
        system = solve.reduced_system(solve.FDS, tile(sol.q), g)
        v = tuple(system.v0 + 0.01 * jnp.sin(jnp.arange(3.0))[:, None])  # off the solution
        r, jac = jax.jit(solve.FDS.residual_and_jacobian)(v, system.args)
        r_ref, jac_ref = jax.jit(lambda v, a: lm.forward_jacobian(solve.FDS.reduced_residual, v, a))(v, system.args)
        np.testing.assert_allclose(np.asarray(r), np.asarray(r_ref), rtol=0, atol=1e-15)
        for row, row_ref in zip(jac, jac_ref):
            for x, x_ref in zip(row, row_ref):
                if x is None:
                    assert np.all(np.asarray(x_ref) == 0.0)
                else:
                    np.testing.assert_allclose(np.asarray(x), np.asarray(x_ref), rtol=1e-12, atol=1e-14)
