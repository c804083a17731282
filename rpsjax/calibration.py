"""Calibration: identify a real manipulator's errors and measurement frames from measurements.

The parameters are the paper's Table 1: the 22 per-branch error parameters
(:data:`rpsjax.PARAMETER_NAMES`, absolute values), then the 12 frame parameters
(:data:`rpsjax.frames.FRAME_NAMES`), then for point measurements the targets' coordinates in
{O'} (``target1_x, ...``). Lengths in metres, angles in radians.

Formulation: the FDS inside the residual. For encoder readings ``q_n`` the model predicts the
instrument's reading ``h(fds(q_n, g), frames)``; the Jacobian with respect to the 22 geometry
parameters is the implicit derivative of the FDS (:func:`rpsjax.sensitivity`, one 3x3 inverse
per configuration), the frames' and targets' columns are differentiated directly. Each
calibration is then a dense least-squares problem in at most ``34 + 3K`` unknowns, solved by
Levenberg's method batched over calibrations (one FDS solve of all configurations of all
calibrations per iteration).

Units for comparing parameters: an angle is scaled by a length ``L`` (the largest base radius,
1 m for the paper's manipulator), so that 1 rad counts as ``L`` metres, in the columns of the
identification Jacobian and (without ``sigma``) in the rows of angle measurements.
"""

from __future__ import annotations

import functools
import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import kinematics as kin
from . import vec
from .frames import FRAME_NAMES, Frames, matrix_pose, measure, measure_points, pose_matrix
from .geometry import FIELDS, LENGTH_FIELDS, Geometry
from .lm import Status
from .solve import fds
from .tolerance import NAMES as ERROR_NAMES
from .tolerance import parameters, sensitivity, with_parameters

MEASUREMENTS = ("pose", "points")
LOSSES = ("linear", "huber", "cauchy")
#: Singular values of the scaled identification Jacobian below this fraction of the largest
#: count as zero (the structural null directions sit at 1e-13 and below, see the README).
RANK_RTOL = 1e-8
#: A measurement is flagged an outlier when a component exceeds this many standard deviations.
OUTLIER_SIGMAS = 4.0  # (3 would flag about 1 in 370 Gaussian components)
_HUBER_C, _CAUCHY_C = 1.345, 2.385
_PROBE = 0.1  # finite-difference step (fraction of the LM step) for the geodesic acceleration


def parameter_names(measurement: str = "pose", targets: int = 0) -> tuple:
    """The calibration parameters' names: 22 errors, 12 frame parameters, then ``3 targets`` coordinates."""
    _check_measurement(measurement)
    extra = tuple(f"target{k + 1}_{c}" for k in range(targets) for c in "xyz") if measurement == "points" else ()
    return tuple(ERROR_NAMES) + FRAME_NAMES + extra


def _is_angle(name: str) -> bool:
    head, tail = name.rsplit("_", 1)
    return head not in LENGTH_FIELDS if head in FIELDS else tail in ("psi", "theta", "phi")


def length_scale(geometry: Geometry) -> float:
    """``L`` (m per rad) that makes angle parameters comparable with lengths: the largest base radius."""
    return float(np.max(np.abs(np.asarray(geometry.r_b))))


def parameter_scale(names, length: float) -> np.ndarray:
    """``(P,)`` column scaling: 1 for a length, ``length`` for an angle."""
    return np.array([length if _is_angle(n) else 1.0 for n in names])


def pack(geometry: Geometry, frames: Frames, targets=None):
    """The parameter vector ``(..., P)`` of a geometry, frames and (for points) targets ``(..., K, 3)``."""
    parts = [parameters(geometry), jnp.asarray(frames.base), jnp.asarray(frames.platform)]
    if targets is not None:
        t = jnp.asarray(targets)
        parts.append(t.reshape(t.shape[:-2] + (-1,)))
    shape = jnp.broadcast_shapes(*(p.shape[:-1] for p in parts))
    return jnp.concatenate([jnp.broadcast_to(p, shape + p.shape[-1:]) for p in parts], -1)


def unpack(theta, nominal: Geometry, targets: int = 0):
    """``(geometry, frames, targets or None)`` from parameter vectors ``(..., P)``."""
    n = len(ERROR_NAMES)
    g = with_parameters(nominal, theta[..., :n])
    fr = Frames(theta[..., n:n + 6], theta[..., n + 6:n + 12])
    t = theta[..., n + 12:].reshape(theta.shape[:-1] + (targets, 3)) if targets else None
    return g, fr, t


def _check_measurement(measurement):
    if measurement not in MEASUREMENTS:
        raise ValueError(f"measurement must be one of {MEASUREMENTS}, got {measurement!r}")


# ---------------------------------------------------------------------------- the model


def _rot(a):
    """Rows of ``T`` (entries are arrays) and the translation, of poses ``(..., 6)``."""
    return kin.rotation_entries(a[..., 3], a[..., 4], a[..., 5]), (a[..., 0], a[..., 1], a[..., 2])


def _mm(a, b):
    return tuple(tuple(sum(a[i][k] * b[k][j] for k in range(3)) for j in range(3)) for i in range(3))


