""":func:`calibrate`: the data checks, the start (frames from the data), the free parameters,
the (reweighted) fits and the posterior covariance."""

from __future__ import annotations

import functools
import warnings
from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from .. import _measurements as meas
from .._frames import Frames
from .._geometry import Geometry
from .._measurements import PLAUSIBLE_ANGLE, PLAUSIBLE_POSITION
from .._programs import jit
from .._tolerance import PAPER_SPEC, ToleranceSpec
from ._fit import FitData, FitState, fit_on
from ._identifiability import RANK_RTOL, Identifiability, analyse, beyond_box
from ._model import length_scale, pack, parameter_names, parameter_scale, row_list, row_weights, unpack
from ._prior import box_of_prior, free_mask_of, held_by, precision_of, prior_spec, std_of_prior, with_prior_rows

LOSSES = ("auto", "linear", "huber", "cauchy")


ROBUST_LOSSES = ("huber", "cauchy")


#: A measurement is flagged an outlier when a component exceeds this many standard deviations.
OUTLIER_SIGMAS = 4.0  # (3 would flag about 1 in 370 Gaussian components)


_HUBER_C, _CAUCHY_C = 1.345, 2.385


#: The smallest standard deviation an estimate from the residuals gives (m or rad): readings
#: that the model fits to rounding level (simulated, noise-free) are not weighted beyond it.
_SIGMA_FLOOR = 1e-12


def estimate_frames(
    model_pose: ArrayLike, measured: ArrayLike, *, measurement: str | meas.Measurement = "pose", targets: ArrayLike | None = None
) -> Frames:
    """Closed-form measurement frames from model poses ``(..., N, 6)`` and the readings (leading
    axes: independent calibrations; the Frames' leaves ``(..., 6)``).

    Pose readings (``M_n = B T_n P``, the AX = YB problem): the relative motions
    ``M_n M_0^-1 = B (T_n T_0^-1) B^-1`` give ``R_B`` by a rotation fit of their rotation
    vectors; ``R_P`` is the rotation mean of ``R_Tn^T R_B^T R_Mn``; both translations follow by
    linear least squares. Point readings: one rigid fit of all targets (``platform`` identity).
    """
    return meas.kind(measurement).estimate_frames(model_pose, measured, targets)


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
      measurement: the kind of reading, ``"pose"`` or ``"points"``.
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
            out.append(
                (
                    ~bad & (np.abs(angles) > PLAUSIBLE_ANGLE).any(-1),
                    "have an angle beyond 2 pi rad (degrees? the angles are in rad)",
                )
            )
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
            raise ValueError(f"measurement row(s) {row_list(rows)} (0-based, flattened) {what}")
    return q, measured


def _start(nominal, frames: Frames, targets, c):
    """``(C, P)`` start parameters: the nominal geometry, ``frames`` (one or ``(C, 6)`` leaves) and targets."""
    base = np.broadcast_to(np.asarray(frames.base, float), (c, 6))
    plat = np.broadcast_to(np.asarray(frames.platform, float), (c, 6))
    tg = None if targets is None else np.broadcast_to(targets, (c,) + np.shape(targets))
    return np.asarray(_packed(nominal, Frames(base, plat), tg))


#: :func:`pack` compiled: the start is one small program, not a dozen eager operations.
_packed = jit(pack)


@functools.partial(jit, static_argnames=("targets", "batch"))
def _identified_models(params, nominal, targets: int, batch: tuple):
    """The geometry, frames and targets (or None) of ``params (C, P)`` (:func:`unpack`), with the
    batch shape ``batch``."""
    g, fr, tg = unpack(params, nominal, targets)
    shaped = lambda a, tail: jnp.reshape(a, batch + tail)  # noqa: E731
    frames = Frames(shaped(fr.base, (6,)), shaped(fr.platform, (6,)))
    return jax.tree_util.tree_map(lambda a: shaped(a, (3,)), g), frames, None if tg is None else shaped(tg, (targets, 3))


