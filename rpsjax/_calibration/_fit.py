"""Levenberg's method over a batch of calibrations in one compiled program (lanes refilled as
calibrations finish), with the damping and acceptance policy of :mod:`rpsjax._lm`."""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, PartitionSpec

from .._geometry import Geometry
from .._lm import RUNNING, Status, accepted, damping_update, gain_ratio, initial_damping
from .._programs import Kept, jit
from .._solve import Solution, fds_start_pose
from ._model import readings, readings_jacobian, row_geometry

_PROBE = 0.1  # finite-difference step (fraction of the LM step) for the geodesic acceleration


class FitData(NamedTuple):
    """What a fit of ``C`` calibrations holds fixed (``N`` configurations, ``m`` components, ``P`` parameters)."""

    q: jax.Array  # (C, N, 3) encoder readings (m)
    measured: jax.Array  # (C, N, 6) or (C, N, K, 3) readings
    nominal: Geometry
    reachable: jax.Array  # (C, N) bool: the rows used
    sw: jax.Array  # (C, N, m) row weights: 1 / sigma times the root of the robust weight
    scale: jax.Array  # (P,) column scaling (1 for lengths, L for angles)
    free: jax.Array  # (C, P) 1.0 for a fitted parameter, 0.0 for a held one
    null: jax.Array  # (C, P, P) projector on the undetermined directions of the free columns
    prior_mean: jax.Array  # (C, P) the prior's mean (natural units)
    prior_w: jax.Array  # (C, P) 1 / the prior's standard deviation (0: no prior on the parameter)


class FitState(NamedTuple):
    """The Levenberg loop's state over ``C`` calibrations."""

    params: jax.Array  # (C, P) parameters
    r: jax.Array  # (C, N, m) residuals at params (natural units)
    jw: jax.Array  # (C, N m, P) their Jacobian weighted by rows, scaled by columns, free columns only
    sol: Solution  # (C, N) the FDS at params
    cost: jax.Array  # (C,) half the weighted sum of squares (inf before the first evaluation)
    mu: jax.Array  # (C,) damping
    nu: jax.Array  # (C,) damping growth after a rejected step
    steps: jax.Array  # (C,) int32, trial steps taken (-1 before the first trip, which evaluates params)
    status: jax.Array  # (C,) int32, RUNNING or a Status


def _weighted(r, jac, d: FitData):
    """Residuals ``(C, M)`` and Jacobian ``(C, M, P)`` weighted by rows, scaled by columns, free columns only."""
    c = r.shape[0]
    use = d.reachable[..., None]
    rr = jnp.where(use, r * d.sw, 0.0).reshape(c, -1)
    if jac is None:
        return rr, None
    jw = jnp.where(use[..., None], jac * d.sw[..., None] * d.scale, 0.0).reshape(c, rr.shape[1], -1)
    return rr, jw * d.free[:, None, :]


def _prior(params, d: FitData):
    """The prior's residuals ``(params - mean) / std (C, P)`` and their Jacobian's diagonal in
    scaled units, free columns only ``(C, P)``: the rows a maximum a posteriori fit adds."""
    return (params - d.prior_mean) * d.prior_w, d.prior_w * d.scale * d.free


def _reaches(ok, d: FitData):
    """``(C,)`` every used configuration assembled."""
    return jnp.all(ok | ~d.reachable, -1)


def _damped_solver(mu, d: FitData, jw, pj):
    """``(rhs (C, M), g (C, P)) -> -(J^T J + D^2 + mu I)^-1 (J^T rhs + g) (C, P)`` without the
    undetermined directions (``D = diag(pj)``: the prior's rows)."""
    p = jw.shape[-1]
    eye = jnp.eye(p, dtype=jw.dtype)
    a = jnp.einsum("cmp,cmq->cpq", jw, jw) + (pj * pj + mu[:, None] + 1.0 - d.free)[:, :, None] * eye
    chol = jnp.linalg.cholesky(a)

    def solve(rhs, g=0.0):
        grad = jnp.einsum("cmp,cm->cp", jw, rhs) + g
        dz = -jax.scipy.linalg.cho_solve((chol, True), grad[..., None])[..., 0]
        return dz - jnp.einsum("cpq,cq->cp", d.null, dz)

    return solve