def pose_residual(pose, base, platform, measured):
    """Pose readings' residual ``(..., 6)``: the position difference (m), and the orientation error
    as a rotation vector in {W} (rad), the vee of the skew part of ``R_pred R_meas^T``: well
    defined at every orientation, also where the reported angles have a gimbal lock.
    Written per component, so that each operation is one elementwise loop over the batch.
    """
    (rb, tb), (rt, tt), (rp, tp), (rm, tm) = (_rot(x) for x in (base, pose, platform, measured))
    rot = _mm(_mm(rb, rt), rp)
    pos = vec.add(tb, vec.mv(rb, vec.add(tt, vec.mv(rt, tp))))
    e = tuple(tuple(sum(rot[i][k] * rm[j][k] for k in range(3)) for j in range(3)) for i in range(3))
    rv = (0.5 * (e[2][1] - e[1][2]), 0.5 * (e[0][2] - e[2][0]), 0.5 * (e[1][0] - e[0][1]))
    return jnp.stack(jnp.broadcast_arrays(*(p - m for p, m in zip(pos, tm)), *rv), -1)


def points_residual(pose, base, targets, measured):
    """Point readings' residual ``(..., K * 3)`` (m) for targets ``(..., K * 3)`` in {O'}."""
    pred = measure_points(pose, Frames(base, jnp.zeros_like(base)), targets.reshape(targets.shape[:-1] + (-1, 3)))
    return (pred - measured).reshape(pred.shape[:-2] + (-1,))


def _jacobians(fn, args):
    """``fn``'s Jacobian with respect to each argument's trailing axis, ``(..., m, n_arg)`` each.

    Forward mode with the directions as one vmapped axis, each a one-hot tangent over the batch:
    the per-problem derivatives stay elementwise loops (``jacfwd`` under ``vmap`` would make
    tiny batched matrix products).
    """
    out = []
    for a, x in enumerate(args):
        n = x.shape[-1]
        eye = jnp.broadcast_to(jnp.eye(n, dtype=x.dtype).reshape((n,) + (1,) * (x.ndim - 1) + (n,)), (n,) + x.shape)

        def one(t, a=a):
            return jax.jvp(fn, args, tuple(t if b == a else jnp.zeros_like(y) for b, y in enumerate(args)))[1]

        out.append(jnp.moveaxis(jax.vmap(one)(eye), 0, -1))
    return out


@functools.partial(jax.jit, static_argnames=("measurement", "targets", "jacobian"))
def evaluate(theta, q, measured, nominal, measurement, targets, jacobian=True):
    """The calibration model at parameters ``theta (C, P)`` (:func:`pack`) and encoder readings
    ``q (C, N, 3)``: residuals (prediction minus ``measured``) ``(C, N, m)``, their Jacobian
    ``(C, N, m, P)`` in natural units (None without ``jacobian``) and reachability ``(C, N)``;
    unreachable rows are zero. ``targets``: the number of targets (0 for poses).
    """
    g, fr, tg = unpack(theta, nominal, targets)
    g = jax.tree_util.tree_map(lambda a: a[:, None, :], g)
    if jacobian:
        sens = sensitivity("fds", q, g, joints=False)
        sol = sens.solution
    else:
        sol = fds(q, g)
    pose, ok = sol.pose, sol.converged
    safe_pose = jnp.where(ok[..., None], pose, 0.0)
    base, plat = fr.base[:, None, :], fr.platform[:, None, :]  # one per calibration, over N
    if measurement == "pose":
        fn = lambda p, b, pl: pose_residual(p, b, pl, measured)  # noqa: E731
        args = (safe_pose, base, plat)
    else:
        fn = lambda p, b, t: points_residual(p, b, t, measured)  # noqa: E731
        args = (safe_pose, base, tg.reshape(tg.shape[0], 1, -1))
    r = jnp.where(ok[..., None], fn(*args), 0.0)
    if not jacobian:
        return r, None, ok
    jp, j1, j2 = (jnp.broadcast_to(x, r.shape + x.shape[-1:]) for x in _jacobians(fn, args))
    dpose = jnp.where(ok[..., None, None], sens.pose, 0.0)  # (C, N, 6, 22)
    jgeom = sum(jp[..., k, None] * dpose[..., None, k, :] for k in range(6))  # elementwise: no tiny batched dots
    cols = [jgeom, j1, j2] if measurement == "pose" else [jgeom, j1, jnp.zeros(r.shape + (6,), r.dtype), j2]
    jac = jnp.concatenate(cols, -1)
    return r, jnp.where(ok[..., None, None], jac, 0.0), ok


def row_weights(measurement, sigma, length, targets):
    """The rows' weights as :func:`calibrate` uses them: ``(m,)`` 1 / standard deviation of each residual component of one configuration."""
    if measurement == "pose":
        if sigma is None:
            pos, ang = 1.0, 1.0 / length
        else:
            s = np.broadcast_to(np.asarray(sigma, float), (2,))
            pos, ang = s
        return np.array([1 / pos] * 3 + [1 / ang] * 3)
    s = 1.0 if sigma is None else float(np.asarray(sigma).reshape(-1)[0])
    return np.full(3 * targets, 1.0 / s)


# ---------------------------------------------------------------------------- identifiability


class Identifiability(NamedTuple):
    """Which parameters a set of measurements determines.

    Attributes:
      names: the ``P`` parameter names.
      singular_values: ``(P,)`` of the scaled identification Jacobian, largest first.
      rank: numerical rank: singular values above ``threshold * singular_values[0]``.
      threshold: the relative rank threshold (:data:`RANK_RTOL`).
      scale: ``(P,)`` column scaling (1 for lengths, ``length`` m/rad for angles).
      length: ``L``, m per rad.
      null_vectors: ``(P - rank, P)`` unit null directions, in scaled units, each led by one
        parameter outside ``identifiable`` (zero at the others outside it); not orthogonal.
      null_directions: each null direction as ``[(name, coefficient), ...]``, largest first
        (coefficients above 1 % of the largest).
      identifiable: the suggested identifiable subset (QR with column pivoting), ``rank`` names.
      indices: observability indices of the subset's Jacobian: ``product`` (product of its singular
        values to the 1/rank power), ``condition``, ``min_singular``, ``noise_amplification``
        (sigma_min^2 / sigma_max).
    """

    names: tuple
    singular_values: np.ndarray
    rank: int
    threshold: float
    scale: np.ndarray
    length: float
    null_vectors: np.ndarray
    null_directions: list
    identifiable: tuple
    indices: dict