def _triangular(jw, free_mask, extra, block: int = 128):
    """The triangular factor ``R (C, K, K)`` of the free columns of ``jw (C, M, P)`` with the
    diagonal rows ``extra (C, P)`` (or None) appended, and which calibrations leave a direction
    of them undetermined ``(C,)`` (a singular value of R, those of the columns, at or below the
    rank threshold). Factored ``block`` calibrations at a time in one reused buffer (a buffer
    for all of them is tens of megabytes of fresh pages, each written once)."""
    c, m, _ = jw.shape
    cols = np.flatnonzero(free_mask)
    k = len(cols)
    j = np.zeros((min(block, c), m + (0 if extra is None else k), k))  # the free columns, the rows below
    r = np.empty((c, k, k))
    for lo in range(0, c, block):
        n = min(block, c - lo)
        np.take(jw[lo : lo + n], cols, axis=2, out=j[:n, :m], mode="clip")
        if extra is not None:
            j[:n, m + np.arange(k), np.arange(k)] = extra[lo : lo + n, cols]
        r[lo : lo + n] = np.linalg.qr(j[:n], mode="r")
    sv = np.linalg.svd(r, compute_uv=False)
    return r, sv[:, -1] <= RANK_RTOL * sv[:, 0]


def _placed(blocks, free_mask, p):
    """``(C, P, P)``: ``blocks (C, K, K)`` in the free rows and columns, zero elsewhere."""
    out = np.zeros((blocks.shape[0], p, p))
    out[np.ix_(np.arange(blocks.shape[0]), free_mask, free_mask)] = blocks
    return out


def _spectral(r, f):
    """``V f(s, tol) V^T (C, K, K)`` from the SVD of the triangular factors ``r (C, K, K)``."""
    _, sv, vt = np.linalg.svd(r, full_matrices=False)
    return np.swapaxes(vt, 1, 2) @ (vt * f(sv, RANK_RTOL * sv[:, :1])[:, :, None])


def _null_projector(jw, free_mask, extra=None):
    """``(C, P, P)`` projector on the directions of the free columns that ``jw (C, M, P)`` (and
    the diagonal rows ``extra (C, P)``) do not determine: zero where they determine them all, the
    usual case, which needs the singular values only."""
    r, short = _triangular(jw, free_mask, extra)
    blocks = np.zeros(r.shape)
    if short.any():
        blocks[short] = _spectral(r[short], lambda s, t: (s <= t).astype(float))
    return _placed(blocks, free_mask, jw.shape[-1])


def _posterior_covariance(jw, free_mask, prior_rows, scale):
    """``(C, P, P)`` covariance of the free parameters from the weighted, scaled Jacobian and the
    prior's rows ``(C, P)`` (natural units; zero rows and columns for held parameters): ``R^-1
    R^-T`` where the columns are determined, the pseudo-inverse over the determined directions
    where they are not."""
    r, short = _triangular(jw, free_mask, prior_rows)
    blocks = np.empty(r.shape)
    if (~short).any():
        inv = np.linalg.inv(r[~short])  # (triangular: no pivoting, back substitution)
        blocks[~short] = inv @ np.swapaxes(inv, 1, 2)
    if short.any():
        inv2 = lambda s, t: np.where(s > t, 1.0 / np.where(s > 0, s, 1.0) ** 2, 0.0)  # noqa: E731
        blocks[short] = _spectral(r[short], inv2)
    return _placed(blocks, free_mask, jw.shape[-1]) * np.outer(scale, scale)


