"""Calibration: identify a real manipulator's errors and measurement frames from measurements.

The parameters are the paper's Table 1: the 22 per-branch error parameters
(:data:`rpsjax.PARAMETER_NAMES`, absolute values), then the 12 frame parameters
(:data:`rpsjax.frames.FRAME_NAMES`), then for point measurements the targets' coordinates in
{O'} (``target1_x, ...``). Lengths in metres, angles in radians.

Formulation: the FDS inside the residual. For encoder readings ``q_n`` the model predicts the
instrument's reading ``h(fds(q_n, g), frames)``; the Jacobian with respect to the 22 geometry
parameters is the implicit derivative of the FDS (:func:`rpsjax.sensitivity`, one 3x3 inverse
per configuration), the frames' and targets' columns in closed form. Each calibration is then a
dense least-squares problem in at most ``34 + 3K`` unknowns, solved by Levenberg's method
(:func:`fit`: the whole loop over a batch of calibrations in one compiled program, with the
damping and acceptance policy of :mod:`rpsjax.lm`).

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

from . import measurements as meas
from .frames import FRAME_NAMES, Frames
from .geometry import FIELDS, LENGTH_FIELDS, Geometry
from .lm import RUNNING, Status, accepted, damping_update, gain_ratio, initial_damping
from .solve import Solution, fds
from .tolerance import NAMES as ERROR_NAMES
from .tolerance import PAPER_SPEC, ToleranceSpec, parameters, sensitivity, tolerance_spec, with_parameters
from .measurements import PLAUSIBLE_ANGLE, PLAUSIBLE_POSITION

#: The kinds of reading by name (:mod:`rpsjax.measurements`).
MEASUREMENTS = tuple(meas.MEASUREMENTS)
LOSSES = ("auto", "linear", "huber", "cauchy")
ROBUST_LOSSES = ("huber", "cauchy")
#: Singular values of the scaled identification Jacobian below this fraction of the largest
#: count as zero (the structural null directions sit at 1e-13 and below, see the README).
RANK_RTOL = 1e-8
#: A measurement is flagged an outlier when a component exceeds this many standard deviations.
OUTLIER_SIGMAS = 4.0  # (3 would flag about 1 in 370 Gaussian components)
_HUBER_C, _CAUCHY_C = 1.345, 2.385
#: The smallest standard deviation an estimate from the residuals gives (m or rad): readings
#: that the model fits to rounding level (simulated, noise-free) are not weighted beyond it.
_SIGMA_FLOOR = 1e-12
_PROBE = 0.1  # finite-difference step (fraction of the LM step) for the geodesic acceleration


def parameter_names(measurement: str = "pose", targets: int = 0) -> tuple:
    """The calibration parameters' names: 22 errors, 12 frame parameters, then ``3 targets`` coordinates."""
    return tuple(ERROR_NAMES) + FRAME_NAMES + meas.kind(measurement).parameter_names(targets)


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


# ---------------------------------------------------------------------------- the model


def _residual_of_pose(theta, measured, nominal, measurement, targets):
    """The readings' residual ``fn(pose, *args)``, its Jacobians ``jac(pose, *args)`` and ``args``
    (the frames or targets of each calibration, and the readings)."""
    _, fr, tg = unpack(theta, nominal, targets)
    frames = Frames(fr.base[:, None, :], fr.platform[:, None, :])  # one per calibration, over N
    return meas.kind(measurement).residual(frames, None if tg is None else tg[:, None], measured)


def _row_geometry(theta, nominal):
    """The geometry of each calibration, leaves ``(C, 1, 3)`` (one per calibration, over N)."""
    return jax.tree_util.tree_map(lambda a: a[:, None, :], unpack(theta, nominal)[0])


def readings(theta, q, measured, nominal, measurement, targets):
    """The model's residuals at parameters ``theta (C, P)`` (:func:`pack`) and encoder readings
    ``q (C, N, 3)``: prediction minus ``measured``, ``(C, N, m)``, zero where the FDS did not
    converge, and the FDS :class:`rpsjax.Solution` ``(C, N)``. ``targets``: the number of targets
    (0 for poses).
    """
    sol = fds(q, _row_geometry(theta, nominal))
    fn, _, args = _residual_of_pose(theta, measured, nominal, measurement, targets)
    ok = sol.converged[..., None]
    return jnp.where(ok, fn(jnp.where(ok, sol.pose, 0.0), *args), 0.0), sol


def readings_jacobian(theta, q, measured, nominal, measurement, targets, sol):
    """The Jacobian ``(C, N, m, P)`` (natural units) of :func:`readings` at its solution ``sol``;
    zero where the FDS did not converge. The pose's by the implicit derivative of the FDS."""
    ok = sol.converged
    sens = sensitivity("fds", q, _row_geometry(theta, nominal), joints=False, solution=sol)
    _, jac, args = _residual_of_pose(theta, measured, nominal, measurement, targets)
    jp, j1, j2 = jac(jnp.where(ok[..., None], sol.pose, 0.0), *args)
    dpose = jnp.where(ok[..., None, None], sens.pose, 0.0)  # (C, N, 6, 22)
    jgeom = sum(jp[..., k, None] * dpose[..., None, k, :] for k in range(6))  # elementwise: no tiny batched dots
    cols = meas.kind(measurement).jacobian_columns(jgeom, j1, j2)
    return jnp.where(ok[..., None, None], jnp.concatenate(cols, -1), 0.0)


@functools.partial(jax.jit, static_argnames=("measurement", "targets"))
def evaluate(theta, q, measured, nominal, measurement, targets):
    """Residuals ``(C, N, m)`` (:func:`readings`), their Jacobian ``(C, N, m, P)``
    (:func:`readings_jacobian`) and reachability ``(C, N)``."""
    r, sol = readings(theta, q, measured, nominal, measurement, targets)
    return r, readings_jacobian(theta, q, measured, nominal, measurement, targets, sol), sol.converged


def row_weights(measurement, sigma, length, targets):
    """The rows' weights as :func:`calibrate` uses them: ``(m,)`` 1 / standard deviation of each
    residual component of one configuration (:meth:`rpsjax.measurements.Measurement.row_weights`)."""
    return meas.kind(measurement).row_weights(sigma, length, targets)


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
    theta = pack(geometry, frames, targets)[None]
    q = jnp.asarray(q, float)[None]
    # At the model's own readings (zero residual), where the orientation rows are the angular velocity.
    pose = fds(q, geometry).pose
    own = meas.kind(measurement).model(pose, frames, targets)
    _, jac, ok = evaluate(theta, q, jnp.where(jnp.isfinite(own), own, 0.0), geometry, measurement, k)
    w = row_weights(measurement, None, length, k)
    jac = np.asarray(jac[0]) * w[:, None] * scale
    return jac.reshape(-1, len(names)), names, scale, length, np.asarray(ok[0])