def pivoted_qr_order(a) -> np.ndarray:
    """Column order of a Householder QR with column pivoting (largest remaining norm first)."""
    a = np.array(a, float)
    m, n = a.shape
    order = np.arange(n)
    for k in range(min(m, n)):
        norms = np.sum(a[k:, k:] ** 2, axis=0)
        j = k + int(np.argmax(norms))
        a[:, [k, j]], order[[k, j]] = a[:, [j, k]], order[[j, k]]
        x = a[k:, k]
        alpha = -np.copysign(np.linalg.norm(x), x[0] if x[0] != 0 else 1.0)
        v = x.copy()
        v[0] -= alpha
        vn = np.linalg.norm(v)
        if vn == 0:
            continue
        v /= vn
        a[k:, k:] -= 2.0 * np.outer(v, v @ a[k:, k:])
    return order


def observability_indices(s) -> dict:
    """Indices of singular values ``s`` (all non-zero): product^(1/n), condition, min, noise amplification."""
    s = np.sort(np.asarray(s, float))[::-1]
    return {
        "product": float(np.exp(np.mean(np.log(s)))),
        "condition": float(s[0] / s[-1]),
        "min_singular": float(s[-1]),
        "noise_amplification": float(s[-1] ** 2 / s[0]),
    }


def _analyse(jac, names, scale, length, free=None) -> Identifiability:
    """Identifiability of a scaled Jacobian ``(M, P)`` (rows weighted, columns already scaled)."""
    names = tuple(names)
    cols = np.arange(len(names)) if free is None else np.flatnonzero(free)
    j = np.asarray(jac)[:, cols]
    _, s, vt = np.linalg.svd(j, full_matrices=True)
    s_full = np.zeros(len(cols))
    s_full[:len(s)] = s
    rank = int(np.sum(s_full > RANK_RTOL * s_full[0])) if s_full[0] > 0 else 0
    null = vt[rank:]
    sub_names = [names[c] for c in cols]
    order = pivoted_qr_order(j)[:rank]
    subset = tuple(sub_names[k] for k in sorted(order))
    # Each null direction led by one parameter outside the subset (1 there, 0 at the others
    # outside it): "moving this parameter is compensated by these", then normalised.
    out = [k for k in range(len(cols)) if k not in set(order)]
    if len(out) == len(null) and len(null):
        null = np.linalg.solve(null[:, out], null)
        null = null / np.linalg.norm(null, axis=1, keepdims=True)
    null_dirs = []
    for v in null:
        big = np.max(np.abs(v))
        null_dirs.append([(sub_names[k], float(v[k])) for k in np.argsort(-np.abs(v)) if abs(v[k]) > 0.01 * big])
    s_sub = np.linalg.svd(j[:, sorted(order)], compute_uv=False) if rank else np.array([np.nan])
    return Identifiability(sub_names if free is not None else names, s_full, rank, RANK_RTOL,
                           np.asarray(scale)[cols], length, null, null_dirs, subset, observability_indices(s_sub))


def _scaled_jacobian(q, geometry, frames, measurement, targets):
    """The weighted, column-scaled identification Jacobian ``(M, P)`` at ``q (N, 3)``, and the scaling."""
    k = 0 if targets is None else int(np.shape(targets)[0])
    names = parameter_names(measurement, k)
    length = length_scale(geometry)
    scale = parameter_scale(names, length)
    theta = pack(geometry, frames, targets if measurement == "points" else None)[None]
    q = jnp.asarray(q, float)[None]
    # At the model's own readings (zero residual), where the orientation rows are the angular velocity.
    pose = fds(q, geometry).pose
    own = measure(pose, frames) if measurement == "pose" else measure_points(pose, frames, targets)
    _, jac, ok = evaluate(theta, q, jnp.where(jnp.isfinite(own), own, 0.0), geometry, measurement, k)
    w = row_weights(measurement, None, length, k)
    jac = np.asarray(jac[0]) * w[:, None] * scale
    return jac.reshape(-1, len(names)), names, scale, length, np.asarray(ok[0])


def identifiability(q, geometry: Geometry, frames: Frames | None = None, *, measurement: str = "pose",
                    targets=None, free=None) -> Identifiability:
    """Identifiability of the calibration parameters from measurements at configurations ``q (N, 3)``.

    Args:
      q: ``(N, 3)`` leg variables of the planned (or measured) configurations (m).
      geometry: the manipulator (nominal, or a current estimate).
      frames: the measurement frames (default: identity).
      measurement: ``"pose"`` (6-DOF readings) or ``"points"`` (targets' positions).
      targets: ``(K, 3)`` targets in {O'} (m), for point measurements.
      free: optional parameter names to analyse (default: all).

    The Jacobian's rows are weighted as in :func:`calibrate` without ``sigma`` (angles times
    ``L``) and its columns scaled by :func:`parameter_scale`; ranks use :data:`RANK_RTOL`.
    """
    _check_measurement(measurement)
    targets = _check_targets(measurement, targets)
    frames = Frames.identity() if frames is None else frames
    jac, names, scale, length, ok = _scaled_jacobian(q, geometry, frames, measurement, targets)
    if not np.all(ok):
        raise ValueError(f"configuration(s) {_rows(~ok)} (0-based) have no FDS solution for this geometry")
    mask = None if free is None else _free_mask(free, names)
    return _analyse(jac, names, scale, length, mask)