def _free_parameters(b: _Batch, free, prior, prior_w, start: FitState):
    """The free mask ``(P,)`` (given, or the identifiable subset of the data and the prior: a
    prior's parameters always are) and the data's own Identifiability, after checking that the
    measured values can determine them; a warning names free parameters that stay undetermined.
    Judged on the first calibration's weighted, scaled Jacobian at the start; ``prior_w (P,)``."""
    jw, reachable, m, names, scale, length = start.jw[0], start.sol.converged, b.shape[2], b.names, b.scale, b.length
    ident = analyse(jw, names, scale, length)
    if free is not None:
        free_mask = free_mask_of(free, names)
    else:
        held = held_by(prior_w) if prior is not None else np.zeros(len(names), bool)
        both = analyse(with_prior_rows(jw, prior_w, scale), names, scale, length, ~held)
        free_mask = np.array([nm in both.identifiable for nm in names])
    counts = reachable.sum(-1) * m
    few = counts.min() + int((prior_w * free_mask > 0).sum()) < free_mask.sum()
    if few or counts.min() <= ident.rank:
        what = (
            f"fewer than the {int(free_mask.sum())} free parameters"
            if few
            else f"no more than the {ident.rank} parameters they determine (nothing left to check the fit)"
        )
        raise ValueError(
            f"{int(counts.min())} measured values (from {int(reachable.sum(-1).min())} usable "
            f"measurements) are {what}; measure more configurations"
        )
    aug = np.concatenate([jw[:, free_mask], np.diag((prior_w * scale)[free_mask])], 0)
    sub = analyse(aug, [nm for nm, f in zip(names, free_mask) if f], scale[free_mask], length)
    if sub.rank < free_mask.sum():
        mixed = sorted({nm for d in sub.null_directions for nm, _ in d})
        warnings.warn(
            f"free parameter(s) {', '.join(mixed)} are not identifiable from these measurements; "
            "they are not moved along the undetermined direction(s)",
            stacklevel=3,
        )
    return free_mask, ident


class _Batch(NamedTuple):
    """What every fit of one :func:`calibrate` call shares: ``C`` calibrations of ``N``
    configurations, ``m`` components a reading, ``P`` parameters."""

    q: jax.Array  # (C, N, 3)
    measured: jax.Array  # (C, N, 6) or (C, N, K, 3)
    nominal: Geometry
    kind: meas.Measurement
    targets: int  # K
    names: tuple
    length: float  # L (m per rad)
    scale: np.ndarray  # (P,)
    w: np.ndarray  # (m,) 1 / sigma of each component (or 1 where sigma is estimated)
    prior_mean: np.ndarray  # (C, P)
    devices: tuple

    @property
    def shape(self):
        """``(C, N, m, P)``."""
        return self.q.shape[:2] + (len(self.w), len(self.names))

    def run(self, params, steps, reachable=None, sw=None, free_f=None, null=None, prior_w=None) -> FitState:
        """The jitted fit from ``params (C, P)`` (``steps = 0``: the model at ``params``, every row
        used, no weights but ``w``), as NumPy arrays."""
        c, n, m, p = self.shape
        host = (
            np.ones((c, n), bool) if reachable is None else np.asarray(reachable),
            np.broadcast_to(self.w, (c, n, m)) if sw is None else np.asarray(sw),
            self.scale,
            np.ones((c, p)) if free_f is None else np.asarray(free_f),
            np.zeros((c, p, p)) if null is None else np.asarray(null),
            self.prior_mean,
            np.zeros((c, p)) if prior_w is None else np.broadcast_to(prior_w, (c, p)),
            np.asarray(params),
        )
        # (the host's arrays in one transfer: a jnp.asarray or jnp.ones of each is a small program)
        *rest, start = jax.device_put(host)
        d = FitData(self.q, self.measured, self.nominal, *rest)
        out = fit_on(self.devices, start, d, steps, self.kind, self.targets)
        return jax.tree_util.tree_map(np.asarray, out)