def identifiability(q, geometry: Geometry, frames: Frames | None = None, *, measurement: str = "pose",
                    targets=None, free=None, prior=None) -> Identifiability:
    """Identifiability of the calibration parameters from measurements at configurations ``q (N, 3)``.

    Args:
      q: ``(N, 3)`` leg variables of the planned (or measured) configurations (m).
      geometry: the manipulator (nominal, or a current estimate).
      frames: the measurement frames (default: identity).
      measurement: ``"pose"`` (6-DOF readings) or ``"points"`` (targets' positions).
      targets: ``(K, 3)`` targets in {O'} (m), for point measurements.
      free: optional parameter names to analyse (default: all; with a prior, those it covers
        and the frames and targets).
      prior: a tolerance spec as for :func:`calibrate`: what the measurements and the prior
        together determine (its rows ``1 / std`` on the parameters it covers).

    The Jacobian's rows are weighted as in :func:`calibrate` without ``sigma`` (angles times
    ``L``) and its columns scaled by :func:`parameter_scale`; ranks use :data:`RANK_RTOL`.
    """
    targets = meas.kind(measurement).checked_targets(targets)
    frames = Frames.identity() if frames is None else frames
    jac, names, scale, length, ok = _scaled_jacobian(q, geometry, frames, measurement, targets)
    if not np.all(ok):
        raise ValueError(f"configuration(s) {_rows(~ok)} (0-based) have no FDS solution for this geometry")
    prior_w = prior_precision(prior, names)
    mask = _free_mask(free, names) if free is not None else (None if prior is None else ~_held_by(prior_w))
    return _analyse(_with_prior_rows(jac, prior_w, scale), names, scale, length, mask)


def _precision(std):
    """``1 / std`` where ``std > 0``, else 0 (no prior)."""
    return np.where(std > 0, 1.0 / np.where(std > 0, std, 1.0), 0.0)


def prior_precision(prior, names) -> np.ndarray:
    """``(P,)`` 1 / the prior's standard deviation of each named parameter (0: no prior), as
    :func:`calibrate` uses a prior (a tolerance spec, its dictionary, or None)."""
    return _precision(_prior_std(prior_spec(prior), names))


def _held_by(prior_w):
    """``(P,)`` the error parameters a prior leaves out (held at their nominal values)."""
    return (prior_w == 0) & (np.arange(len(prior_w)) < len(ERROR_NAMES))


def _with_prior_rows(jac, prior_w, scale):
    """A scaled Jacobian ``(M, P)`` with the prior's rows (``scale / std`` on the diagonal) appended."""
    rows = np.diag(prior_w * scale)[prior_w > 0]
    return np.concatenate([jac, rows], 0)


def _free_mask(free, names):
    unknown = [n for n in free if n not in names]
    if unknown:
        raise ValueError(f"unknown parameter name(s) {unknown}; expected names from {list(names)}")
    return np.array([n in set(free) for n in names])


def _rows(mask, limit=8):
    idx = np.flatnonzero(np.asarray(mask).reshape(-1))
    text = ", ".join(str(i) for i in idx[:limit])
    return text + (f" and {len(idx) - limit} more" if limit is not None and len(idx) > limit else "")


# ---------------------------------------------------------------------------- frames from the data


def estimate_frames(model_pose, measured, *, measurement: str = "pose", targets=None) -> Frames:
    """Closed-form measurement frames from model poses ``(N, 6)`` and one calibration's readings.

    Pose readings (``M_n = B T_n P``, the AX = YB problem): the relative motions
    ``M_n M_0^-1 = B (T_n T_0^-1) B^-1`` give ``R_B`` by a rotation fit of their rotation
    vectors; ``R_P`` is the rotation mean of ``R_Tn^T R_B^T R_Mn``; both translations follow by
    linear least squares. Point readings: one rigid fit of all targets (``platform`` identity).
    """
    return meas.kind(measurement).estimate_frames(model_pose, measured, targets)


# ---------------------------------------------------------------------------- calibrate


class Calibration(NamedTuple):
    """Result of :func:`calibrate`, batch shape ``...`` (the leading axes of ``q``).

    Attributes:
      names: the ``P`` parameter names.
      geometry: the identified Geometry (leaves ``(..., 3)``).
      frames: the identified Frames (leaves ``(..., 6)``).
      targets: ``(..., K, 3)`` identified targets in {O'} (m), or None for pose measurements.
      parameters: ``(..., P)`` the identified parameter vector; ``start`` the one it started from.
      covariance: ``(..., P, P)`` of the free parameters (zero rows for held ones): the
        posterior one with a prior, from ``sigma`` or, without it, from the residuals.
      std: ``(..., P)`` square root of its diagonal.
      prior_std: ``(P,)`` the prior's standard deviation of each free parameter (0: none).
      box: ``(P,)`` the tolerance box each std is checked against (the prior's, or without a
        prior the paper's error box; 0 for frames and targets).
      sigma: ``(..., 2)`` measurement standard deviations used (position m, angle rad; NaN for
        points): ``sigma`` as given, or estimated from the residuals per kind of component
        (their RMS corrected for the parameters fitted, or 1.4826 MAD with a robust loss).
      robust: ``(...)`` bool, a robust loss was used (asked for, or ``"auto"`` met outliers).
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
      measurement: the kind of reading, ``"pose"`` or ``"points"`` (:mod:`rpsjax.measurements`).
    """

    names: tuple
    geometry: Geometry
    frames: Frames
    targets: jax.Array | None
    parameters: np.ndarray
    start: np.ndarray
    covariance: np.ndarray
    std: np.ndarray
    prior_std: np.ndarray
    box: np.ndarray
    sigma: np.ndarray
    robust: np.ndarray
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
    measurement: str = "pose"


def _robust_weights(loss, z):
    a = np.abs(z)
    if loss == "huber":
        return np.where(a <= _HUBER_C, 1.0, _HUBER_C / np.maximum(a, 1e-300))
    if loss == "cauchy":
        return 1.0 / (1.0 + (z / _CAUCHY_C) ** 2)
    return np.ones_like(z)