def _trial(s: FitState, d: FitData, rr, jw, evaluate_at):
    """The Levenberg step with geodesic acceleration (Transtrum & Sethna 2012), evaluated.

    The second directional derivative along the velocity ``v``, by a finite difference of the
    residual at ``params + _PROBE v``, bends the step along the curved valleys that weakly
    identified combinations make; it is kept where it is small against ``v``. The probe and the
    trial are the two trips of one loop, so that the program holds one FDS. Returns the step
    ``(C, P)`` (scaled units), the residuals and the FDS at the trial, and the decrease the
    linear model predicts for the velocity ``(C,)``.
    """
    pr, pj = _prior(s.params, d)
    solve = _damped_solver(s.mu, d, jw, pj)
    v = solve(rr, jnp.where((s.steps < 0)[:, None], 0.0, pj * pr))  # the first trip evaluates params as it is
    jv, pv = jnp.einsum("cmp,cp->cm", jw, v), pj * v
    norm = lambda x: jnp.sqrt(jnp.sum(x * x, -1))  # noqa: E731

    def evaluation(i, carry):  # i = 0: the probe params + _PROBE v; 1: the trial, bent by the probe
        r_h, sol_h, _ = carry
        acc = solve((2 / _PROBE) * ((_weighted(r_h, None, d)[0] - rr) / _PROBE - jv))
        bend = (i == 1) & _reaches(sol_h.converged, d) & (2 * norm(acc) <= 0.75 * norm(v))
        dz = jnp.where(i == 0, _PROBE * v, jnp.where(bend[:, None], v + 0.5 * acc, v))
        at = s.params + dz * d.scale
        # The probe, a tenth of the step away, starts from the solution at params (fewer FDS
        # steps, the same assembly mode); the trial from the FDS's own start pose.
        warm = (i == 0) & s.sol.converged
        start = jnp.where(warm[..., None], s.sol.pose, fds_start_pose(d.q, row_geometry(at, d.nominal)))
        return evaluate_at(at, start) + (dz,)

    # A calibration's first trip has v = 0: when no lane has taken a step yet (the model
    # evaluated at given parameters, max_steps = 0), the probe is left out.
    probe = jnp.where(jnp.any((s.steps >= 0) & (s.status == RUNNING)), 0, 1)
    r_t, sol_t, dz = jax.lax.fori_loop(probe, 2, evaluation, (s.r, s.sol, jnp.zeros_like(s.params)))
    predicted = -(jnp.sum(jv * rr, -1) + jnp.sum(pv * pr, -1) + 0.5 * (jnp.sum(jv * jv, -1) + jnp.sum(pv * pv, -1)))
    return dz, r_t, sol_t, predicted


