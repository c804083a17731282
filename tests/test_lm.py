"""The batched Levenberg-Marquardt loop and its Cholesky solve on textbook problems, against
NumPy and scipy."""

import jax.numpy as jnp
import numpy as np
from scipy.optimize import least_squares as scipy_least_squares

from rpsjax import Status
from rpsjax import _lm as lm


def test_cholesky_solve_matches_numpy_on_random_spd_systems():
    rng = np.random.default_rng(0)
    n, b = 5, 64
    m = rng.normal(size=(b, n, n))
    a = m @ np.swapaxes(m, 1, 2) + 0.1 * np.eye(n)  # SPD, condition up to ~1e4
    rhs = rng.normal(size=(b, n))
    x = lm.cholesky_solve(
        [[jnp.asarray(a[:, i, j]) for j in range(n)] for i in range(n)], [jnp.asarray(rhs[:, i]) for i in range(n)]
    )
    np.testing.assert_allclose(
        np.stack([np.asarray(v) for v in x], -1), np.linalg.solve(a, rhs[..., None])[..., 0], rtol=1e-9, atol=1e-12
    )
    # Not positive definite: NaN (the LM rejects such a step), never a wrong finite answer.
    bad = lm.cholesky_solve(
        [[jnp.asarray([1.0]), jnp.asarray([2.0])], [jnp.asarray([2.0]), jnp.asarray([1.0])]],
        [jnp.asarray([1.0]), jnp.asarray([1.0])],
    )
    assert np.all(np.isnan([float(v[0]) for v in bad]))


def _rosenbrock(u, a):
    x, y = u
    return (10.0 * (y - x * x), 1.0 - x + 0 * a)


def test_rosenbrock_from_the_textbook_start_and_a_batch_of_others():
    starts = np.array([[-1.2, 1.0], [0.0, 0.0], [2.0, -1.0], [-3.0, 5.0]]).T  # (n, B)
    res = lm.least_squares(_rosenbrock, jnp.asarray(starts), jnp.zeros(4), -1, atol=1e-14, max_steps=200)
    assert np.all(np.asarray(res.status) == Status.CONVERGED)
    np.testing.assert_allclose(np.asarray(res.u), np.ones((2, 4)), atol=1e-12)
    # MINPACK's LM with the same analytic Jacobian from each start (its nfev: one evaluation per
    # trial step, and the start's): the same method with Moré's trust region instead of Nielsen's
    # damping takes a like number of trial steps; rpsjax at most twice as many.
    for k, start in enumerate(starts.T):
        ref = scipy_least_squares(
            lambda v: [10 * (v[1] - v[0] ** 2), 1 - v[0]],
            start,
            jac=lambda v: [[-20 * v[0], 10.0], [-1.0, 0.0]],
            method="lm",
            xtol=1e-15,
        )
        assert ref.status > 0 and np.allclose(ref.x, 1.0, atol=1e-12)
        assert int(res.steps[k]) <= 2 * ref.nfev, (k, int(res.steps[k]), ref.nfev)


def test_inconsistent_linear_system_stops_stationary_at_the_least_squares_solution():
    """Three lines that do not meet: no zero, the LM must stop at the NumPy lstsq point."""
    a = np.array([[1.0, 1.0], [1.0, -1.0], [1.0, 2.0]])
    b = np.array([2.0, 0.0, 3.5])

    def fun(u, _):
        x, y = u
        return tuple(a[i, 0] * x + a[i, 1] * y - b[i] for i in range(3))

    res = lm.least_squares(fun, jnp.zeros((2, 1)), jnp.zeros(1), -1, atol=1e-12, max_steps=100)
    assert int(res.status[0]) == Status.STATIONARY
    # Steps are judged by the cost, which near a minimum with a non-zero residual changes by
    # (du)^2: it places the point to about sqrt(eps) ~ 1.5e-8, relative.
    np.testing.assert_allclose(np.asarray(res.u)[:, 0], np.linalg.lstsq(a, b, rcond=None)[0], rtol=1.5e-8)


def test_step_limit_and_a_nonfinite_start():
    res = lm.least_squares(_rosenbrock, jnp.asarray([[-1.2, np.nan], [1.0, 0.0]]), jnp.zeros(2), -1, atol=1e-14, max_steps=3)
    assert [int(s) for s in res.status] == [Status.MAX_STEPS, Status.NONFINITE]
    assert int(res.steps[0]) == 3


# ---------------------------------------------------------------------------- one catalogue, every transformation
# Each problem of the catalogue is solved alone, in a batch of 64 (the others zero-residual
# fillers that finish at their start) with the compaction of stragglers on and off, and under
# vmap over two such batches: every transformation gives the answer alone gives, which is the
# reference (closed form or NumPy), with the expected status and the same step count.