def reading_problems(q, measured, measurement) -> list:
    """``[(rows (..., N) bool, what)]``: the measurements a calibration cannot use, by reason
    (NaN or inf, positions or legs beyond :data:`PLAUSIBLE_POSITION`, angles beyond
    :data:`PLAUSIBLE_ANGLE`). ``q (..., N, 3)``, ``measured`` as for :func:`calibrate`."""
    kind = meas.kind(measurement)
    flat = measured.reshape(q.shape[:-1] + (-1,))
    bad = ~np.isfinite(q).all(-1) | ~np.isfinite(flat).all(-1)
    with np.errstate(invalid="ignore"):
        pos = kind.positions(flat)
        far = ~bad & ((np.abs(pos) > PLAUSIBLE_POSITION).any(-1) | (np.abs(q) > PLAUSIBLE_POSITION).any(-1))
        out = [(bad, "contain NaN or inf"), (far, f"have a position or leg beyond {PLAUSIBLE_POSITION:g} m")]
        angles = kind.angles(flat)
        if angles is not None:
            out.append((~bad & (np.abs(angles) > PLAUSIBLE_ANGLE).any(-1),
                        "have an angle beyond 2 pi rad (degrees? the angles are in rad)"))
    return out


def _validate(q, measured, measurement):
    if np.iscomplexobj(q) or np.iscomplexobj(measured):
        raise ValueError("q and measured must be real numbers, got a complex array")
    q = np.asarray(q, float)
    measured = np.asarray(measured, float)
    if q.ndim < 2 or q.shape[-1] != 3:
        raise ValueError(f"q must have shape (..., N, 3), got {q.shape}")
    kind = meas.kind(measurement)
    if not kind.shape_ok(measured.shape, q.shape):
        raise ValueError(f"measured must have shape {kind.want} matching q {q.shape}, got {measured.shape}")
    for rows, what in reading_problems(q, measured, measurement):
        if rows.any():
            raise ValueError(f"measurement row(s) {_rows(rows)} (0-based, flattened) {what}")
    return q, measured


def _start(nominal, frames: Frames, targets, c):
    """``(C, P)`` start parameters: the nominal geometry, ``frames`` (one or ``(C, 6)`` leaves) and targets."""
    base = np.broadcast_to(np.asarray(frames.base, float), (c, 6))
    plat = np.broadcast_to(np.asarray(frames.platform, float), (c, 6))
    tg = None if targets is None else np.broadcast_to(targets, (c,) + np.shape(targets))
    return np.asarray(pack(nominal, Frames(jnp.asarray(base), jnp.asarray(plat)), tg))


def prior_spec(prior) -> ToleranceSpec | None:
    """A prior as :func:`calibrate` takes it (a :class:`ToleranceSpec`, its dictionary, or None)
    as a ToleranceSpec or None; a ValueError where it is neither or gives no parameter a std."""
    if prior is None:
        return None
    if isinstance(prior, dict) and prior:
        prior = tolerance_spec(prior)
    if isinstance(prior, dict) or (isinstance(prior, ToleranceSpec) and not np.any(prior.std > 0)):
        raise ValueError("prior gives no parameter a bound or sigma; pass prior=None for the plain least-squares fit")
    if not isinstance(prior, ToleranceSpec):
        raise ValueError(f"prior must be a ToleranceSpec, a spec dictionary or None, got {type(prior).__name__}")
    return prior


def _per_parameter(values, names) -> np.ndarray:
    """``(P,)``: ``values (22,)`` on the error parameters, 0 on the frames and targets."""
    out = np.zeros(len(names))
    out[:len(ERROR_NAMES)] = values
    return out


def _prior_std(spec, names) -> np.ndarray:
    """``(P,)`` the prior's standard deviation of each parameter (0: none): the spec's std
    (sigma, or bound / sqrt(3)) for the 22 error parameters, none for frames and targets."""
    return np.zeros(len(names)) if spec is None else _per_parameter(spec.std, names)


def _prior_box(spec, names) -> np.ndarray:
    """``(P,)`` the tolerance box a parameter's standard deviation is checked against (0: none):
    the prior's, or the paper's error box without a prior."""
    return _per_parameter((PAPER_SPEC if spec is None else spec).box, names)


def _spectral(jw, free_mask, extra, f):
    """``(C, P, P)``: ``V f(s) V^T`` of the free columns of ``jw (C, M, P)`` with the diagonal
    rows ``extra (C, P)`` (or None) appended, ``f`` of the singular values ``(C, K)`` and the
    rank threshold ``(C, 1)``; zero rows and columns for held parameters."""
    c, _, p = jw.shape
    j = jw[:, :, free_mask]
    if extra is not None:
        k = j.shape[-1]
        rows = np.zeros((c, k, k))
        rows[:, np.arange(k), np.arange(k)] = extra[:, free_mask]
        j = np.concatenate([j, rows], 1)
    _, sv, vt = np.linalg.svd(j, full_matrices=False)
    out = np.zeros((c, p, p))
    weighted = vt * f(sv, RANK_RTOL * sv[:, :1])[:, :, None]
    out[np.ix_(np.arange(c), free_mask, free_mask)] = np.swapaxes(vt, 1, 2) @ weighted
    return out


def _null_projector(jw, free_mask, extra=None):
    """``(C, P, P)`` projector on the directions of the free columns that ``jw (C, M, P)`` (and
    the diagonal rows ``extra (C, P)``) do not determine."""
    return _spectral(jw, free_mask, extra, lambda sv, tol: (sv <= tol).astype(float))


def _posterior_covariance(jw, free_mask, prior_rows, scale):
    """``(C, P, P)`` covariance of the free parameters from the weighted, scaled Jacobian and the
    prior's rows ``(C, P)`` (natural units; zero rows and columns for held parameters)."""
    inv2 = lambda sv, tol: np.where(sv > tol, 1.0 / np.where(sv > 0, sv, 1.0) ** 2, 0.0)  # noqa: E731
    return _spectral(jw, free_mask, prior_rows, inv2) * np.outer(scale, scale)