def _trip(s: FitState, d: FitData, measurement, targets, max_steps):
    """One iteration for every running calibration: step, evaluate, accept or reject, decide."""
    first = s.steps < 0
    active = s.status == RUNNING
    rr, jw = _weighted(s.r, None, d)[0], s.jw
    # The trial from the FDS's own start, not the last solution: a long step would carry a warm
    # start into another assembly mode (the probe, a tenth of the step, starts from it).
    model = lambda params, start: readings(params, d.q, d.measured, d.nominal, measurement, targets, start)  # noqa: E731
    dz, r_t, sol_t, predicted = _trial(s, d, rr, jw, model)
    trial = s.params + dz * d.scale
    j_t = readings_jacobian(trial, d.q, d.measured, d.nominal, measurement, targets, sol_t)
    rr_t, jw_t = _weighted(r_t, j_t, d)
    pr_t, pj = _prior(trial, d)
    cost_t = 0.5 * (jnp.sum(rr_t * rr_t, -1) + jnp.sum(pr_t * pr_t, -1))
    reach_ok = _reaches(sol_t.converged, d) & jnp.isfinite(cost_t)
    rho = gain_ratio(s.cost, cost_t, predicted)
    # The first trip takes params as it is (its unassembled rows are zero, as evaluate gives them).
    accept = (first & active & jnp.isfinite(cost_t)) | (~first & accepted(active, reach_ok, s.cost, cost_t))
    # Converged: the residual is orthogonal to the Jacobian's columns (MINPACK's gtol, for a
    # well-modelled step), or a step changed the parameters or the cost only at rounding level.
    tiny = jnp.max(jnp.abs(dz), -1) <= 1e-12 * (1.0 + jnp.max(jnp.abs(s.params / d.scale), -1))
    tiny_gain = (s.cost - cost_t) <= 1e-15 * s.cost
    diag = jnp.sum(jw_t * jw_t, 1) + pj * pj  # (C, P) the diagonal of J^T J with the prior's rows
    col = jnp.sqrt(diag) * jnp.sqrt(2 * cost_t)[:, None]
    grad = jnp.einsum("cmp,cm->cp", jw_t, rr_t) + pj * pr_t
    cosine = jnp.max(jnp.abs(grad) / jnp.where(col > 0, col, jnp.inf), -1)
    conv = ~first & (
        (accept & (tiny | tiny_gain))
        | (accept & (rho > 0.25) & (cosine <= 1e-10))
        | (~accept & reach_ok & (tiny | (predicted <= 1e-16 * s.cost)))
    )
    mu, nu = damping_update(s.mu, s.nu, active & ~first, accept & ~first, rho)
    mu = jnp.where(first, initial_damping(jnp.max(diag, -1)), mu)
    steps = s.steps + active.astype(jnp.int32)
    cost = jnp.where(accept, cost_t, s.cost)
    later = jnp.where(~jnp.isfinite(cost), Status.NONFINITE, jnp.where(steps >= max_steps, Status.MAX_STEPS, RUNNING))
    status = jnp.where(active, jnp.where(conv, Status.CONVERGED, later), s.status).astype(jnp.int32)
    keep = lambda new, old: jnp.where(accept.reshape((-1,) + (1,) * (new.ndim - 1)), new, old)  # noqa: E731
    return FitState(
        keep(trial, s.params),
        keep(r_t, s.r),
        keep(jw_t, s.jw),
        jax.tree_util.tree_map(keep, sol_t, s.sol),
        cost,
        mu,
        nu,
        steps,
        status,
    )


def _fresh(params, d: FitData) -> FitState:
    """The state of calibrations about to start: their first trip evaluates ``params (S, P)``."""
    c, n = d.q.shape[:2]
    dtype = params.dtype
    zf, zi = jnp.zeros((c, n), dtype), jnp.zeros((c, n), jnp.int32)
    sol = Solution(jnp.zeros((c, n, 6), dtype), d.q, jnp.zeros((c, n, 3), dtype), zi, zi.astype(bool), zf, zi, zf)
    r = jnp.zeros(d.sw.shape, dtype)
    return FitState(
        params,
        r,
        jnp.zeros((c, r[0].size, params.shape[-1]), dtype),
        sol,
        jnp.full((c,), jnp.inf, dtype),
        jnp.ones((c,), dtype),
        jnp.full((c,), 2.0, dtype),
        jnp.full((c,), -1, jnp.int32),
        jnp.full((c,), RUNNING, jnp.int32),
    )


def _per_calibration(d: FitData):
    """``d`` with its shared leaves (the nominal geometry, the column scaling) replaced by None."""
    return d._replace(nominal=None, scale=None)  # type: ignore[arg-type]  # (a tree of vmap axes)


def _refill(lanes: FitState, ids, queue, params0, d: FitData, out: FitState):
    """Hand each lane whose calibration has finished to the next one waiting; write the finished
    ones into ``out``. ``ids (S,)`` are the lanes' calibrations (``C``: none), ``queue`` the next."""
    c = params0.shape[0]
    done = lanes.status != RUNNING
    out = jax.tree_util.tree_map(lambda o, x: o.at[jnp.where(done, ids, c)].set(x, mode="drop"), out, lanes)
    new = queue + jnp.cumsum(done, dtype=jnp.int32) - 1  # the finished lanes take the next calibrations in order
    ids = jnp.where(done, jnp.where(new < c, new, c), ids).astype(jnp.int32)
    take = jnp.minimum(ids, c - 1)
    sub = _per_calibration(d)
    d_lanes = jax.tree_util.tree_map(lambda x: x[take], sub)._replace(nominal=d.nominal, scale=d.scale)
    fresh = _fresh(params0[take], d_lanes)
    fresh = fresh._replace(status=jnp.where(ids < c, fresh.status, Status.MAX_STEPS).astype(jnp.int32))
    lanes = jax.tree_util.tree_map(lambda f, x: jnp.where(done.reshape((-1,) + (1,) * (x.ndim - 1)), f, x), fresh, lanes)
    return lanes, ids, queue + jnp.sum(done, dtype=jnp.int32), d_lanes, out


