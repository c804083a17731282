"""The batched Levenberg-Marquardt loop and its Cholesky solve on textbook problems, against
NumPy and scipy."""

import jax.numpy as jnp
import numpy as np
from scipy.optimize import least_squares as scipy_least_squares

from rpsjax import lm
from rpsjax.lm import Status


def test_cholesky_solve_matches_numpy_on_random_spd_systems():
    rng = np.random.default_rng(0)
    n, b = 5, 64
    m = rng.normal(size=(b, n, n))
    a = m @ np.swapaxes(m, 1, 2) + 0.1 * np.eye(n)  # SPD, condition up to ~1e4
    rhs = rng.normal(size=(b, n))
    x = lm.cholesky_solve([[jnp.asarray(a[:, i, j]) for j in range(n)] for i in range(n)],
                          [jnp.asarray(rhs[:, i]) for i in range(n)])
    np.testing.assert_allclose(np.stack([np.asarray(v) for v in x], -1), np.linalg.solve(a, rhs[..., None])[..., 0], rtol=1e-9, atol=1e-12)
    # Not positive definite: NaN (the LM rejects such a step), never a wrong finite answer.
    bad = lm.cholesky_solve([[jnp.asarray([1.0]), jnp.asarray([2.0])], [jnp.asarray([2.0]), jnp.asarray([1.0])]],
                            [jnp.asarray([1.0]), jnp.asarray([1.0])])
    assert np.all(np.isnan([float(v[0]) for v in bad]))


def _rosenbrock(u, a):
    x, y = u
    return (10.0 * (y - x * x), 1.0 - x + 0 * a)


def test_rosenbrock_from_the_textbook_start_and_a_batch_of_others():
    starts = np.array([[-1.2, 1.0], [0.0, 0.0], [2.0, -1.0], [-3.0, 5.0]]).T  # (n, B)
    res = lm.least_squares(_rosenbrock, jnp.asarray(starts), jnp.zeros(4), -1, atol=1e-14, max_steps=200)
    assert np.all(np.asarray(res.status) == Status.CONVERGED)
    np.testing.assert_allclose(np.asarray(res.u), np.ones((2, 4)), atol=1e-12)
    # scipy's MINPACK LM from the textbook start, for the step count's order of magnitude.
    ref = scipy_least_squares(lambda v: [10 * (v[1] - v[0] ** 2), 1 - v[0]], [-1.2, 1.0], method="lm", xtol=1e-15)
    assert int(res.steps[0]) <= 3 * ref.nfev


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
    res = lm.least_squares(_rosenbrock, jnp.asarray([[-1.2, np.nan], [1.0, 0.0]]), jnp.zeros(2), -1, atol=1e-14,
                           max_steps=3)
    assert [int(s) for s in res.status] == [Status.MAX_STEPS, Status.NONFINITE]
    assert int(res.steps[0]) == 3