def _free_parameters(free, prior, prior_w, jw, reachable, m, names, scale, length):
    """The free mask ``(P,)`` (given, or the identifiable subset of the data and the prior: a
    prior's parameters always are) and the data's own Identifiability, after checking that the
    measured values can determine them; a warning names free parameters that stay undetermined.
    ``jw (M, P)``: one calibration's weighted, scaled Jacobian; ``prior_w (P,)``."""
    ident = _analyse(jw, names, scale, length)
    if free is not None:
        free_mask = _free_mask(free, names)
    else:
        held = _held_by(prior_w) if prior is not None else np.zeros(len(names), bool)
        both = _analyse(_with_prior_rows(jw, prior_w, scale), names, scale, length, ~held)
        free_mask = np.array([nm in both.identifiable for nm in names])
    counts = reachable.sum(-1) * m
    few = counts.min() + int((prior_w * free_mask > 0).sum()) < free_mask.sum()
    if few or counts.min() <= ident.rank:
        what = (f"fewer than the {int(free_mask.sum())} free parameters" if few else
                f"no more than the {ident.rank} parameters they determine (nothing left to check the fit)")
        raise ValueError(f"{int(counts.min())} measured values (from {int(reachable.sum(-1).min())} usable "
                         f"measurements) are {what}; measure more configurations")
    aug = np.concatenate([jw[:, free_mask], np.diag((prior_w * scale)[free_mask])], 0)
    sub = _analyse(aug, [nm for nm, f in zip(names, free_mask) if f], scale[free_mask], length)
    if sub.rank < free_mask.sum():
        mixed = sorted({nm for d in sub.null_directions for nm, _ in d})
        warnings.warn(f"free parameter(s) {', '.join(mixed)} are not identifiable from these measurements; "
                      "they are not moved along the undetermined direction(s)", stacklevel=3)
    return free_mask, ident


def calibrate(q, measured, nominal: Geometry, frames: Frames | None = None, *, measurement: str = "pose",
              targets=None, free=None, sigma=None, prior=PAPER_SPEC, loss: str = "auto",
              max_steps: int = 50) -> Calibration:
    """Identify the geometry and measurement frames from readings at configurations ``q``.

    Args:
      q: ``(..., N, 3)`` encoder readings (m); leading axes are independent calibrations.
      measured: ``(..., N, 6)`` pose readings of {P} in {W} (m, rad), or ``(..., N, K, 3)`` target
        positions in {W} (m).
      nominal: the starting geometry (one manipulator).
      frames: starting frames; None estimates them from the data (:func:`estimate_frames`).
      measurement: ``"pose"`` or ``"points"``.
      targets: ``(K, 3)`` starting positions of the targets in {O'} (m), for points.
      free: names of the parameters to identify (default: with a prior, every parameter it
        covers and the frames; without, the identifiable subset).
      sigma: measurement standard deviation: ``(position m, angle rad)`` for poses, metres for
        points; without it, it is estimated from the residuals (the fit is then repeated with it).
      prior: what is known of the errors before measuring, a :class:`ToleranceSpec` or its
        dictionary: a Gaussian prior around ``nominal`` with each parameter's std (sigma, or
        bound / sqrt(3)), so that the fit is a maximum a posteriori one; parameters the spec
        leaves out are held. Default: the paper's error box. None: the plain least-squares fit.
      loss: ``"auto"`` (linear; a calibration with outliers is refitted with the Huber loss, with
        a warning), ``"linear"``, ``"huber"`` or ``"cauchy"`` (iteratively reweighted).
      max_steps: Levenberg iterations allowed per calibration (per reweighting).
    """
    measurement = meas.kind(measurement)
    if loss not in LOSSES:
        raise ValueError(f"loss must be one of {LOSSES}, got {loss!r}")
    targets = measurement.checked_targets(targets)
    k = 0 if targets is None else len(targets)
    q, measured = _validate(q, measured, measurement)
    batch, n = q.shape[:-2], q.shape[-2]
    qf = q.reshape((-1, n, 3))
    mf = measured.reshape((qf.shape[0], n) + measured.shape[q.ndim - 1:])
    c = qf.shape[0]
    _check_variation(qf)
    names = parameter_names(measurement, k)
    length = length_scale(nominal)
    scale = parameter_scale(names, length)
    prior = prior_spec(prior)
    prior_std, box = _prior_std(prior, names), _prior_box(prior, names)
    w = row_weights(measurement, sigma, length, k)
    m, p = len(w), len(names)
    qj, mj, scale_j = jnp.asarray(qf), jnp.asarray(mf), jnp.asarray(scale)
    prior_w_all = _precision(prior_std)

    def run(theta, steps, reachable=None, sw=None, free_f=None, null=None, prior_w=None) -> FitState:
        """The jitted fit (no step: the model at ``theta``, every row used, no weights but ``w``)."""
        d = FitData(qj, mj, nominal, jnp.ones((c, n), bool) if reachable is None else jnp.asarray(reachable),
                    jnp.asarray(np.broadcast_to(w, (c, n, m)) if sw is None else sw), scale_j,
                    jnp.ones((c, p)) if free_f is None else jnp.asarray(free_f),
                    jnp.zeros((c, p, p)) if null is None else jnp.asarray(null), jnp.asarray(theta0_prior),
                    jnp.zeros((c, p)) if prior_w is None else jnp.asarray(np.broadcast_to(prior_w, (c, p))))
        return jax.tree_util.tree_map(np.asarray, fit(jnp.asarray(theta), d, steps, measurement, k))

    # Start: nominal geometry, frames given or estimated from the nominal model's poses.
    given = Frames.identity() if frames is None else frames
    theta0 = theta0_prior = _start(nominal, given, targets, c)  # the prior's mean: the nominal geometry
    if frames is None:
        sol0 = run(theta0, 0).sol
        pose0, ok0 = sol0.pose, sol0.converged
        est = [estimate_frames(pose0[i][ok0[i]], mf[i][ok0[i]], measurement=measurement, targets=targets) for i in range(c)]
        theta0 = _start(nominal, Frames(np.stack([e.base for e in est]), np.stack([e.platform for e in est])), targets, c)
    start = run(theta0, 0)
    r0, reachable = start.r, start.sol.converged
    if reachable.sum(-1).min() * m < 1:
        raise ValueError("no configuration can be assembled by the starting model")

    # Free parameters and the directions neither the data nor the prior determine.
    jw0 = start.jw  # (rows of unreachable configurations are zero)
    free_mask, ident = _free_parameters(free, prior, prior_w_all, jw0[0], reachable, m, names, scale, length)
    prior_w = prior_w_all * free_mask
    prior_rows = np.broadcast_to(prior_w * scale, (c, p))
    free_f = np.broadcast_to(free_mask.astype(float), (c, p))
    null_map = _null_projector(jw0, free_mask, prior_rows)

    wc = np.broadcast_to(w, (c, 1, m)).copy()  # per calibration: 1 / sigma of each component
    if sigma is None:  # estimate sigma per kind of component from a fit to the data alone
        out = run(theta0, max_steps, reachable, np.broadcast_to(wc, (c, n, m)), free_f, _null_projector(jw0, free_mask))
        fitted = np.linalg.matrix_rank(jw0[0][:, free_mask], RANK_RTOL * np.linalg.norm(jw0[0][:, free_mask], 2))
        wc = 1.0 / _estimate_sigma(out.r, reachable, measurement, loss != "linear", fitted)
        iterations = out.steps
    else:
        iterations = np.zeros(c, np.int32)
    fitter = lambda theta, sw: run(theta, max_steps, reachable, sw, free_f, null_map, prior_w)  # noqa: E731
    rescale = None if sigma is not None else lambda r: 1.0 / _estimate_sigma(r, reachable, measurement, True, fitted)  # noqa: E731
    out, robust, its, wc = _reweighted_fits(fitter, theta0, wc, reachable, loss, rescale)
    iterations = iterations + its
    theta, r = out.theta, out.r
    if loss == "auto" and robust.any():
        rows = [f"{_rows(_outliers(out.r[i], wc[i], reachable[i]), limit=None)}" for i in np.flatnonzero(robust)]
        warnings.warn(f"{int(robust.sum())} calibration(s) had measurements beyond {OUTLIER_SIGMAS:g} sigma "
                      f"(0-based rows: {'; '.join(rows)}): refitted with the Huber loss (loss='linear' keeps them)",
                      stacklevel=2)
    sigma_used = np.full((c, 2), np.nan)  # (position, angle); points have no angles
    for i, g in enumerate(measurement.groups(m)):
        sigma_used[:, i] = 1.0 / wc[:, 0, g.start]
    cov = _posterior_covariance(out.jw, free_mask, prior_rows, scale)
    outliers = np.stack([_outliers(r[i], wc[i], reachable[i]) for i in range(c)])
    std = np.sqrt(np.maximum(np.diagonal(cov, axis1=-2, axis2=-1), 0.0))
    _warn_undetermined(std, cov, box, names, prior is not None)

    g, fr, tg = unpack(jnp.asarray(theta), nominal, k)
    shape = lambda a, tail: np.asarray(a).reshape(batch + tail)  # noqa: E731
    return Calibration(
        names=names,
        geometry=jax.tree_util.tree_map(lambda a: jnp.reshape(a, batch + (3,)), g),
        frames=Frames(jnp.reshape(fr.base, batch + (6,)), jnp.reshape(fr.platform, batch + (6,))),
        targets=None if tg is None else jnp.reshape(tg, batch + (k, 3)),
        parameters=shape(theta, (p,)),
        start=shape(theta0, (p,)),
        covariance=shape(cov, (p, p)),
        std=shape(std, (p,)),
        prior_std=np.where(free_mask, prior_std, 0.0),
        box=box,
        free=free_mask,
        sigma=shape(sigma_used, (2,)),
        robust=shape(robust | (loss in ROBUST_LOSSES), ()),
        rms_before=shape(_rms(r0, reachable, measurement), (2,)),
        rms_after=shape(_rms(r, reachable, measurement), (2,)),
        residuals=shape(r, (n, m)),
        residuals_before=shape(r0, (n, m)),
        outliers=shape(outliers, (n,)),
        reachable=shape(reachable, (n,)),
        status=shape(out.status, ()),
        iterations=shape(iterations, ()),
        identifiability=ident,
        measurement=measurement.name,
    )