def _batch(q, measured, nominal, frames, kind, targets, sigma, devices) -> tuple:
    """The checked readings as a :class:`_Batch` and the batch shape ``...`` of ``q``."""
    k = 0 if targets is None else len(targets)
    q, measured = _validate(q, measured, kind)
    batch, n = q.shape[:-2], q.shape[-2]
    qf = q.reshape((-1, n, 3))
    _check_variation(qf)
    mf = measured.reshape((qf.shape[0], n) + measured.shape[q.ndim - 1 :])
    names = parameter_names(kind, k)
    length = length_scale(nominal)
    mean = _start(nominal, frames or Frames.identity(), targets, qf.shape[0])  # the prior's: the nominal geometry
    w = row_weights(kind, sigma, length, k)
    scale = parameter_scale(names, length)
    q_dev, m_dev = jax.device_put((np.asarray(qf), np.asarray(mf)))
    return _Batch(q_dev, m_dev, nominal, kind, k, names, length, scale, w, mean, tuple(devices or ())), batch


def _starting_parameters(b: _Batch, frames: Frames | None, targets) -> np.ndarray:
    """``(C, P)``: the nominal geometry with ``frames``, or frames estimated from the nominal
    model's poses (:func:`estimate_frames`)."""
    c = b.shape[0]
    if frames is not None:
        return _start(b.nominal, frames, targets, c)
    sol0 = b.run(b.prior_mean, 0).sol
    return _start(b.nominal, b.kind.estimate_frames(sol0.pose, np.asarray(b.measured), targets, sol0.converged), targets, c)


def _identified(b: _Batch, params0, start: FitState, free_mask, prior_w, sigma, loss, max_steps):
    """The (reweighted) fits from ``params0``: with ``sigma`` None, first a fit to the data alone
    that estimates it. Returns the last FitState, which calibrations used a robust loss, the
    iterations ``(C,)`` and the rows' weights ``(C, 1, m)``."""
    c, n, m, p = b.shape
    reachable, jw0 = start.sol.converged, start.jw  # (rows of unreachable configurations are zero)
    prior_rows = np.broadcast_to(prior_w * b.scale, (c, p))
    free_f = np.broadcast_to(free_mask.astype(float), (c, p))
    inv_sigma = np.broadcast_to(b.w, (c, 1, m)).copy()  # per calibration: 1 / sigma of each component
    iterations, rescale = np.zeros(c, np.int32), None
    if sigma is None:  # estimate sigma per kind of component from a fit to the data alone
        out = b.run(params0, max_steps, reachable, np.broadcast_to(inv_sigma, (c, n, m)), free_f, _null_projector(jw0, free_mask))
        fitted = np.linalg.matrix_rank(jw0[0][:, free_mask], RANK_RTOL * np.linalg.norm(jw0[0][:, free_mask], 2))
        inv_sigma = 1.0 / _estimate_sigma(out.r, reachable, b.kind, loss != "linear", fitted)
        iterations = np.asarray(out.steps)
        rescale = lambda r: 1.0 / _estimate_sigma(r, reachable, b.kind, True, fitted)  # noqa: E731
    null_map = _null_projector(jw0, free_mask, prior_rows)
    fitter = lambda params, sw: b.run(params, max_steps, reachable, sw, free_f, null_map, prior_w)  # noqa: E731
    out, robust, its, inv_sigma = _reweighted_fits(fitter, params0, inv_sigma, reachable, loss, rescale)
    if loss == "auto" and robust.any():
        rows = [f"{row_list(_outliers(out.r[i], inv_sigma[i], reachable[i]), limit=None)}" for i in np.flatnonzero(robust)]
        warnings.warn(
            f"{int(robust.sum())} calibration(s) had measurements beyond {OUTLIER_SIGMAS:g} sigma "
            f"(0-based rows: {'; '.join(rows)}): refitted with the Huber loss (loss='linear' keeps them)",
            stacklevel=3,
        )
    return out, robust | (loss in ROBUST_LOSSES), iterations + its, inv_sigma


