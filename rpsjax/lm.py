"""A batched Levenberg-Marquardt loop for many small square systems at once.

The batch is one ``lax.while_loop`` over arrays with a leading batch axis ``B``: a finished
problem stops changing, and once few problems are left running the loop gathers them into a
smaller batch, so a handful of slow problems do not make every lane pay for their iterations.
Nothing raises inside traced code: each problem ends with a status code.
"""

from __future__ import annotations

import enum
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp


class Status(enum.IntEnum):
    """Per-problem result codes. ``CONVERGED`` (0) is the only success."""

    CONVERGED = 0
    MAX_STEPS = 1  #: the step limit was reached before the residual tolerance
    STATIONARY = 2  #: a local minimum of the residual above tolerance: no solution in this mode
    NONFINITE = 3  #: the input, the start point or the residual there is NaN or inf


MESSAGES = {
    Status.CONVERGED: "converged: every loop equation within tolerance",
    Status.MAX_STEPS: "step limit reached before the residual tolerance",
    Status.STATIONARY: "stationary point with non-zero residual: no solution in this assembly mode",
    Status.NONFINITE: "non-finite input, start point or residual",
}

RUNNING = -1  # internal: still iterating


class LMState(NamedTuple):
    """Loop state; ``B`` problems, ``n`` unknowns, ``m`` equations."""

    u: jax.Array  # (B, n) current unknowns
    r: jax.Array  # (B, m) residual at u
    jac: jax.Array  # (B, m, n) Jacobian at u
    mu: jax.Array  # (B,) damping
    nu: jax.Array  # (B,) damping growth factor after a rejected step
    stall: jax.Array  # (B,) int32, consecutive accepted steps that barely reduced the cost
    steps: jax.Array  # (B,) int32, trial steps taken
    status: jax.Array  # (B,) int32, RUNNING or a Status


class LMResult(NamedTuple):
    u: jax.Array  # (B, n)
    r: jax.Array  # (B, m)
    jac: jax.Array  # (B, m, n)
    steps: jax.Array  # (B,) int32
    status: jax.Array  # (B,) int32


def cholesky_solve(a, b):
    """Solve ``a x = b`` for symmetric positive definite ``a``, ``(B, n, n), (B, n) -> (B, n)``.

    Unrolled over the (small, static) ``n`` so that each operation is one vector op across
    the batch. A matrix that is not positive definite gives NaN (a rejected step upstream).
    """
    n = a.shape[-1]
    col = [[a[:, i, j] for j in range(n)] for i in range(n)]
    low = [[None] * n for _ in range(n)]
    for j in range(n):
        s = col[j][j]
        for k in range(j):
            s = s - low[j][k] * low[j][k]
        d = jnp.sqrt(s)
        low[j][j] = d
        inv = 1.0 / d
        for i in range(j + 1, n):
            s = col[i][j]
            for k in range(j):
                s = s - low[i][k] * low[j][k]
            low[i][j] = s * inv
    y = [None] * n
    for i in range(n):
        s = b[:, i]
        for k in range(i):
            s = s - low[i][k] * y[k]
        y[i] = s / low[i][i]
    x = [None] * n
    for i in reversed(range(n)):
        s = y[i]
        for k in range(i + 1, n):
            s = s - low[k][i] * x[k]
        x[i] = s / low[i][i]
    return jnp.stack(x, -1)


def _all_finite(x, axes):
    return jnp.all(jnp.isfinite(x), axis=axes)