def _outliers(r, wc, reachable):
    """``(N,)`` the usable measurements with a component beyond :data:`OUTLIER_SIGMAS` sigma."""
    return np.any(np.abs(r * wc) > OUTLIER_SIGMAS, -1) & reachable


def _reweighted_fits(fitter, theta0, wc, reachable, loss, rescale=None, rounds: int = 8):
    """Fit, then for a robust loss reweight and refit until the weights settle (at most
    ``rounds`` fits). With ``"auto"``, the calibrations whose linear fit flags outliers start
    again from ``theta0`` with the Huber loss. ``rescale(r) -> (C, 1, m)``, where sigma is
    estimated, gives the robust calibrations' weights afresh from each fit's residuals.
    Returns the last FitState, which calibrations used a robust loss ``(C,)``, the iterations
    taken ``(C,)`` and the final ``wc``."""
    c, n = reachable.shape
    robust = np.full(c, loss in ROBUST_LOSSES)
    kind = "huber" if loss == "auto" else loss
    rw = np.ones((c, n, wc.shape[-1]))
    theta, its = theta0, np.zeros(c, np.int32)
    for rnd in range(rounds):
        out = fitter(theta, wc * np.sqrt(rw))
        theta, its = out.theta, its + out.steps
        if loss == "auto" and rnd == 0:
            robust = np.array([_outliers(out.r[i], wc[i], reachable[i]).any() for i in range(c)])
            theta = np.where(robust[:, None], theta0, theta)
        if not robust.any():
            break
        new_wc = wc if rescale is None else np.where(robust[:, None, None], rescale(out.r), wc)
        new = np.where(robust[:, None, None], _robust_weights(kind, out.r * new_wc), 1.0)
        if rnd and np.max(np.abs(new - rw)) < 1e-6 and np.max(np.abs(new_wc / wc - 1)) < 1e-6:
            break
        rw, wc = new, new_wc
    return out, robust, its, wc


def _check_variation(q):
    """A ValueError when a calibration's configurations do not vary (the same legs in every row)."""
    for i in range(q.shape[0]):
        if np.ptp(q[i], 0).max() <= 1e-9 * (1.0 + np.abs(q[i]).max()):
            raise ValueError(f"the {q.shape[1]} configurations{'' if q.shape[0] == 1 else f' of calibration {i}'} have "
                             "the same leg lengths; measure different configurations")


def _warn_undetermined(std, cov, box, names, with_prior):
    """Warn about the parameters and combinations whose standard deviation exceeds their tolerance box."""
    checked = np.flatnonzero(box > 0)
    if not len(checked):
        return
    scaled = cov[:, checked[:, None], checked] / np.outer(box[checked], box[checked])
    suspects = np.any(std[:, checked] > box[checked], -1) | (np.linalg.eigvalsh(scaled)[:, -1] > 1.0)
    found = [undetermined(std[i], cov[i], box, names) if suspects[i] else ([], []) for i in range(len(std))]
    hit = [i for i, (over, combos) in enumerate(found) if over or combos]
    if hit:
        which = sorted({nm for over, _ in found for nm in over}, key=names.index)
        combos = sum(len(cmb) for _, cmb in found)
        what = "the prior's box" if with_prior else "the paper's error box"
        warnings.warn(f"the data do not determine {', '.join(which) or 'any single parameter'} "
                      f"({combos} combination(s) in all) to within {what} (in {len(hit)} of {len(std)} calibration(s)): "
                      "do not command the machine with them; plan configurations with `rpsjax design-calibration`, "
                      "measure more, or give a prior", stacklevel=3)