def _check_targets(measurement, targets):
    if measurement == "pose":
        return None
    if targets is None:
        raise ValueError("point measurements need targets: their (K, 3) positions in {O'} (m), a starting guess")
    t = np.asarray(targets, float)
    if t.ndim != 2 or t.shape[1] != 3 or len(t) < 1 or not np.all(np.isfinite(t)):
        raise ValueError(f"targets must be a finite (K, 3) array (m), got shape {t.shape}")
    return t


def _free_mask(free, names):
    unknown = [n for n in free if n not in names]
    if unknown:
        raise ValueError(f"unknown parameter name(s) {unknown}; expected names from {list(names)}")
    return np.array([n in set(free) for n in names])


def _rows(mask, limit=8):
    idx = np.flatnonzero(np.asarray(mask).reshape(-1))
    text = ", ".join(str(i) for i in idx[:limit])
    return text + (f" and {len(idx) - limit} more" if len(idx) > limit else "")


# ---------------------------------------------------------------------------- frames from the data


def _log_rotation(r):
    """Rotation vectors ``(..., 3)`` of rotations ``(..., 3, 3)``."""
    c = np.clip((np.trace(r, axis1=-2, axis2=-1) - 1) / 2, -1.0, 1.0)
    angle = np.arccos(c)
    w = np.stack([r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]], -1)
    s = np.sin(angle)
    factor = np.where(s > 1e-12, angle / (2 * np.where(s > 1e-12, s, 1.0)), 0.5)
    return w * factor[..., None]


def _project_rotation(m):
    """The rotation nearest to ``m`` (3, 3); ``_project_rotation(y.T @ x)`` minimises
    ``sum |y_i - R x_i|^2`` for centred point sets (Kabsch)."""
    u, _, vt = np.linalg.svd(m)
    return u @ np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))]) @ vt


def estimate_frames(model_pose, measured, *, measurement: str = "pose", targets=None) -> Frames:
    """Closed-form measurement frames from model poses ``(N, 6)`` and one calibration's readings.

    Pose readings (``M_n = B T_n P``, the AX = YB problem): the relative motions
    ``M_n M_0^-1 = B (T_n T_0^-1) B^-1`` give ``R_B`` by a rotation fit of their rotation
    vectors; ``R_P`` is the rotation mean of ``R_Tn^T R_B^T R_Mn``; both translations follow by
    linear least squares. Point readings: one rigid fit of all targets (``platform`` identity).
    """
    rt, tt = pose_matrix(np.asarray(model_pose, float))
    if measurement == "points":
        x = (tt[:, None, :] + np.einsum("nij,kj->nki", rt, np.asarray(targets))).reshape(-1, 3)
        y = np.asarray(measured).reshape(-1, 3)
        rb = _project_rotation((y - y.mean(0)).T @ (x - x.mean(0)))
        base = matrix_pose(rb, y.mean(0) - rb @ x.mean(0))
        return Frames(base, np.zeros(6))
    rm, tm = pose_matrix(np.asarray(measured, float))
    alpha = _log_rotation(rm[1:] @ rm[0].T)
    beta = _log_rotation(rt[1:] @ rt[0].T)
    rb = _project_rotation(alpha.T @ beta) if len(alpha) else np.eye(3)
    rp = _project_rotation(np.sum(np.einsum("nji,kj,nkl->nil", rt, rb, rm), 0))
    # t_Mn - R_B t_Tn = [R_B R_Tn, I] [t_P; t_B]
    a = np.concatenate([np.einsum("ij,njk->nik", rb, rt), np.broadcast_to(np.eye(3), rt.shape)], -1).reshape(-1, 6)
    b = (tm - tt @ rb.T).reshape(-1)
    sol = np.linalg.lstsq(a, b, rcond=None)[0]
    return Frames(matrix_pose(rb, sol[3:]), matrix_pose(rp, sol[:3]))


# ---------------------------------------------------------------------------- calibrate


class Calibration(NamedTuple):
    """Result of :func:`calibrate`, batch shape ``...`` (the leading axes of ``q``).

    Attributes:
      names: the ``P`` parameter names.
      geometry: the identified Geometry (leaves ``(..., 3)``).
      frames: the identified Frames (leaves ``(..., 6)``).
      targets: ``(..., K, 3)`` identified targets in {O'} (m), or None for pose measurements.
      parameters: ``(..., P)`` the identified parameter vector; ``start`` the one it started from.
      covariance: ``(..., P, P)`` of the free identifiable parameters (zero rows for held ones),
        from ``sigma`` or, without it, from the residuals.
      std: ``(..., P)`` square root of its diagonal.
      sigma: ``(..., 2)`` measurement standard deviations used (position m, angle rad; NaN for
        points): ``sigma`` as given, or estimated from the residuals per kind of component
        (their RMS corrected for the parameters fitted, or 1.4826 MAD with a robust loss).
      free: ``(P,)`` bool, the parameters identified; the rest were held at their start values.
      rms_before, rms_after: ``(..., 2)`` RMS residual of positions (m) and angles (rad, NaN for
        points) at the start and at the result.
      residuals: ``(..., N, m)`` prediction minus measurement per measurement: positions (m)
        and, for poses, the orientation error as a rotation vector in {W} (rad).
      residuals_before: the same at the start.
      outliers: ``(..., N)`` measurements with a component above :data:`OUTLIER_SIGMAS` times its
        standard deviation (``sigma`` below).
      reachable: ``(..., N)`` configurations the model could assemble (the others are not used).
      status: ``(...)`` :class:`Status` code (0 converged); ``iterations``: ``(...)``.
      identifiability: at the measured configurations and the starting model (of the first
        calibration of a batch).
    """

    names: tuple
    geometry: Geometry
    frames: Frames
    targets: jax.Array | None
    parameters: np.ndarray
    start: np.ndarray
    covariance: np.ndarray
    std: np.ndarray
    sigma: np.ndarray
    free: np.ndarray
    rms_before: np.ndarray
    rms_after: np.ndarray
    residuals: np.ndarray
    residuals_before: np.ndarray
    outliers: np.ndarray
    reachable: np.ndarray
    status: np.ndarray
    iterations: np.ndarray
    identifiability: Identifiability


