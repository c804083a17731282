"""A batched Levenberg-Marquardt loop for many small square systems at once.

The batch is one ``lax.while_loop`` over arrays with a leading batch axis ``B``: a finished
problem stops changing, and once few problems are left running the loop gathers them into a
smaller batch, so a handful of slow problems do not make every lane pay for their iterations.
Nothing raises inside traced code: each problem ends with a status code.
"""

from __future__ import annotations

import enum
import functools
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ._fusion import stored


class Status(enum.IntEnum):
    """Per-problem result codes. ``CONVERGED`` (0) is the only success."""

    CONVERGED = 0
    MAX_STEPS = 1  #: the step limit was reached before the residual tolerance (or the solver's
    #: own equations met it while the caller's full check did not: see rpsjax._solve)
    STATIONARY = 2  #: a local minimum of the residual above tolerance: no solution in this mode
    NONFINITE = 3  #: the input, the start point or the residual there is NaN or inf
    DEGENERATE = 4  #: the geometry has coincident platform or base joints (e.g. ``r_p = 0``)
    SINGULAR = 5  #: the equations hold, but at a singular point: the solution is not locally unique


MESSAGES = {
    Status.CONVERGED: "converged: every loop equation within tolerance",
    Status.MAX_STEPS: "step limit reached before the loop equations met their tolerance",
    Status.STATIONARY: "stationary point with non-zero residual: no solution in this assembly mode",
    Status.NONFINITE: "non-finite input, start point or residual",
    Status.DEGENERATE: "degenerate geometry: coincident platform or base joints",
    Status.SINGULAR: "singular configuration: the loop equations hold but their Jacobian is singular",
}

RUNNING = -1  # internal: still iterating


class LMState(NamedTuple):
    """Loop state; ``B`` problems, ``n`` unknowns, ``m`` equations.

    Vectors are tuples of ``(B,)`` arrays (``u[k]`` is unknown ``k`` of every problem) and the
    Jacobian a tuple of rows: every operation of the loop is then one contiguous elementwise
    loop over the batch, with no stacking inside the loop.
    """

    u: tuple  # n x (B,) current unknowns
    r: tuple  # m x (B,) residual at u
    jac: tuple  # m x n x (B,) Jacobian at u (None: an entry that is zero by the problem's structure)
    u_trial: tuple  # n x (B,) the proposed step's point, decided on in the next iteration
    r_trial: tuple  # m x (B,)
    jac_trial: tuple  # m x n x (B,)
    predicted: jax.Array  # (B,) cost reduction the linear model predicts for the trial
    mu: jax.Array  # (B,) damping
    nu: jax.Array  # (B,) damping growth factor after a rejected step
    stall: jax.Array  # (B,) int32, consecutive accepted steps that barely reduced the cost
    steps: jax.Array  # (B,) int32, trial steps decided on
    status: jax.Array  # (B,) int32, RUNNING or a Status


class LMResult(NamedTuple):
    u: jax.Array  # (n, B)
    r: jax.Array  # (m, B) the residual at u (finfo.max where the start point was not finite: NONFINITE)
    steps: jax.Array  # (B,) int32
    status: jax.Array  # (B,) int32
    jac: tuple  # m x n x (B,) the Jacobian at u (at the start for NONFINITE)
    trips: jax.Array  # (2,) int32: iterations of the loop over the whole batch, then of the compacted
    # one (each decides on one trial step of every running problem)


def cholesky_solve(a, b):
    """Solve ``a x = b`` for symmetric positive definite ``a`` given as nested lists of arrays.

    ``a[i][j]`` and ``b[i]`` are arrays over the batch (``(B,)``); returns ``x`` as a list.
    Unrolled over the (small, static) ``n`` so that each operation is one contiguous vector op
    across the batch. A matrix that is not positive definite gives NaN (a rejected step upstream).
    """
    n = len(b)
    low = [[None] * n for _ in range(n)]
    for j in range(n):
        s = a[j][j]
        for k in range(j):
            s = s - low[j][k] * low[j][k]
        d = jnp.sqrt(s)
        low[j][j] = d
        inv = 1.0 / d
        for i in range(j + 1, n):
            s = a[i][j]
            for k in range(j):
                s = s - low[i][k] * low[j][k]
            low[i][j] = s * inv
    y = [None] * n
    for i in range(n):
        s = b[i]
        for k in range(i):
            s = s - low[i][k] * y[k]
        y[i] = s / low[i][i]
    x = [None] * n
    for i in reversed(range(n)):
        s = y[i]
        for k in range(i + 1, n):
            s = s - low[k][i] * x[k]
        x[i] = s / low[i][i]
    return x