def _estimate_sigma(r, reachable, measurement, robust, fitted):
    """``(C, 1, m)`` standard deviations per kind of component (positions, angles) from residuals
    of a fit of ``fitted`` parameters: their RMS, or (``robust``) 1.4826 times their median
    absolute value, corrected for the share of the residual the fit removed."""
    c, n, m = r.shape
    groups = meas.kind(measurement).groups(m)
    out = np.ones((c, 1, m))
    for i in range(c):
        ri = r[i][reachable[i]]
        dof = max(1.0 - fitted / ri.size, 1e-3)  # share of the residual left after the fit
        for g in groups:
            x = ri[:, g]
            est = (1.4826 * np.median(np.abs(x)) if robust else np.sqrt(np.mean(x * x))) / np.sqrt(dof)
            out[i, 0, g] = max(est, _SIGMA_FLOOR)
    return out


def _rms(r, rows, measurement):
    """``(C, 2)`` RMS of the position and angle components (NaN for points) of the residuals
    ``r (C, N, m)`` in ``rows (C, N)``; NaN where a calibration has none."""
    kind, out = meas.kind(measurement), np.full((r.shape[0], 2), np.nan)
    for i in range(r.shape[0]):
        ri = r[i][rows[i]]
        if len(ri):
            out[i] = kind.rms(ri)
    return out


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

    theta: jax.Array  # (C, P) parameters
    r: jax.Array  # (C, N, m) residuals at theta (natural units)
    jw: jax.Array  # (C, N m, P) their Jacobian weighted by rows, scaled by columns, free columns only
    sol: Solution  # (C, N) the FDS at theta
    cost: jax.Array  # (C,) half the weighted sum of squares (inf before the first evaluation)
    mu: jax.Array  # (C,) damping
    nu: jax.Array  # (C,) damping growth after a rejected step
    steps: jax.Array  # (C,) int32, trial steps taken (-1 before the first trip, which evaluates theta)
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


def _prior(theta, d: FitData):
    """The prior's residuals ``(theta - mean) / std (C, P)`` and their Jacobian's diagonal in
    scaled units, free columns only ``(C, P)``: the rows a maximum a posteriori fit adds."""
    return (theta - d.prior_mean) * d.prior_w, d.prior_w * d.scale * d.free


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
    residual at ``theta + _PROBE v``, bends the step along the curved valleys that weakly
    identified combinations make; it is kept where it is small against ``v``. The probe and the
    trial are the two trips of one loop, so that the program holds one FDS. Returns the step
    ``(C, P)`` (scaled units), the residuals and the FDS at the trial, and the decrease the
    linear model predicts for the velocity ``(C,)``.
    """
    pr, pj = _prior(s.theta, d)
    solve = _damped_solver(s.mu, d, jw, pj)
    v = solve(rr, jnp.where((s.steps < 0)[:, None], 0.0, pj * pr))  # the first trip evaluates theta as it is
    jv, pv = jnp.einsum("cmp,cp->cm", jw, v), pj * v
    norm = lambda x: jnp.sqrt(jnp.sum(x * x, -1))  # noqa: E731

    def evaluation(i, carry):  # i = 0: the probe theta + _PROBE v; 1: the trial, bent by the probe
        r_h, sol_h, _ = carry
        acc = solve((2 / _PROBE) * ((_weighted(r_h, None, d)[0] - rr) / _PROBE - jv))
        bend = (i == 1) & _reaches(sol_h.converged, d) & (2 * norm(acc) <= 0.75 * norm(v))
        dz = jnp.where(i == 0, _PROBE * v, jnp.where(bend[:, None], v + 0.5 * acc, v))
        return evaluate_at(s.theta + dz * d.scale) + (dz,)

    r_t, sol_t, dz = jax.lax.fori_loop(0, 2, evaluation, (s.r, s.sol, jnp.zeros_like(s.theta)))
    predicted = -(jnp.sum(jv * rr, -1) + jnp.sum(pv * pr, -1) + 0.5 * (jnp.sum(jv * jv, -1) + jnp.sum(pv * pv, -1)))
    return dz, r_t, sol_t, predicted


def _trip(s: FitState, d: FitData, measurement, targets, max_steps):
    """One iteration for every running calibration: step, evaluate, accept or reject, decide."""
    first = s.steps < 0
    active = s.status == RUNNING
    rr, jw = _weighted(s.r, None, d)[0], s.jw
    # Each evaluation from the FDS's own start, not the last solution: a long step would carry
    # a warm start into another assembly mode.
    model = lambda theta: readings(theta, d.q, d.measured, d.nominal, measurement, targets)  # noqa: E731
    dz, r_t, sol_t, predicted = _trial(s, d, rr, jw, model)
    trial = s.theta + dz * d.scale
    j_t = readings_jacobian(trial, d.q, d.measured, d.nominal, measurement, targets, sol_t)
    rr_t, jw_t = _weighted(r_t, j_t, d)
    pr_t, pj = _prior(trial, d)
    cost_t = 0.5 * (jnp.sum(rr_t * rr_t, -1) + jnp.sum(pr_t * pr_t, -1))
    reach_ok = _reaches(sol_t.converged, d) & jnp.isfinite(cost_t)
    rho = gain_ratio(s.cost, cost_t, predicted)
    # The first trip takes theta as it is (its unassembled rows are zero, as evaluate gives them).
    accept = (first & active & jnp.isfinite(cost_t)) | (~first & accepted(active, reach_ok, s.cost, cost_t))
    # Converged: the residual is orthogonal to the Jacobian's columns (MINPACK's gtol, for a
    # well-modelled step), or a step changed the parameters or the cost only at rounding level.
    tiny = jnp.max(jnp.abs(dz), -1) <= 1e-12 * (1.0 + jnp.max(jnp.abs(s.theta / d.scale), -1))
    tiny_gain = (s.cost - cost_t) <= 1e-15 * s.cost
    diag = jnp.sum(jw_t * jw_t, 1) + pj * pj  # (C, P) the diagonal of J^T J with the prior's rows
    col = jnp.sqrt(diag) * jnp.sqrt(2 * cost_t)[:, None]
    grad = jnp.einsum("cmp,cm->cp", jw_t, rr_t) + pj * pr_t
    cosine = jnp.max(jnp.abs(grad) / jnp.where(col > 0, col, jnp.inf), -1)
    conv = ~first & ((accept & (tiny | tiny_gain)) | (accept & (rho > 0.25) & (cosine <= 1e-10))
                     | (~accept & reach_ok & (tiny | (predicted <= 1e-16 * s.cost))))
    mu, nu = damping_update(s.mu, s.nu, active & ~first, accept & ~first, rho)
    mu = jnp.where(first, initial_damping(jnp.max(diag, -1)), mu)
    steps = s.steps + active.astype(jnp.int32)
    cost = jnp.where(accept, cost_t, s.cost)
    later = jnp.where(~jnp.isfinite(cost), Status.NONFINITE, jnp.where(steps >= max_steps, Status.MAX_STEPS, RUNNING))
    status = jnp.where(active, jnp.where(conv, Status.CONVERGED, later), s.status).astype(jnp.int32)
    keep = lambda new, old: jnp.where(accept.reshape((-1,) + (1,) * (new.ndim - 1)), new, old)  # noqa: E731
    return FitState(keep(trial, s.theta), keep(r_t, s.r), keep(jw_t, s.jw), jax.tree_util.tree_map(keep, sol_t, s.sol),
                    cost, mu, nu, steps, status)


def _fresh(theta, d: FitData) -> FitState:
    """The state of calibrations about to start: their first trip evaluates ``theta (S, P)``."""
    c, n = d.q.shape[:2]
    dtype = theta.dtype
    zf, zi = jnp.zeros((c, n), dtype), jnp.zeros((c, n), jnp.int32)
    sol = Solution(jnp.zeros((c, n, 6), dtype), d.q, jnp.zeros((c, n, 3), dtype), zi, zi.astype(bool), zf, zi, zf)
    r = jnp.zeros(d.sw.shape, dtype)
    return FitState(theta, r, jnp.zeros((c, r[0].size, theta.shape[-1]), dtype), sol, jnp.full((c,), jnp.inf, dtype),
                    jnp.ones((c,), dtype), jnp.full((c,), 2.0, dtype), jnp.full((c,), -1, jnp.int32),
                    jnp.full((c,), RUNNING, jnp.int32))


def _per_calibration(d: FitData):
    """``d`` with its shared leaves (the nominal geometry, the column scaling) replaced by None."""
    return d._replace(nominal=None, scale=None)


def _refill(lanes: FitState, ids, queue, theta0, d: FitData, out: FitState):
    """Hand each lane whose calibration has finished to the next one waiting; write the finished
    ones into ``out``. ``ids (S,)`` are the lanes' calibrations (``C``: none), ``queue`` the next."""
    c = theta0.shape[0]
    done = lanes.status != RUNNING
    out = jax.tree_util.tree_map(lambda o, x: o.at[jnp.where(done, ids, c)].set(x, mode="drop"), out, lanes)
    new = queue + jnp.cumsum(done, dtype=jnp.int32) - 1  # the finished lanes take the next calibrations in order
    ids = jnp.where(done, jnp.where(new < c, new, c), ids).astype(jnp.int32)
    take = jnp.minimum(ids, c - 1)
    sub = _per_calibration(d)
    d_lanes = jax.tree_util.tree_map(lambda x: x[take], sub)._replace(nominal=d.nominal, scale=d.scale)
    fresh = _fresh(theta0[take], d_lanes)
    fresh = fresh._replace(status=jnp.where(ids < c, fresh.status, Status.MAX_STEPS).astype(jnp.int32))
    lanes = jax.tree_util.tree_map(lambda f, x: jnp.where(done.reshape((-1,) + (1,) * (x.ndim - 1)), f, x), fresh, lanes)
    return lanes, ids, queue + jnp.sum(done, dtype=jnp.int32), d_lanes, out


