"""A batched Levenberg-Marquardt loop for many small square systems at once.

The batch is one ``lax.while_loop`` over arrays with a leading batch axis ``B``: a finished
problem stops changing, and once few problems are left running the loop gathers them into a
smaller batch, so a handful of slow problems do not make every lane pay for their iterations.
Nothing raises inside traced code: each problem ends with a status code.
"""

from __future__ import annotations

import enum
import functools
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from .fusion import stored


class Status(enum.IntEnum):
    """Per-problem result codes. ``CONVERGED`` (0) is the only success."""

    CONVERGED = 0
    MAX_STEPS = 1  #: the step limit was reached before the residual tolerance (or the solver's
    #: own equations met it while the caller's full check did not: see rpsjax.solve)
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
    jac: tuple  # m x n x (B,) Jacobian at u
    u_trial: tuple  # n x (B,) the proposed step's point, decided on in the next iteration
    r_trial: tuple  # m x (B,)
    jac_trial: tuple  # m x n x (B,)
    predicted: jax.Array  # (B,) cost reduction the linear model predicts for the trial
    mu: jax.Array  # (B,) damping
    nu: jax.Array  # (B,) damping growth factor after a rejected step
    stall: jax.Array  # (B,) int32, consecutive accepted steps that barely reduced the cost
    steps: jax.Array  # (B,) int32, trial steps taken
    status: jax.Array  # (B,) int32, RUNNING or a Status


class LMResult(NamedTuple):
    u: jax.Array  # (n, B)
    r: jax.Array  # (m, B)
    steps: jax.Array  # (B,) int32
    status: jax.Array  # (B,) int32
    jac: tuple  # m x n x (B,) the Jacobian at u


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
    """``J^T J`` (nested lists) and ``J^T r`` (list), unrolled over the rows."""
    m, n = len(jac), len(jac[0])
    g = [sum(jac[i][a] * r[i] for i in range(m)) for a in range(n)]
    h = [[sum(jac[i][a] * jac[i][b] for i in range(m)) for b in range(n)] for a in range(n)]
    return h, g


def _all_finite(*trees):
    leaves = jax.tree_util.tree_leaves(trees)
    return functools.reduce(jnp.logical_and, [jnp.isfinite(x) for x in leaves])


def _jtj_diag_max(jac):
    """Largest diagonal entry of ``J^T J``, per problem."""
    return functools.reduce(jnp.maximum, [sum(row[i] * row[i] for row in jac) for i in range(len(jac[0]))])


def _sq(v):
    return sum(x * x for x in v)


def _max_abs(v):
    return functools.reduce(jnp.maximum, [jnp.abs(x) for x in v])