def _normal_equations(jac, r):
    """``J^T J`` (nested lists) and ``J^T r`` (list), unrolled over the rows; None entries of
    ``jac`` are zeros (no product is formed with them)."""
    m, n = len(jac), len(jac[0])
    g = [sum(jac[i][a] * r[i] for i in range(m) if jac[i][a] is not None) for a in range(n)]
    h = [
        [sum(jac[i][a] * jac[i][b] for i in range(m) if jac[i][a] is not None and jac[i][b] is not None) for b in range(n)]
        for a in range(n)
    ]
    return h, g


def _all_finite(*trees):
    leaves = jax.tree_util.tree_leaves(trees)
    return functools.reduce(jnp.logical_and, [jnp.isfinite(x) for x in leaves])


def _jtj_diag_max(jac):
    """Largest diagonal entry of ``J^T J``, per problem."""
    return functools.reduce(jnp.maximum, [sum(row[i] * row[i] for row in jac if row[i] is not None) for i in range(len(jac[0]))])


def _sq(v):
    return sum(x * x for x in v)


def _max_abs(v):
    return functools.reduce(jnp.maximum, [jnp.abs(x) for x in v])


def forward_jacobian(fun, u, a):
    """The residual (m arrays) and its Jacobian (m rows of n) at ``u`` (n arrays): forward mode,
    one unknown at a time; XLA shares the primal computation between them."""
    n, cols = len(u), []
    for j in range(n):
        f = lambda x, j=j: tuple(fun(u[:j] + (x,) + u[j + 1 :], a))  # noqa: E731
        r, col = jax.jvp(f, (u[j],), (jnp.ones_like(u[j]),))
        cols.append(col)
    return r, tuple(tuple(cols[j][i] for j in range(n)) for i in range(len(r)))


def dense_jacobian(jac):
    """A Jacobian of :class:`LMResult` with its structural zeros (None) as zero arrays."""
    like = next(x for row in jac for x in row if x is not None)
    return tuple(tuple(jnp.zeros_like(like) if x is None else x for x in row) for row in jac)


# ---------------------------------------------------------------------------- the policy
# Damping, acceptance and damping update, shared by every fit of rpsjax (these square systems
# and the calibrations' dense least squares, rpsjax._calibration).

#: The damping starts at this fraction of the largest diagonal entry of ``J^T J``.
DAMPING_START = 1e-9


def initial_damping(jtj_diag_max):
    """The starting damping ``mu``, per problem."""
    return DAMPING_START * jtj_diag_max


def gain_ratio(cost, cost_trial, predicted):
    """``rho``: the cost's decrease over the decrease the linear model predicted (0 where it predicted none)."""
    return jnp.where(predicted > 0, (cost - cost_trial) / jnp.where(predicted > 0, predicted, 1.0), 0.0)


def accepted(active, finite, cost, cost_trial):
    """A trial is taken when it is finite and lowers the cost."""
    return active & finite & (cost_trial < cost)


#: After a taken step whose decrease the linear model predicted this well (``rho`` above it),
#: and which followed a taken step, the damping falls by :data:`FAST_DECREASE`: a
#: calibration's damping, raised by the rejected steps of its first iterations, then reaches
#: the Gauss-Newton regime in a few steps instead of a third per step, while in a curved
#: valley, where steps alternate between rejected and taken, it falls by a third only and
#: stays near the damping that the valley needs (benchmarks/bench_calibrate.py). The square
#: systems take the same steps either way.
GOOD_MODEL = 0.9
FAST_DECREASE = 1.0 / 33.0


def damping_update(mu, nu, active, accept, rho):
    """After a taken step, ``mu`` shrinks by 33 when the linear model predicted the decrease very
    well (``rho > 0.9``) and the step before was taken too (``nu == 2``), by 3 when it predicted
    it well (``rho > 0.25``), else by Nielsen's ``max(1/3, 1 - (2 rho - 1)^3)``, and ``nu = 2``;
    after a rejected step ``mu *= nu`` and ``nu *= 2``. Returns ``(mu, nu)``."""
    nielsen = jnp.maximum(1.0 / 3.0, 1.0 - (2.0 * jnp.clip(rho, 0.0, 1.0) - 1.0) ** 3)
    fast = (rho > GOOD_MODEL) & (nu <= 2.0)
    factor = jnp.where(fast, FAST_DECREASE, jnp.where(rho > 0.25, 1.0 / 3.0, nielsen))
    return (
        jnp.where(accept, mu * factor, jnp.where(active, mu * nu, mu)),
        jnp.where(accept, 2.0, jnp.where(active, 2.0 * nu, nu)),
    )