@functools.partial(jax.jit, static_argnames=("measurement", "targets", "lanes"))
def fit(theta, d: FitData, max_steps, measurement, targets, lanes: int = 64):
    """Levenberg's method for every calibration of a batch, from parameters ``theta (C, P)``.

    The calibrations run in ``lanes`` slots (at most ``C``): a slot whose calibration has
    finished takes the next one waiting, so that slow calibrations do not hold the others'
    slots and the program holds one copy of the loop. The first trip of a calibration evaluates
    its start, so that ``max_steps = 0`` returns the model at ``theta`` (one compiled program for
    both). Returns the final :class:`FitState` of every calibration.
    """
    c = theta.shape[0]
    s = min(lanes, c)
    out = _fresh(theta, d)
    ids = jnp.full((s,), c, jnp.int32)
    start = jax.tree_util.tree_map(lambda x: x[:s], out)._replace(status=jnp.full((s,), Status.MAX_STEPS, jnp.int32))

    def body(carry):
        lanes_, ids, queue, out = carry
        lanes_, ids, queue, d_lanes, out = _refill(lanes_, ids, queue, theta, d, out)
        return _trip(lanes_, d_lanes, measurement, targets, max_steps), ids, queue, out

    def more(carry):
        lanes_, _, queue, _ = carry
        return jnp.any(lanes_.status == RUNNING) | (queue < c)

    lanes_, ids, _, out = jax.lax.while_loop(more, body, (start, ids, jnp.int32(0), out))
    return jax.tree_util.tree_map(lambda o, x: o.at[ids].set(x, mode="drop"), out, lanes_)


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


def undetermined(std, covariance, box, names) -> tuple:
    """What the data do not determine to within the tolerance box: the parameters whose std
    exceeds their box, and the combinations (unit vectors in box units, largest first, with
    their std in boxes) whose std exceeds one box. One calibration: ``std (P,)``,
    ``covariance (P, P)``, ``box (P,)`` (0: not checked)."""
    names = tuple(names)
    checked = np.flatnonzero(box > 0)
    over = [names[i] for i in checked if std[i] > box[i]]
    scaled = covariance[np.ix_(checked, checked)] / np.outer(box[checked], box[checked])
    val, vec_ = np.linalg.eigh(scaled)
    combos = []
    for lam, v in sorted(zip(val, vec_.T), key=lambda t: -t[0]):
        if lam <= 1.0:
            break
        order = [k for k in np.argsort(-np.abs(v)) if abs(v[k]) > 0.1 * np.max(np.abs(v))]
        combos.append({"std_in_boxes": float(np.sqrt(lam)),
                       "terms": [{"parameter": names[checked[k]], "coefficient": float(v[k])} for k in order[:6]]})
    return over, combos