def least_squares(
    fun: Callable,
    u0: jax.Array,
    args,
    args_axes,
    *,
    atol,
    max_steps: int,
    compact_ratio: int = 32,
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
        gathers them into a batch that much smaller and finishes them there.

    Returns an LMResult (batch last); ``status`` holds Status codes.
    """
    n, batch = u0.shape
    dtype = u0.dtype
    atol = jnp.broadcast_to(jnp.asarray(atol, dtype), (batch,))

    def fun_and_jac(u, a):
        # Forward mode, one unknown at a time; XLA shares the primal computation between them.
        cols = []
        for j in range(n):
            f = lambda x, j=j: tuple(fun(u[:j] + (x,) + u[j + 1:], a))  # noqa: E731
            r, col = jax.jvp(f, (u[j],), (jnp.ones_like(u[j]),))
            cols.append(col)
        jac = tuple(tuple(cols[j][i] for j in range(n)) for i in range(len(r)))
        return r, jac

    u0 = tuple(u0[k] for k in range(n))
    # Stored: the first trial's normal equations would otherwise recompute them per entry.
    r0, j0 = stored(u0[0], fun_and_jac, u0, args)
    finite0 = _all_finite(u0, r0, j0)
    conv0 = _max_abs(r0) <= atol
    status0 = jnp.where(~finite0, Status.NONFINITE, jnp.where(conv0, Status.CONVERGED, RUNNING))
    mu0 = 1e-6 * jnp.where(finite0, _jtj_diag_max(j0), 1.0)
    def propose(s: LMState, a) -> LMState:
        """Solve the damped normal equations and evaluate the trial point."""
        h, g = _normal_equations(s.jac, s.r)
        du = cholesky_solve([[h[i][j] + s.mu if i == j else h[i][j] for j in range(n)] for i in range(n)], [-x for x in g])
        u_trial = tuple(x + d for x, d in zip(s.u, du))
        r_trial, j_trial = fun_and_jac(u_trial, a)
        predicted = 0.5 * sum(d * (s.mu * d - gi) for d, gi in zip(du, g))
        return s._replace(u_trial=u_trial, r_trial=r_trial, jac_trial=j_trial, predicted=predicted)

    def decide(s: LMState, tol) -> LMState:
        """Accept or reject the trial carried in the state, update the damping and the status.

        Deciding at the start of the next iteration, on values the loop has carried, keeps
        XLA from fusing the trial's whole computation into each select below (and repeating it).
        """
        def verdict(s):
            active = s.status == RUNNING
            cost = 0.5 * _sq(s.r)
            cost_trial = 0.5 * _sq(s.r_trial)
            finite = _all_finite(s.u_trial, s.r_trial, s.jac_trial)
            accept = active & finite & (cost_trial < cost)
            rho = jnp.where(accept, (cost - cost_trial) / jnp.where(s.predicted > 0, s.predicted, 1.0), 0.0)
            mu_accept = s.mu * jnp.maximum(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
            mu = jnp.where(accept, mu_accept, jnp.where(active, s.mu * s.nu, s.mu))
            nu = jnp.where(accept, 2.0, jnp.where(active, 2.0 * s.nu, s.nu))
            steps = s.steps + active.astype(jnp.int32)
            converged = accept & (_max_abs(s.r_trial) <= tol)
            # A stationary point: accepted steps keep reducing the cost by a vanishing fraction
            # while it stays above tolerance, or no step can reduce it at all (damping exhausted).
            tiny_gain = accept & (cost - cost_trial <= 1e-6 * cost)
            stall = jnp.where(tiny_gain, s.stall + 1, jnp.where(accept, 0, s.stall))
            unpromising = (stall >= 4) | (mu > 1e16 * (1.0 + _jtj_diag_max(s.jac)))
            status = jnp.where(
                active,
                jnp.where(
                    converged,
                    Status.CONVERGED,
                    jnp.where(unpromising, Status.STATIONARY, jnp.where(steps >= max_steps, Status.MAX_STEPS, RUNNING)),
                ),
                s.status,
            ).astype(jnp.int32)
            return accept, mu, nu, stall.astype(jnp.int32), steps, status

        # Stored: otherwise every select below recomputes the decision from the whole trial.
        accept, mu, nu, stall, steps, status = stored(s.mu, verdict, s)
        keep = lambda new, old: jnp.where(accept, new, old)  # noqa: E731
        u = jax.tree_util.tree_map(keep, s.u_trial, s.u)
        r = jax.tree_util.tree_map(keep, s.r_trial, s.r)
        jac = jax.tree_util.tree_map(keep, s.jac_trial, s.jac)
        return s._replace(u=u, r=r, jac=jac, mu=mu, nu=nu, stall=stall, steps=steps, status=status)

    def step(s: LMState, a, tol) -> LMState:
        return propose(decide(s, tol), a)

    state = propose(LMState(
        u=u0,
        r=r0,
        jac=j0,
        u_trial=u0,
        r_trial=r0,
        jac_trial=j0,
        predicted=jnp.zeros((batch,), dtype),
        mu=mu0,
        nu=jnp.full((batch,), 2.0, dtype),
        stall=jnp.zeros((batch,), jnp.int32),
        steps=jnp.zeros((batch,), jnp.int32),
        status=status0.astype(jnp.int32),
    ), args)

    def run(s: LMState, a, tol, size: int, compact: bool) -> LMState:
        """Iterate a batch of ``size`` problems, compacting once when few are left.

        One level of compaction keeps the compile time at twice that of a plain loop.
        """
        small = size // compact_ratio if compact and size >= 2 * compact_ratio else 0

        def cond(s):
            n_active = jnp.sum(s.status == RUNNING)
            return n_active > small

        s = jax.lax.while_loop(cond, lambda s: step(s, a, tol), s)
        if small == 0:
            return s

        def compacted(s):
            running = s.status == RUNNING
            (idx,) = jnp.nonzero(running, size=small, fill_value=0)
            valid = jnp.arange(small) < jnp.sum(running)
            take = lambda x: x[..., idx]  # noqa: E731
            sub = jax.tree_util.tree_map(take, s)
            # Padding slots are copies of problem 0: mark them finished so they do not iterate.
            sub = sub._replace(status=jnp.where(valid, sub.status, Status.MAX_STEPS).astype(jnp.int32))
            sub_args = jax.tree_util.tree_map(lambda x, ax: x if ax is None else take(x), a, args_axes)
            sub = run(sub, sub_args, tol[idx], small, False)
            target = jnp.where(valid, idx, size)  # out-of-range index: dropped by the scatter
            return jax.tree_util.tree_map(lambda full, part: full.at[..., target].set(part, mode="drop"), s, sub)

        return jax.lax.cond(jnp.any(s.status == RUNNING), compacted, lambda s: s, s)

    final = run(state, args, atol, batch, True)
    return LMResult(jnp.stack(final.u), jnp.stack(final.r), final.steps, final.status, final.jac)