def _initial_state(fun_and_jac, u0, args, tol) -> LMState:
    """The state at the start point, before the first trial step is proposed.

    The start's residual and Jacobian are evaluated here (stored). The start point sets the
    status (NONFINITE, CONVERGED or RUNNING) and the damping; the carried trial is a
    placeholder that :func:`_propose` replaces before the loop.
    """
    n, batch = u0.shape
    dtype = u0.dtype
    u0 = tuple(u0[k] for k in range(n))
    r0, j0 = stored(u0[0], fun_and_jac, u0, args)
    finite = _all_finite(u0, r0, j0)
    status = jnp.where(~finite, Status.NONFINITE, jnp.where(_max_abs(r0) <= tol, Status.CONVERGED, RUNNING))
    return LMState(
        u=u0,
        r=tuple(jnp.where(finite, x, jnp.finfo(dtype).max) for x in r0),
        jac=j0,
        u_trial=u0,
        r_trial=r0,
        jac_trial=j0,
        predicted=jnp.zeros((batch,), dtype),
        mu=initial_damping(jnp.where(finite, _jtj_diag_max(j0), 1.0)),
        nu=jnp.full((batch,), 2.0, dtype),
        stall=jnp.zeros((batch,), jnp.int32),
        steps=jnp.zeros((batch,), jnp.int32),
        status=status.astype(jnp.int32),
    )


def _propose(fun_and_jac, s: LMState, a) -> LMState:
    """Solve the damped normal equations and evaluate the trial point."""
    n = len(s.u)
    h, g = _normal_equations(s.jac, s.r)
    du = cholesky_solve([[h[i][j] + s.mu if i == j else h[i][j] for j in range(n)] for i in range(n)], [-x for x in g])
    u_trial = tuple(x + d for x, d in zip(s.u, du))
    r_trial, j_trial = fun_and_jac(u_trial, a)
    predicted = 0.5 * sum(d * (s.mu * d - gi) for d, gi in zip(du, g))
    return s._replace(u_trial=u_trial, r_trial=r_trial, jac_trial=j_trial, predicted=predicted)


def _verdict(s: LMState, tol, max_steps: int):
    """Whether to accept the trial, and the new damping, stall count, steps and status."""
    active = s.status == RUNNING
    cost = 0.5 * _sq(s.r)
    cost_trial = 0.5 * _sq(s.r_trial)
    finite = _all_finite(s.u_trial, s.r_trial, s.jac_trial)
    accept = accepted(active, finite, cost, cost_trial)
    mu, nu = damping_update(s.mu, s.nu, active, accept, gain_ratio(cost, cost_trial, s.predicted))
    steps = s.steps + active.astype(jnp.int32)
    converged = accept & (_max_abs(s.r_trial) <= tol)
    # A stationary point: accepted steps keep reducing the cost by a vanishing fraction while
    # it stays above tolerance, or no step can reduce it at all (damping exhausted).
    tiny_gain = accept & (cost - cost_trial <= 1e-6 * cost)
    stall = jnp.where(tiny_gain, s.stall + 1, jnp.where(accept, 0, s.stall))
    unpromising = (stall >= 4) | (mu > 1e16 * (1.0 + _jtj_diag_max(s.jac)))
    later = jnp.where(unpromising, Status.STATIONARY, jnp.where(steps >= max_steps, Status.MAX_STEPS, RUNNING))
    status = jnp.where(active, jnp.where(converged, Status.CONVERGED, later), s.status)
    return accept, mu, nu, stall.astype(jnp.int32), steps, status.astype(jnp.int32)


def _decide(s: LMState, tol, max_steps: int) -> LMState:
    """Accept or reject the trial carried in the state, update the damping and the status.

    Deciding at the start of the next iteration, on values the loop has carried, keeps XLA
    from fusing the trial's whole computation into each select below (and repeating it).
    """
    # Stored: otherwise every select below recomputes the decision from the whole trial.
    accept, mu, nu, stall, steps, status = stored(s.mu, functools.partial(_verdict, max_steps=max_steps), s, tol)
    keep = lambda new, old: jnp.where(accept, new, old)  # noqa: E731
    u = jax.tree_util.tree_map(keep, s.u_trial, s.u)
    r = jax.tree_util.tree_map(keep, s.r_trial, s.r)
    jac = jax.tree_util.tree_map(keep, s.jac_trial, s.jac)
    return s._replace(u=u, r=r, jac=jac, mu=mu, nu=nu, stall=stall, steps=steps, status=status)