def _robust_weights(loss, z):
    a = np.abs(z)
    if loss == "huber":
        return np.where(a <= _HUBER_C, 1.0, _HUBER_C / np.maximum(a, 1e-300))
    if loss == "cauchy":
        return 1.0 / (1.0 + (z / _CAUCHY_C) ** 2)
    return np.ones_like(z)


def _validate(q, measured, measurement):
    q = np.asarray(q, float)
    measured = np.asarray(measured, float)
    if q.ndim < 2 or q.shape[-1] != 3:
        raise ValueError(f"q must have shape (..., N, 3), got {q.shape}")
    tail = 1 if measurement == "pose" else 2
    want = "(..., N, 6)" if measurement == "pose" else "(..., N, K, 3)"
    if measured.ndim < tail + 1 or measured.shape[:q.ndim - 1] != q.shape[:-1] or (
            measurement == "pose" and measured.shape[-1] != 6) or (measurement == "points" and measured.shape[-1] != 3):
        raise ValueError(f"measured must have shape {want} matching q {q.shape}, got {measured.shape}")
    bad = ~np.isfinite(q).all(-1) | ~np.isfinite(measured.reshape(q.shape[:-1] + (-1,))).all(-1)
    if bad.any():
        raise ValueError(f"measurement row(s) {_rows(bad)} (0-based, flattened) contain NaN or inf")
    return q, measured