def _trig3(u, _):
    x, y, z = u
    return (jnp.sin(x) - 0.5, y * y - 4.0, x * z - 1.0)


def _rank_deficient(u, _):  # one equation twice: every point of x + y = 2 solves it
    x, y = u
    return (x + y - 2.0, 2.0 * x + 2.0 * y - 4.0)


_LINES = (np.array([[1.0, 1.0], [1.0, -1.0], [1.0, 2.0]]), np.array([2.0, 0.0, 3.5]))


def _inconsistent(u, _):  # three lines that do not meet
    a, b = _LINES
    return tuple(a[i, 0] * u[0] + a[i, 1] * u[1] - b[i] for i in range(3))


#: name: (residual, start, reference solution, status, how close the solution is placed)
CATALOGUE = {
    "rosenbrock": (_rosenbrock, [-1.2, 1.0], [1.0, 1.0], Status.CONVERGED, 1e-12),
    "trig3": (_trig3, [0.3, 1.5, 2.0], [np.pi / 6, 2.0, 6 / np.pi], Status.CONVERGED, 1e-12),
    # From the origin every step is along J^T r, i.e. (1, 1): the minimum-norm solution, up to
    # the rounding of the damped solve along the null direction, eps cond(J^T J + mu I) ~ 4e-7
    # (mu = 1e-9 of the diagonal, lm.DAMPING_START).
    "rank_deficient": (_rank_deficient, [0.0, 0.0], [1.0, 1.0], Status.CONVERGED, 1e-6),
    "inconsistent": (_inconsistent, [0.0, 0.0], list(np.linalg.lstsq(*_LINES, rcond=None)[0]), Status.STATIONARY, 3e-8),
    "nonfinite_start": (_rosenbrock, [np.nan, 0.0], None, Status.NONFINITE, None),
    "start_at_the_root": (_rosenbrock, [1.0, 1.0], [1.0, 1.0], Status.CONVERGED, 0.0),
}


def _transformations(fun, start):
    """``{name: (u (n,), status, steps)}`` of the problem under each transformation."""
    import jax

    size = 64
    switched = lambda u, a: tuple(a * r for r in fun(u, 0.0))  # noqa: E731  (a = 0: a filler, solved at its start)

    def solve(u0, a, compact_ratio):
        res = lm.least_squares(switched, u0, a, -1, atol=1e-14, max_steps=200, compact_ratio=compact_ratio)
        return res.u, res.status, res.steps, res.trips

    u_batch = np.tile(np.nan_to_num(np.asarray(start))[:, None], (1, size))
    u_batch[:, 0] = start
    a_batch = np.zeros(size)
    a_batch[0] = 1.0
    alone = jax.jit(solve, static_argnums=2)(jnp.asarray(start)[:, None], jnp.ones(1), 32)
    out = {"alone": alone}
    for name, ratio in (("compaction on", 32), ("compaction off", 10**6)):
        out[name] = jax.jit(solve, static_argnums=2)(jnp.asarray(u_batch), jnp.asarray(a_batch), ratio)
    vmapped = jax.jit(jax.vmap(lambda u, a: solve(u, a, 32)))(jnp.stack([u_batch] * 2), jnp.stack([a_batch] * 2))
    out["vmap, compaction on"] = jax.tree_util.tree_map(lambda x: x[1], vmapped)
    return out


def test_every_problem_of_the_catalogue_is_solved_alike_by_every_transformation():
    for name, (fun, start, reference, status, close) in CATALOGUE.items():
        runs = _transformations(fun, start)
        u0, _, steps0, _ = runs["alone"]
        for how, (u, st, steps, trips) in runs.items():
            assert int(st[0]) == status, (name, how, Status(int(st[0])).name)
            assert int(steps[0]) == int(steps0[0]), (name, how)
            assert np.all(np.asarray(st[1:]) == Status.CONVERGED) and np.all(np.asarray(steps[1:]) == 0), (name, how)
            if status == Status.CONVERGED:  # a solution: every equation within the tolerance
                assert np.max(np.abs(fun(tuple(np.asarray(u)[:, :1]), 0.0))) <= 1e-14, (name, how)
            if reference is not None:
                np.testing.assert_allclose(np.asarray(u)[:, 0], reference, rtol=0, atol=close, err_msg=f"{name}, {how}")
                np.testing.assert_allclose(
                    np.asarray(u)[:, 0], np.asarray(u0)[:, 0], rtol=0, atol=1e-14, err_msg=f"{name}, {how}"
                )
        if int(steps0[0]) > 1:  # the straggler was finished in the compacted batch, and only there
            assert int(runs["compaction on"][3][1]) > 0 and int(runs["compaction off"][3][1]) == 0, name