def report(result: Calibration, index: int | None = None, ids=None) -> dict:
    """JSON-ready summary of one calibration (``index`` into a batch; None for an unbatched one).
    Rows (``outlier_rows``) are data rows counted from 1; ``ids`` (one per measurement, e.g. the
    input's id column) are listed beside them as ``outlier_ids``."""
    pick = (lambda a: np.asarray(a)) if index is None else (lambda a: np.asarray(a)[index])  # noqa: E731
    theta, std, start, cov = pick(result.parameters), pick(result.std), pick(result.start), pick(result.covariance)
    units = ["rad" if _is_angle(n) else "m" for n in result.names]
    over, combos = undetermined(std, cov, result.box, result.names)
    with_prior = bool(np.any(result.prior_std > 0))
    share = lambda sd, ps: float(1.0 - (sd / ps) ** 2) if ps > 0 else None  # noqa: E731
    return {
        "status": int(pick(result.status)),
        "iterations": int(pick(result.iterations)),
        "measurements": int(pick(result.reachable).size),
        "usable_measurements": int(np.sum(pick(result.reachable))),
        "outlier_rows": (np.flatnonzero(pick(result.outliers)) + 1).tolist(),
        "outlier_ids": None if ids is None else [ids[i] for i in np.flatnonzero(pick(result.outliers))],
        "loss": "robust (Huber's, or as asked)" if bool(pick(result.robust)) else "linear",
        "prior": ("a Gaussian around the nominal, std per parameter in prior_std (the spec's sigma, or bound / sqrt(3)): "
                  "a maximum a posteriori fit; from_data is the share of the prior's variance the data removed"
                  if with_prior else None),
        "rms_before": _rms_dict(pick(result.rms_before)),
        "rms_after": _rms_dict(pick(result.rms_after)),
        "rms_after_other_rows": _rms_dict(_rms(pick(result.residuals)[None], (pick(result.reachable) & ~pick(result.outliers))[None],
                                               result.measurement)[0]),
        "parameters": [{"name": n, "unit": u, "value": float(v), "start": float(s0), "change": float(v - s0),
                        "std": float(sd) if f else None, "free": bool(f),
                        "prior_std": float(ps) if ps > 0 else None, "box": float(bx) if bx > 0 else None,
                        "from_data": share(sd, ps) if f else None}
                       for n, u, v, s0, sd, f, ps, bx in zip(result.names, units, theta, start, std, result.free,
                                                             result.prior_std, result.box)],
        "undetermined_parameters": over,
        "undetermined_combinations": combos,
        "identifiability": identifiability_report(result.identifiability),
    }


def _rms_dict(rms) -> dict:
    """``{"position_m", "angle_rad"}`` from an RMS pair ``(2,)`` (None where not a number)."""
    return {"position_m": _nan_none(rms[0]), "angle_rad": _nan_none(rms[1])}


def _nan_none(x):
    return None if not np.isfinite(x) else float(x)


def report_markdown(rep: dict) -> str:
    """``report.md`` from :func:`report`'s dictionary."""
    ident = rep["identifiability"]
    lines = ["# rpsjax calibration report", ""]
    lines += [f"Status {rep['status']} ({'converged' if rep['status'] == 0 else 'not converged'}) after "
              f"{rep['iterations']} iterations; {rep['usable_measurements']} of {rep['measurements']} measurements used; "
              f"{rep['loss']} loss" + (f"; {len(rep['outlier_rows'])} outlier(s), data rows from 1: " + ", ".join(
                  f"{r}" + (f" ({i})" if rep["outlier_ids"] else "") for r, i in zip(rep["outlier_rows"], rep["outlier_ids"] or rep["outlier_rows"]))
                  if rep["outlier_rows"] else "") + ".", ""]
    lines += [f"Prior: {rep['prior']}." if rep["prior"] else "No prior: a plain least-squares fit.", ""]
    if rep["undetermined_parameters"] or rep["undetermined_combinations"]:
        lines += ["## Warning: what these measurements do not determine", "",
                  "Standard deviation above the tolerance box "
                  + ("of the prior" if rep["prior"] else "(the paper's error box)") + ": "
                  + (", ".join(rep["undetermined_parameters"]) or "no single parameter") + ". Combinations:", ""]
        for cmb in rep["undetermined_combinations"]:
            lines.append(f"- std {cmb['std_in_boxes']:.3g} boxes: "
                         + " ".join(f"{t['coefficient']:+.2f} {t['parameter']}" for t in cmb["terms"]))
        lines += ["", "Do not rely on these values (commanding the machine with them may make it worse): plan "
                  "configurations with `rpsjax design-calibration`, measure more, or give a prior (`--prior`).", ""]
    lines += ["| RMS residual component | before | after |", "|---|---|---|",
              f"| position (mm) | {rep['rms_before']['position_m'] * 1e3:.4g} | {rep['rms_after']['position_m'] * 1e3:.4g} |"]
    if rep["rms_before"]["angle_rad"] is not None:
        lines.append(f"| angle (mrad) | {rep['rms_before']['angle_rad'] * 1e3:.4g} | {rep['rms_after']['angle_rad'] * 1e3:.4g} |")
    other = rep["rms_after_other_rows"]
    if rep["outlier_rows"] and other["position_m"] is not None:
        lines += ["", f"Without the outlier rows, after: position {other['position_m'] * 1e3:.4g} mm"
                  + (f", angle {other['angle_rad'] * 1e3:.4g} mrad" if other["angle_rad"] is not None else "") + "."]
    lines += ["", "## Parameters", "",
              "Values in mm and mrad (absolute values for r_b, r_p, alpha, beta; errors for zeta, kappa, gamma, dq); "
              "held parameters kept their starting values. From data: the share of the prior's variance the "
              "measurements removed (0 %: the value is the prior's).", "",
              "| parameter | value | start | change | std | prior std | from data | |", "|---|---|---|---|---|---|---|---|"]
    for p in rep["parameters"]:
        f = 1e3
        num = lambda x, fmt=".4g": "" if x is None else format(x * f, fmt)  # noqa: E731
        share = "" if p["from_data"] is None else f"{100 * p['from_data']:.0f} %"
        lines.append(f"| {p['name']} | {p['value'] * f:.6g} | {p['start'] * f:.6g} | {p['change'] * f:.4g} | {num(p['std'])} | "
                     f"{num(p['prior_std'])} | {share} | {'identified' if p['free'] else 'held'} |")
    lines += ["", "## Identifiability at the measured configurations (the data alone)", "",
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