def calibrate(q, measured, nominal: Geometry, frames: Frames | None = None, *, measurement: str = "pose",
              targets=None, free=None, sigma=None, loss: str = "linear", max_steps: int = 50) -> Calibration:
    """Identify the geometry and measurement frames from readings at configurations ``q``.

    Args:
      q: ``(..., N, 3)`` encoder readings (m); leading axes are independent calibrations.
      measured: ``(..., N, 6)`` pose readings of {P} in {W} (m, rad), or ``(..., N, K, 3)`` target
        positions in {W} (m).
      nominal: the starting geometry (one manipulator).
      frames: starting frames; None estimates them from the data (:func:`estimate_frames`).
      measurement: ``"pose"`` or ``"points"``.
      targets: ``(K, 3)`` starting positions of the targets in {O'} (m), for points.
      free: names of the parameters to identify (default: the identifiable subset).
      sigma: measurement standard deviation: ``(position m, angle rad)`` for poses, metres for
        points; without it, it is estimated from the residuals (the fit is then repeated with it).
      loss: ``"linear"``, ``"huber"`` or ``"cauchy"`` (iteratively reweighted).
      max_steps: Levenberg iterations allowed per calibration (per reweighting).
    """
    _check_measurement(measurement)
    if loss not in LOSSES:
        raise ValueError(f"loss must be one of {LOSSES}, got {loss!r}")
    targets = _check_targets(measurement, targets)
    k = 0 if targets is None else len(targets)
    q, measured = _validate(q, measured, measurement)
    batch = q.shape[:-2]
    n = q.shape[-2]
    qf = q.reshape((-1, n, 3))
    mf = measured.reshape((qf.shape[0], n) + measured.shape[q.ndim - 1:])
    c = qf.shape[0]
    names = parameter_names(measurement, k)
    length = length_scale(nominal)
    scale = parameter_scale(names, length)
    w = row_weights(measurement, sigma, length, k)
    m = len(w)

    # Start: nominal geometry, frames given or estimated from the nominal model's poses.
    if frames is None:
        sol0 = fds(jnp.asarray(qf), nominal)
        pose0, ok0 = np.asarray(sol0.pose), np.asarray(sol0.converged)
        est = [estimate_frames(pose0[i][ok0[i]], mf[i][ok0[i]], measurement=measurement, targets=targets) for i in range(c)]
        base = np.stack([np.asarray(e.base) for e in est])
        plat = np.stack([np.asarray(e.platform) for e in est])
    else:
        base = np.broadcast_to(np.asarray(frames.base, float), (c, 6))
        plat = np.broadcast_to(np.asarray(frames.platform, float), (c, 6))
    theta0 = np.asarray(pack(nominal, Frames(jnp.asarray(base), jnp.asarray(plat)),
                             None if targets is None else np.broadcast_to(targets, (c, k, 3))))
    theta0 = np.broadcast_to(theta0, (c, len(names))).copy()

    def ev(th, idx=slice(None), jacobian=True):
        out = evaluate(jnp.asarray(th), jnp.asarray(qf[idx]), jnp.asarray(mf[idx]), nominal, measurement, k, jacobian)
        return tuple(None if x is None else np.asarray(x) for x in out)

    r0, j0, ok0 = ev(theta0)
    reachable = ok0
    if reachable.sum(-1).min() * m < 1:
        raise ValueError("no configuration can be assembled by the starting model")

    # Free parameters and the directions the data do not determine.
    jw0 = (j0 * w[:, None] * scale).reshape(c, n * m, -1)  # (rows of unreachable configurations are zero)
    ident = _analyse(jw0[0], names, scale, length)
    if free is None:
        free_mask = np.array([nm in ident.identifiable for nm in names])
    else:
        free_mask = _free_mask(free, names)
    counts = reachable.sum(-1) * m
    if counts.min() < free_mask.sum() or counts.min() <= ident.rank:
        what = (f"fewer than the {int(free_mask.sum())} free parameters" if counts.min() < free_mask.sum() else
                f"no more than the {ident.rank} parameters they determine (nothing left to check the fit)")
        raise ValueError(f"{int(counts.min())} measured values (from {int(reachable.sum(-1).min())} usable "
                         f"measurements) are {what}; measure more configurations")
    null = np.zeros((c, len(names), len(names)))
    sub = _analyse(jw0[0], names, scale, length, free_mask)
    if sub.rank < free_mask.sum():
        mixed = sorted({nm for d in sub.null_directions for nm, _ in d})
        warnings.warn(f"free parameter(s) {', '.join(mixed)} are not identifiable from these measurements; "
                      "they are not moved along the undetermined direction(s)", stacklevel=2)
    # Per calibration, the projector on the null space of its free columns (zero when full rank).
    _, sv, vt = np.linalg.svd(jw0[:, :, free_mask], full_matrices=False)
    nullity = (sv <= RANK_RTOL * sv[:, :1]).astype(float)
    null[np.ix_(np.arange(c), free_mask, free_mask)] = np.einsum("cki,ck,ckj->cij", vt, nullity, vt)
    free_f = np.broadcast_to(free_mask.astype(float), (c, len(names)))

    rw = np.ones((c, n, m))  # robust weights
    wc = np.broadcast_to(w, (c, 1, m)).copy()  # per calibration: 1 / sigma of each component
    theta, r, jac = theta0, r0, j0
    iterations = np.zeros(c, np.int32)
    rounds = (1 if loss == "linear" else 8) + (sigma is None)
    for rnd in range(rounds):
        if rnd and (sigma is not None or rnd > 1):
            new = _robust_weights(loss, r * wc)
            if np.max(np.abs(new - rw)) < 1e-6:
                break
            rw = new
        theta, r, jac, status, its = _levenberg(ev, theta, r, jac, reachable, wc, scale, rw, free_f, null, max_steps)
        iterations = iterations + its
        if rnd == 0 and sigma is None:  # estimate sigma per kind of component, then refit with it
            wc = 1.0 / _estimate_sigma(r, reachable, measurement, loss, free_mask.sum())
    sigma_used = 1.0 / wc[:, 0, [0, -1]]
    if measurement == "points":
        sigma_used[:, 1] = np.nan

    # Covariance of the free parameters, from the final (weighted) Jacobian.
    jw = (jac * wc[..., None] * scale * np.sqrt(rw)[..., None]).reshape(c, n * m, -1)
    _, sv, vt = np.linalg.svd(jw[:, :, free_mask], full_matrices=False)
    inv2 = np.where(sv > RANK_RTOL * sv[:, :1], 1.0 / np.where(sv > 0, sv, 1.0) ** 2, 0.0)
    cov = np.zeros((c, len(names), len(names)))
    cov[np.ix_(np.arange(c), free_mask, free_mask)] = np.einsum("cki,ck,ckj->cij", vt, inv2, vt)
    cov *= np.outer(scale, scale)
    outliers = np.any(np.abs(r * wc) > OUTLIER_SIGMAS, -1) & reachable

    g, fr, tg = unpack(jnp.asarray(theta), nominal, k)
    shape = lambda a, tail: np.asarray(a).reshape(batch + tail)  # noqa: E731
    return Calibration(
        names=names,
        geometry=jax.tree_util.tree_map(lambda a: jnp.reshape(a, batch + (3,)), g),
        frames=Frames(jnp.reshape(fr.base, batch + (6,)), jnp.reshape(fr.platform, batch + (6,))),
        targets=None if tg is None else jnp.reshape(tg, batch + (k, 3)),
        parameters=shape(theta, (len(names),)),
        start=shape(theta0, (len(names),)),
        covariance=shape(cov, (len(names), len(names))),
        std=shape(np.sqrt(np.maximum(np.diagonal(cov, axis1=-2, axis2=-1), 0.0)), (len(names),)),
        free=free_mask,
        sigma=shape(sigma_used, (2,)),
        rms_before=shape(_rms(r0, reachable, measurement), (2,)),
        rms_after=shape(_rms(r, reachable, measurement), (2,)),
        residuals=shape(r, (n, m)),
        residuals_before=shape(r0, (n, m)),
        outliers=shape(outliers, (n,)),
        reachable=shape(reachable, (n,)),
        status=shape(status, ()),
        iterations=shape(iterations, ()),
        identifiability=ident,
    )


def _estimate_sigma(r, reachable, measurement, loss, fitted):
    """``(C, 1, m)`` standard deviations per kind of component (positions, angles) from residuals."""
    c, n, m = r.shape
    groups = [slice(0, 3), slice(3, 6)] if measurement == "pose" else [slice(0, m)]
    out = np.ones((c, 1, m))
    for i in range(c):
        ri = r[i][reachable[i]]
        dof = max(1.0 - fitted / ri.size, 1e-3)  # share of the residual left after the fit
        for g in groups:
            x = ri[:, g]
            est = 1.4826 * np.median(np.abs(x)) if loss != "linear" else np.sqrt(np.mean(x * x) / dof)
            out[i, 0, g] = max(est, 1e-300)
    return out