def _fit(params, d: FitData, max_steps, measurement, targets, lanes: int = 64):
    """Levenberg's method for every calibration of a batch, from parameters ``params (C, P)``.

    The calibrations run in ``lanes`` slots (at most ``C``): a slot whose calibration has
    finished takes the next one waiting, so that slow calibrations do not hold the others'
    slots and the program holds one copy of the loop. The first trip of a calibration evaluates
    its start, so that ``max_steps = 0`` returns the model at ``params`` (one compiled program for
    both). Returns the final :class:`FitState` of every calibration.
    """
    c = params.shape[0]
    s = min(lanes, c)
    out = _fresh(params, d)
    ids = jnp.full((s,), c, jnp.int32)
    start = jax.tree_util.tree_map(lambda x: x[:s], out)._replace(status=jnp.full((s,), Status.MAX_STEPS, jnp.int32))

    def body(carry):
        lanes_, ids, queue, out = carry
        lanes_, ids, queue, d_lanes, out = _refill(lanes_, ids, queue, params, d, out)
        return _trip(lanes_, d_lanes, measurement, targets, max_steps), ids, queue, out

    def more(carry):
        lanes_, _, queue, _ = carry
        return jnp.any(lanes_.status == RUNNING) | (queue < c)

    lanes_, ids, _, out = jax.lax.while_loop(more, body, (start, ids, jnp.int32(0), out))
    return jax.tree_util.tree_map(lambda o, x: o.at[ids].set(x, mode="drop"), out, lanes_)


fit = Kept(_fit, static_argnames=("measurement", "targets", "lanes"))


@functools.lru_cache(maxsize=8)
def _sharded(devices: tuple, measurement, targets, lanes: int):
    """:func:`fit` split over a 1-D mesh of ``devices``: each device runs the loop on its share."""
    mesh = Mesh(np.array(devices), ("calibrations",))
    shard, rep = PartitionSpec("calibrations"), PartitionSpec()
    d_spec = FitData._make([shard] * len(FitData._fields))._replace(nominal=rep, scale=rep)  # type: ignore[arg-type]  # (of specs)
    body = functools.partial(_fit, measurement=measurement, targets=targets, lanes=lanes)
    return jit(
        jax.shard_map(
            lambda params, d, steps: body(params, d, steps),
            mesh=mesh,
            in_specs=(shard, d_spec, rep),
            out_specs=shard,
            check_vma=False,
        )
    )


def fit_on(devices, params, d: FitData, max_steps, measurement, targets, lanes: int = 64) -> FitState:
    """:func:`fit` with the calibrations split over ``devices`` (a sequence of this process's
    devices; one device: :func:`fit` itself). ``C`` is padded to a multiple of their number with
    copies of the first calibration, which are dropped from the result."""
    devices = tuple(devices)
    if len(devices) <= 1:
        return fit(params, d, max_steps, measurement, targets, lanes)
    c, k = params.shape[0], len(devices)
    pad = -c % k
    grow = lambda x: jnp.concatenate([x, jnp.broadcast_to(x[:1], (pad,) + x.shape[1:])]) if pad else x  # noqa: E731
    d = jax.tree_util.tree_map(grow, _per_calibration(d))._replace(nominal=d.nominal, scale=d.scale)
    run = _sharded(devices, measurement, targets, min(lanes, (c + pad) // k))
    out = run(grow(params), d, jnp.asarray(max_steps, jnp.int32))
    return jax.tree_util.tree_map(lambda x: x[:c], out)