def _compact(s: LMState, args, args_axes, small: int, finish):
    """Gather the (at most ``small``) running problems, ``finish`` them, scatter them back;
    returns the state and ``finish``'s trip count."""
    size = s.status.shape[0]
    running = s.status == RUNNING
    (idx,) = jnp.nonzero(running, size=small, fill_value=0)
    valid = jnp.arange(small) < jnp.sum(running)
    take = lambda x: x[..., idx]  # noqa: E731
    sub = jax.tree_util.tree_map(take, s)
    # Padding slots are copies of problem 0: mark them finished so they do not iterate.
    sub = sub._replace(status=jnp.where(valid, sub.status, Status.MAX_STEPS).astype(jnp.int32))
    sub_args = jax.tree_util.tree_map(lambda x, ax: x if ax is None else take(x), args, args_axes)
    sub, trips = finish(sub, sub_args, idx)
    target = jnp.where(valid, idx, size)  # out-of-range index: dropped by the scatter
    return jax.tree_util.tree_map(lambda full, part: full.at[..., target].set(part, mode="drop"), s, sub), trips


def least_squares(
    fun: Callable,
    u0: jax.Array,
    args,
    args_axes,
    *,
    atol,
    max_steps: int,
    compact_ratio: int = 32,
    jacobian: Callable | None = None,
) -> LMResult:
    """Solve ``fun(u, args) = 0`` for every problem of a batch by Levenberg-Marquardt.

    Args:
      fun: residual of the whole batch, elementwise across it: a tuple of ``n`` arrays
        ``(B,)`` (the unknowns) and ``args`` -> a tuple of ``m`` arrays ``(B,)``.
      u0: ``(n, B)`` start points.
      args: pytree of problem data; a leaf with axis -1 in ``args_axes`` is per problem
        (last axis ``B``), a leaf with ``None`` is shared by the batch.
      args_axes: pytree of -1 / None matching ``args``.
      atol: ``(B,)`` or scalar, tolerance on ``max|fun|``.
      max_steps: trial steps allowed per problem.
      compact_ratio: once at most ``B / compact_ratio`` problems are still running, the loop
        gathers them into a batch that much smaller and finishes them there (one level of
        compaction: the program holds two copies of the loop).
      jacobian: ``(u, args) -> (fun(u, args), J)`` with ``J`` m rows of n arrays ``(B,)``, None
        for an entry that is zero by the problem's structure (XLA does not drop a product with
        zeros); default :func:`forward_jacobian`.

    Returns an LMResult (batch last); ``status`` holds Status codes.
    """
    batch = u0.shape[1]
    atol = jnp.broadcast_to(jnp.asarray(atol, u0.dtype), (batch,))
    fun_and_jac = functools.partial(forward_jacobian, fun) if jacobian is None else jacobian

    def loop(s, a, tol, small):  # iterate while more than ``small`` problems run; trips
        body = lambda c: (_propose(fun_and_jac, _decide(c[0], tol, max_steps), a), c[1] + 1)  # noqa: E731
        return jax.lax.while_loop(lambda c: jnp.sum(c[0].status == RUNNING) > small, body, (s, jnp.int32(0)))

    small = batch // compact_ratio if batch >= 2 * compact_ratio else 0
    # The first trial is proposed before the loop, which then decides and proposes: a program
    # one proposal longer than a loop that starts by deciding on the start point itself, but
    # whose every trip takes a step (benchmarks/ab.py measures the two).
    final, trips = loop(_propose(fun_and_jac, _initial_state(fun_and_jac, u0, args, atol), args), args, atol, small)
    small_trips = jnp.int32(0)
    if small:
        finish = lambda sub, sub_args, idx: loop(sub, sub_args, atol[idx], 0)  # noqa: E731
        final, small_trips = jax.lax.cond(
            jnp.any(final.status == RUNNING),
            lambda s: _compact(s, args, args_axes, small, finish),
            lambda s: (s, small_trips),
            final,
        )
    return LMResult(jnp.stack(final.u), jnp.stack(final.r), final.steps, final.status, final.jac, jnp.stack([trips, small_trips]))