def _rms(r, reachable, measurement):
    """``(C, 2)`` RMS of the position and angle residual components of the usable rows."""
    out = np.full((r.shape[0], 2), np.nan)
    for i in range(r.shape[0]):
        ri = r[i][reachable[i]]
        if measurement == "pose":
            out[i] = [np.sqrt(np.mean(ri[:, :3] ** 2)), np.sqrt(np.mean(ri[:, 3:] ** 2))]
        else:
            out[i, 0] = np.sqrt(np.mean(ri ** 2))
    return out


def _levenberg(ev, theta, r, jac, reachable, w, scale, rw, free, null, max_steps):
    """Batched Levenberg iterations from ``theta (C, P)``; returns the final state, status, iterations.

    ``ev(theta, idx, jacobian)`` evaluates the calibrations ``idx``. Once at most an eighth of a
    large batch (256 or more) is still iterating, they are gathered into a batch of that size
    (one more compiled shape), so that a few slow calibrations do not make the whole batch pay.
    """
    c, n, m = r.shape
    sw = w * np.sqrt(rw)  # (C, N, m) row weights; w (C, 1, m)
    theta, r, jac = theta.copy(), r.copy(), jac.copy()
    small = -(-c // 8) if c >= 256 else c  # (below, the second compiled shape costs more than it saves)
    eye = np.eye(theta.shape[1])

    def weighted(r, jac, act):  # residuals (k, M) and Jacobian (k, M, P) scaled, free columns only
        use = reachable[act][..., None]
        rr = np.where(use, r * sw[act], 0.0).reshape(len(act), -1)
        if jac is None:
            return rr, None
        jj = np.where(use[..., None], jac * sw[act][..., None] * scale, 0.0).reshape(len(act), n * m, -1)
        return rr, jj * free[act][:, None, :]

    def solve(act, rhs):  # Levenberg step for right-hand sides (k, M): -(H + mu I)^-1 J^T rhs, null-projected
        a = hess[act] + mu[act][:, None, None] * eye + (1.0 - free[act])[:, :, None] * eye
        g = np.matmul(np.swapaxes(jj[act], 1, 2), rhs[..., None])
        dz = -np.linalg.solve(a, g)[..., 0]
        return dz - np.matmul(null[act], dz[..., None])[..., 0]

    rr, jj = weighted(r, jac, np.arange(c))
    hess = np.matmul(np.swapaxes(jj, 1, 2), jj)
    cost = 0.5 * np.sum(rr * rr, -1)
    mu = 1e-9 * np.max(np.diagonal(hess, axis1=1, axis2=2), -1)
    nu = np.full(c, 2.0)
    done = np.zeros(c, bool)
    status = np.full(c, Status.MAX_STEPS, np.int32)
    its = np.zeros(c, np.int32)
    for _ in range(max_steps):
        act = np.flatnonzero(~done)
        if not len(act):
            break
        k = len(act)
        if k <= small < c:  # gather the active ones (padded with the first) into the small batch
            idx, pos = np.concatenate([act, np.full(small - k, act[0])]), np.arange(k)
        else:
            idx, pos = np.arange(c), act
        # Levenberg step with geodesic acceleration (Transtrum & Sethna 2012): the second
        # directional derivative along the step bends it along the curved valleys that weakly
        # identifiable combinations make; kept when it is small against the step.
        v = solve(act, rr[act])
        probe = theta[idx].copy()
        probe[pos] += _PROBE * v * scale
        r_h, _, ok_h = ev(probe, idx, False)
        jv = np.matmul(jj[act], v[..., None])[..., 0]
        rvv = (2 / _PROBE) * ((weighted(np.asarray(r_h)[pos], None, act)[0] - rr[act]) / _PROBE - jv)
        a = solve(act, rvv)
        bend = np.all(np.asarray(ok_h)[pos] | ~reachable[act], -1) & (
            2 * np.linalg.norm(a, axis=-1) <= 0.75 * np.linalg.norm(v, axis=-1))
        dz = np.where(bend[:, None], v + 0.5 * a, v)
        pred = -(np.sum(jv * rr[act], -1) + 0.5 * np.sum(jv * jv, -1))  # the linear model's, for the velocity (>= 0)
        trial = theta[idx].copy()
        trial[pos] += dz * scale
        r_t, j_t, ok_t = (np.asarray(x)[pos] for x in ev(trial, idx, True))
        rr_t, jj_t = weighted(r_t, j_t, act)
        cost_t = 0.5 * np.sum(rr_t * rr_t, -1)
        reach_ok = np.all(ok_t | ~reachable[act], -1) & np.isfinite(cost_t)
        rho = (cost[act] - cost_t) / np.where(pred > 0, pred, np.inf)
        accept = reach_ok & (cost_t <= cost[act]) & (rho > 1e-4)
        its[act] += 1
        # Converged: the residual is orthogonal to the Jacobian's columns (MINPACK's gtol, for a
        # well-modelled step), or a step changed the parameters or the cost only at rounding level.
        tiny = np.max(np.abs(dz), -1) <= 1e-12 * (1.0 + np.max(np.abs(theta[act] / scale), -1))
        good = accept & (rho > 0.25)
        tiny_gain = (cost[act] - cost_t) <= 1e-15 * cost[act]
        col = np.sqrt(np.sum(jj_t * jj_t, 1)) * np.sqrt(2 * cost_t)[:, None]
        cosine = np.max(np.abs(np.matmul(np.swapaxes(jj_t, 1, 2), rr_t[..., None])[..., 0]) / np.where(col > 0, col, np.inf), -1)
        conv = (accept & (tiny | tiny_gain)) | (good & (cosine <= 1e-10)) | (~accept & reach_ok & (tiny | (pred <= 1e-16 * cost[act])))
        up = act[accept]
        theta[up], r[up], jac[up] = trial[pos][accept], r_t[accept], j_t[accept]
        rr[up], jj[up], cost[up] = rr_t[accept], jj_t[accept], cost_t[accept]
        hess[up] = np.matmul(np.swapaxes(jj_t[accept], 1, 2), jj_t[accept])
        factor = np.where(rho > 0.25, 1 / 3, np.maximum(1 / 3, 1 - (2 * np.clip(rho, 0, 1) - 1) ** 3))
        mu[act] = np.where(accept, mu[act] * factor, mu[act] * nu[act])
        nu[act] = np.where(accept, 2.0, nu[act] * 2)
        status[act[conv]] = Status.CONVERGED
        bad = ~conv & ~np.isfinite(cost[act])
        status[act[bad]] = Status.NONFINITE
        done[act[conv | bad]] = True
    return theta, r, jac, status, its


# ---------------------------------------------------------------------------- reports


def identifiability_report(ident: Identifiability) -> dict:
    """JSON-ready summary of an :class:`Identifiability`."""
    return {
        "parameters": list(ident.names),
        "rank": ident.rank,
        "rank_threshold_relative": ident.threshold,
        "length_scale_m_per_rad": ident.length,
        "column_scaling": "lengths in m; angles times length_scale_m_per_rad (rows: angles times it too)",
        "singular_values": ident.singular_values.tolist(),
        "identifiable": list(ident.identifiable),
        "not_identifiable_combinations": [[{"parameter": n, "coefficient": c} for n, c in d] for d in ident.null_directions],
        "indices": ident.indices,
    }


def report(result: Calibration, index: int | None = None) -> dict:
    """JSON-ready summary of one calibration (``index`` into a batch; None for an unbatched one)."""
    pick = (lambda a: np.asarray(a)) if index is None else (lambda a: np.asarray(a)[index])  # noqa: E731
    theta, std, start = pick(result.parameters), pick(result.std), pick(result.start)
    units = ["rad" if _is_angle(n) else "m" for n in result.names]
    return {
        "status": int(pick(result.status)),
        "iterations": int(pick(result.iterations)),
        "measurements": int(pick(result.reachable).size),
        "usable_measurements": int(np.sum(pick(result.reachable))),
        "outliers": np.flatnonzero(pick(result.outliers)).tolist(),
        "rms_before": {"position_m": float(pick(result.rms_before)[0]), "angle_rad": _nan_none(pick(result.rms_before)[1])},
        "rms_after": {"position_m": float(pick(result.rms_after)[0]), "angle_rad": _nan_none(pick(result.rms_after)[1])},
        "parameters": [{"name": n, "unit": u, "value": float(v), "start": float(s0), "change": float(v - s0),
                        "std": float(sd) if f else None, "free": bool(f)}
                       for n, u, v, s0, sd, f in zip(result.names, units, theta, start, std, result.free)],
        "identifiability": identifiability_report(result.identifiability),
    }


def _nan_none(x):
    return None if not np.isfinite(x) else float(x)


def report_markdown(rep: dict) -> str:
    """``report.md`` from :func:`report`'s dictionary."""
    ident = rep["identifiability"]
    lines = ["# rpsjax calibration report", ""]
    lines += [f"Status {rep['status']} ({'converged' if rep['status'] == 0 else 'not converged'}) after "
              f"{rep['iterations']} iterations; {rep['usable_measurements']} of {rep['measurements']} measurements used"
              + (f"; outliers (0-based rows): {rep['outliers']}" if rep["outliers"] else "") + ".", ""]
    lines += ["| RMS residual | before | after |", "|---|---|---|",
              f"| position (mm) | {rep['rms_before']['position_m'] * 1e3:.4g} | {rep['rms_after']['position_m'] * 1e3:.4g} |"]
    if rep["rms_before"]["angle_rad"] is not None:
        lines.append(f"| angle (mrad) | {rep['rms_before']['angle_rad'] * 1e3:.4g} | {rep['rms_after']['angle_rad'] * 1e3:.4g} |")
    lines += ["", "## Parameters", "",
              "Values in mm and mrad (absolute values for r_b, r_p, alpha, beta; errors for zeta, kappa, gamma, dq); "
              "held parameters kept their starting values.", "",
              "| parameter | value | start | change | std | |", "|---|---|---|---|---|---|"]
    for p in rep["parameters"]:
        f = 1e3
        std = f"{p['std'] * f:.4g}" if p["std"] is not None else ""
        lines.append(f"| {p['name']} | {p['value'] * f:.6g} | {p['start'] * f:.6g} | {p['change'] * f:.4g} | {std} | "
                     f"{'identified' if p['free'] else 'held'} |")
    lines += ["", "## Identifiability at the measured configurations", "",
              f"Rank {ident['rank']} of {len(ident['parameters'])} (singular values above "
              f"{ident['rank_threshold_relative']:g} of the largest; {ident['column_scaling']}, "
              f"{ident['length_scale_m_per_rad']:g} m/rad). Observability: "
              + ", ".join(f"{k} {v:.4g}" for k, v in ident["indices"].items()) + ".", ""]
    if ident["not_identifiable_combinations"]:
        lines += ["Combinations the measurements do not determine (scaled units, largest first):", ""]
        for d in ident["not_identifiable_combinations"]:
            lines.append("- " + " ".join(f"{c['coefficient']:+.3f} {c['parameter']}" for c in d[:8])
                         + (" ..." if len(d) > 8 else ""))
    return "\n".join(lines) + "\n"