def _result(b: _Batch, batch, params0, start: FitState, out: FitState, fit_info, free_mask, prior, ident) -> Calibration:
    """The :class:`Calibration` of the final fits ``out`` (``fit_info``: :func:`_identified`'s
    robust flags, iterations and weights), reshaped to the batch shape ``batch``."""
    c, n, m, p = b.shape
    robust, iterations, inv_sigma = fit_info
    prior_std, box = std_of_prior(prior, b.names), box_of_prior(prior, b.names)
    reachable, r0, params, r = start.sol.converged, start.r, out.params, out.r
    sigma_used = np.full((c, 2), np.nan)  # (position, angle); points have no angles
    for i, g in enumerate(b.kind.groups(m)):
        sigma_used[:, i] = 1.0 / inv_sigma[:, 0, g.start]
    prior_rows = np.broadcast_to(precision_of(prior_std) * free_mask * b.scale, (c, p))
    cov = _posterior_covariance(out.jw, free_mask, prior_rows, b.scale)
    std = np.sqrt(np.maximum(np.diagonal(cov, axis1=-2, axis2=-1), 0.0))
    _warn_undetermined(std, cov, box, b.names, prior is not None)
    g, fr, tg = _identified_models(np.asarray(params), b.nominal, b.targets, tuple(batch))
    shape = lambda a, tail: np.asarray(a).reshape(batch + tail)  # noqa: E731
    return Calibration(
        names=b.names,
        geometry=g,
        frames=fr,
        targets=tg,
        parameters=shape(params, (p,)),
        start=shape(params0, (p,)),
        covariance=shape(cov, (p, p)),
        std=shape(std, (p,)),
        prior_std=np.where(free_mask, prior_std, 0.0),
        box=box,
        free=free_mask,
        sigma=shape(sigma_used, (2,)),
        robust=shape(robust, ()),
        rms_before=shape(rms_by_group(r0, reachable, b.kind), (2,)),
        rms_after=shape(rms_by_group(r, reachable, b.kind), (2,)),
        residuals=shape(r, (n, m)),
        residuals_before=shape(r0, (n, m)),
        outliers=shape(np.stack([_outliers(r[i], inv_sigma[i], reachable[i]) for i in range(c)]), (n,)),
        reachable=shape(reachable, (n,)),
        status=shape(out.status, ()),
        iterations=shape(iterations, ()),
        identifiability=ident,
        measurement=b.kind.name,
    )