def _gather(tree, axes, idx):
    return jax.tree_util.tree_map(lambda x, a: x if a is None else x[idx], tree, axes)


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
    """Solve ``fun(u_b, args_b) = 0`` for every problem ``b`` of a batch by Levenberg-Marquardt.

    Args:
      fun: residual of one problem, ``(n,), args_b -> (m,)``.
      u0: ``(B, n)`` start points.
      args: pytree of problem data; a leaf with axis 0 in ``args_axes`` is per problem
        (leading axis ``B``), a leaf with ``None`` is shared by the batch.
      args_axes: pytree of 0 / None matching ``args``.
      atol: ``(B,)`` or scalar, tolerance on ``max|fun|``.
      max_steps: trial steps allowed per problem.
      compact_ratio: once at most ``B / compact_ratio`` problems are still running, the loop
        gathers them into a batch that much smaller and finishes them there.

    Returns an LMResult; ``status`` holds Status codes.
    """
    batch = u0.shape[0]
    dtype = u0.dtype
    eps = jnp.finfo(dtype).eps
    atol = jnp.broadcast_to(jnp.asarray(atol, dtype), (batch,))

    def fun_and_jac(u, a):
        def f2(v):
            r = fun(v, a)
            return r, r

        jac, r = jax.jacfwd(f2, has_aux=True)(u)
        return r, jac

    batched = jax.vmap(fun_and_jac, in_axes=(0, args_axes))

    r0, j0 = batched(u0, args)
    finite0 = _all_finite(u0, 1) & _all_finite(r0, 1) & _all_finite(j0, (1, 2))
    conv0 = jnp.max(jnp.abs(r0), -1) <= atol
    status0 = jnp.where(~finite0, Status.NONFINITE, jnp.where(conv0, Status.CONVERGED, RUNNING))
    diag0 = jnp.sum(j0 * j0, axis=1)  # (B, n): diagonal of J^T J
    mu0 = 1e-6 * jnp.max(jnp.where(finite0[:, None], diag0, 1.0), -1)
    state = LMState(
        u=u0,
        r=r0,
        jac=j0,
        mu=mu0,
        nu=jnp.full((batch,), 2.0, dtype),
        stall=jnp.zeros((batch,), jnp.int32),
        steps=jnp.zeros((batch,), jnp.int32),
        status=status0.astype(jnp.int32),
    )

    def step(s: LMState, a, tol) -> LMState:
        active = s.status == RUNNING
        # J^T r and J^T J written elementwise: for 9x9 blocks this beats a batched dot on CPU.
        g = jnp.sum(s.jac * s.r[:, :, None], 1)
        h = jnp.sum(s.jac[:, :, :, None] * s.jac[:, :, None, :], 1)
        n = h.shape[-1]
        h_damped = h + s.mu[:, None, None] * jnp.eye(n, dtype=dtype)
        du = cholesky_solve(h_damped, -g)
        u_trial = s.u + du
        r_trial, j_trial = batched(u_trial, a)
        cost = 0.5 * jnp.sum(s.r * s.r, -1)
        cost_trial = 0.5 * jnp.sum(r_trial * r_trial, -1)
        predicted = 0.5 * jnp.sum(du * (s.mu[:, None] * du - g), -1)
        finite = _all_finite(u_trial, 1) & _all_finite(r_trial, 1) & _all_finite(j_trial, (1, 2))
        accept = active & finite & (cost_trial < cost)
        rho = jnp.where(accept, (cost - cost_trial) / jnp.where(predicted > 0, predicted, 1.0), 0.0)
        mu_accept = s.mu * jnp.maximum(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
        mu = jnp.where(accept, mu_accept, jnp.where(active, s.mu * s.nu, s.mu))
        nu = jnp.where(accept, 2.0, jnp.where(active, 2.0 * s.nu, s.nu))
        u = jnp.where(accept[:, None], u_trial, s.u)
        r = jnp.where(accept[:, None], r_trial, s.r)
        jac = jnp.where(accept[:, None, None], j_trial, s.jac)
        steps = s.steps + active.astype(jnp.int32)

        # Termination, tested on the state after the step.
        converged = accept & (jnp.max(jnp.abs(r_trial), -1) <= tol)
        # A stationary point: accepted steps keep reducing the cost by a vanishing fraction
        # while it stays above tolerance, or no step can reduce it at all (damping exhausted).
        tiny_gain = accept & (cost - cost_trial <= 1e-6 * cost)
        stall = jnp.where(tiny_gain, s.stall + 1, jnp.where(accept, 0, s.stall))
        unpromising = (stall >= 4) | (mu > 1e16 * (1.0 + jnp.max(jnp.abs(jnp.diagonal(h, 0, 1, 2)), -1)))
        status = jnp.where(
            active,
            jnp.where(
                converged,
                Status.CONVERGED,
                jnp.where(unpromising, Status.STATIONARY, jnp.where(steps >= max_steps, Status.MAX_STEPS, RUNNING)),
            ),
            s.status,
        ).astype(jnp.int32)
        return LMState(u, r, jac, mu, nu, stall.astype(jnp.int32), steps, status)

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
            sub = jax.tree_util.tree_map(lambda x: x[idx], s)
            # Padding slots are copies of problem 0: mark them finished so they do not iterate.
            sub = sub._replace(status=jnp.where(valid, sub.status, Status.MAX_STEPS).astype(jnp.int32))
            sub = run(sub, _gather(a, args_axes, idx), tol[idx], small, False)
            target = jnp.where(valid, idx, size)  # out-of-range index: dropped by the scatter
            return jax.tree_util.tree_map(lambda full, part: full.at[target].set(part, mode="drop"), s, sub)

        return jax.lax.cond(jnp.any(s.status == RUNNING), compacted, lambda s: s, s)

    final = run(state, args, atol, batch, True)
    return LMResult(final.u, final.r, final.jac, final.steps, final.status)