def calibrate(
    q: ArrayLike,
    measured: ArrayLike,
    nominal: Geometry,
    frames: Frames | None = None,
    *,
    measurement: str | meas.Measurement = "pose",
    targets: ArrayLike | None = None,
    free: Sequence[str] | None = None,
    sigma: ArrayLike | None = None,
    prior: ToleranceSpec | dict | None = PAPER_SPEC,
    loss: str = "auto",
    max_steps: int = 100,
    devices: Sequence[jax.Device] | None = None,
) -> Calibration:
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
      devices: devices of this process to split the calibrations over (one compiled loop per
        device on its share; default: one device). A calibration's iterates depend on the batch
        it runs in at rounding level (XLA's vectorised arithmetic), so a split changes the
        result within its convergence tolerance, not beyond.
    """
    kind = meas.kind(measurement)
    if loss not in LOSSES:
        raise ValueError(f"loss must be one of {LOSSES}, got {loss!r}")
    targets = kind.checked_targets(targets)
    b, batch = _batch(q, measured, nominal, frames, kind, targets, sigma, devices)
    prior = prior_spec(prior)
    params0 = _starting_parameters(b, frames, targets)
    start = b.run(params0, 0)
    if start.sol.converged.sum(-1).min() < 1:
        raise ValueError("no configuration can be assembled by the starting model")
    # Free parameters and the directions neither the data nor the prior determine.
    prior_w = precision_of(std_of_prior(prior, b.names))
    free_mask, ident = _free_parameters(b, free, prior, prior_w, start)
    out, *fit_info = _identified(b, params0, start, free_mask, prior_w * free_mask, sigma, loss, max_steps)
    return _result(b, batch, params0, start, out, fit_info, free_mask, prior, ident)


def _outliers(r, inv_sigma, reachable):
    """``(N,)`` the usable measurements with a component beyond :data:`OUTLIER_SIGMAS` sigma."""
    return np.any(np.abs(r * inv_sigma) > OUTLIER_SIGMAS, -1) & reachable


def _reweighted_fits(fitter, params0, inv_sigma, reachable, loss, rescale=None, rounds: int = 8):
    """Fit, then for a robust loss reweight and refit until the weights settle (at most
    ``rounds`` fits). With ``"auto"``, the calibrations whose linear fit flags outliers start
    again from ``params0`` with the Huber loss. ``rescale(r) -> (C, 1, m)``, where sigma is
    estimated, gives the robust calibrations' weights afresh from each fit's residuals.
    Returns the last FitState, which calibrations used a robust loss ``(C,)``, the iterations
    taken ``(C,)`` and the final ``inv_sigma``."""
    c, n = reachable.shape
    robust = np.full(c, loss in ROBUST_LOSSES)
    kind = "huber" if loss == "auto" else loss
    robust_w = np.ones((c, n, inv_sigma.shape[-1]))
    params, its = params0, np.zeros(c, np.int32)
    for rnd in range(rounds):
        out = fitter(params, inv_sigma * np.sqrt(robust_w))
        params, its = out.params, its + out.steps
        if loss == "auto" and rnd == 0:
            robust = np.array([_outliers(out.r[i], inv_sigma[i], reachable[i]).any() for i in range(c)])
            params = np.where(robust[:, None], params0, params)
        if not robust.any():
            break
        new_inv_sigma = inv_sigma if rescale is None else np.where(robust[:, None, None], rescale(out.r), inv_sigma)
        new = np.where(robust[:, None, None], _robust_weights(kind, out.r * new_inv_sigma), 1.0)
        if rnd and np.max(np.abs(new - robust_w)) < 1e-6 and np.max(np.abs(new_inv_sigma / inv_sigma - 1)) < 1e-6:
            break
        robust_w, inv_sigma = new, new_inv_sigma
    return out, robust, its, inv_sigma


def _check_variation(q):
    """A ValueError when a calibration's configurations do not vary (the same legs in every row)."""
    for i in range(q.shape[0]):
        if np.ptp(q[i], 0).max() <= 1e-9 * (1.0 + np.abs(q[i]).max()):
            raise ValueError(
                f"the {q.shape[1]} configurations{'' if q.shape[0] == 1 else f' of calibration {i}'} have "
                "the same leg lengths; measure different configurations"
            )


def _warn_undetermined(std, cov, box, names, with_prior):
    """Warn about the parameters and combinations whose standard deviation exceeds their tolerance box."""
    if not np.any(box > 0):
        return
    checked, over, val, _ = beyond_box(std, cov, box)  # (as undetermined() judges them, all calibrations at once)
    combos = np.sum(val > 1.0, -1)  # (C,)
    hit = over.any(-1) | (combos > 0)
    if hit.any():
        which = [names[i] for i in checked[over.any(0)]]
        what = "the prior's box" if with_prior else "the paper's error box"
        warnings.warn(
            f"the data do not determine {', '.join(which) or 'any single parameter'} "
            f"({int(combos.sum())} combination(s) in all) to within {what} (in {int(hit.sum())} of {len(std)} calibration(s)): "
            "do not command the machine with them; plan configurations with `rpsjax design-calibration`, "
            "measure more, or give a prior",
            stacklevel=3,
        )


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


def rms_by_group(r, rows, measurement):
    """``(C, 2)`` RMS of the position and angle components (NaN for points) of the residuals
    ``r (C, N, m)`` in ``rows (C, N)``; NaN where a calibration has none."""
    kind, out = meas.kind(measurement), np.full((r.shape[0], 2), np.nan)
    for i in range(r.shape[0]):
        ri = r[i][rows[i]]
        if len(ri):
            out[i] = kind.rms(ri)
    return out
