"""Calibration studies: how accurate a calibrated model will be, before anyone measures.

Sample ``i`` is one manufactured manipulator measured by one instrument: its 22 errors are drawn
from the tolerance spec exactly as sample ``i`` of :func:`rpsjax.montecarlo` with the same seed
(:func:`rpsjax._monte_carlo.sample_errors`); the instrument's frames (unless given) and its noise
come from a second key per sample, ``fold_in(split(PRNGKey(seed))[1], i)``, so that the numbers
do not depend on the chunk size. The readings at the configurations ``q (N, 3)`` are simulated
(the true model's FDS, the instrument's frames, Gaussian noise), every sample of a chunk is
calibrated in one batch (:func:`rpsjax.calibrate`, with the known noise as ``sigma``), and the
identified model is compared with the true one at validation configurations ``(V, 3)``: what
the instrument would read there (position, m, and orientation error as a rotation vector, rad,
both in {W}) and the spherical joint centres in {W} (m).

It runs on the chunked-run machinery (:class:`rpsjax._runs.ChunkedRun`): running totals
only (memory flat in the sample count), checkpointed, resumable with identical numbers, with a
progress bar.
"""

from __future__ import annotations

import concurrent.futures
import functools
import os
import warnings
from collections.abc import Callable, Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from .. import _kinematics as kin
from .. import _measurements as meas
from .. import _monte_carlo as mc
from .. import _runs as runs
from .. import _tolerance as tol
from .._compensation import compensate
from .._files import json_text, write_text
from .._frames import INSTRUMENT_BOX, Frames, measure, pose_matrix
from .._geometry import NAMES, Geometry, add_errors, parameters
from .._lm import Status
from .._programs import jit, kept
from .._solve import fds, ids
from .._tolerance import ToleranceSpec
from ._calibrate import calibrate
from ._identifiability import RANK_RTOL, identifiability
from ._model import (
    by_rows,
    components,
    evaluate,
    length_scale,
    pack,
    parameter_names,
    parameter_scale,
    row_frames,
    row_geometry,
    row_weights,
    unpack,
)
from ._prior import prior_precision, prior_spec

#: The 15 signed validation errors: the reading's position (m) and rotation vector (rad) in
#: {W}, then the joint centres A_i in {W} (m).
COMPONENTS = ("x", "y", "z", "rx", "ry", "rz") + tuple(f"A{i}{c}" for i in (1, 2, 3) for c in "xyz")
#: Their 8 magnitudes: ``|dx| .. |drz|``, the position error ``|d(x, y, z)|`` and ``sum_i |dA_i|``.
QUANTITIES = ("x", "y", "z", "rx", "ry", "rz", "position", "joints")
#: The residual RMS after calibration: positions (m), angles (rad).
RMS = ("position", "angle")
#: The tool's error after compensation: height (m) and tool axis (unit vector), signed; their
#: magnitudes, the height error and the axis angle (rad).
COMPENSATED = ("z", "nx", "ny", "nz")
COMPENSATED_QUANTITIES = ("z", "axis")
#: The default validation grid, as tasks (z m, psi rad, theta rad) commanded by the nominal IDS.
VALIDATION_GRID = (np.linspace(1.7, 2.05, 3), np.radians(np.linspace(-12, 12, 5)), np.radians(np.linspace(-12, 12, 5)))


class CalibrationStudy(NamedTuple):
    """Distributions over the samples, per validation configuration ``V`` and per parameter ``P``.

    Validation errors (identified minus true, :data:`COMPONENTS`): ``mean (V, 15)``, ``cov (V,
    15, 15)``; magnitudes (:data:`QUANTITIES`): ``percentiles (4, V, 8)``, ``max (V, 8)``,
    ``hist``; ``count (V,)`` samples used there. ``linear_cov (V, 6, 6)``: the first-order
    covariance of the reading's error, from each calibration's parameter covariance, averaged.
    Parameters (identified minus true, natural units): ``parameter_mean``, ``parameter_cov``
    (``(P,)``, ``(P, P)``), ``parameter_percentiles (4, P)`` and ``parameter_max (P,)`` of
    ``|error|``, ``parameter_linear_cov (P, P)`` (the calibrations' reported covariance,
    averaged; zero for parameters not identified). Residual RMS after calibration (:data:`RMS`):
    ``rms_mean (2,)``, ``rms_percentiles (4, 2)``, ``rms_max (2,)``. ``status (N_STATUS,)``:
    calibrations per status code; ``used``: samples that count (calibration converged, every
    measured configuration reachable). After compensation (:data:`COMPENSATED`): the true
    machine's tool error when the reading at each validation configuration is commanded through
    the identified model (:func:`rpsjax.compensate`): ``compensated_mean (V, 4)`` and
    ``compensated_rms (V, 4)`` of the signed errors ``(dz, dn)`` (height m, tool axis ``n``
    unit vector), ``compensated_percentiles (4, V, 2)`` and ``compensated_max (V, 2)`` of
    ``|dz|`` and the axis angle (rad), ``compensated_linear_rms (V, 2)`` the first-order RMS of
    both from the calibrations' covariance (the model's error at the target, commanded away).
    """

    samples: int
    seed: int
    q: np.ndarray
    validation: np.ndarray
    validation_task: np.ndarray | None
    parameter_names: tuple
    free: np.ndarray
    used: int
    status: np.ndarray
    count: np.ndarray  # type: ignore[assignment]  # (a field named as tuple.count)
    mean: np.ndarray
    cov: np.ndarray
    linear_cov: np.ndarray
    max: np.ndarray
    percentiles: np.ndarray
    hist: np.ndarray
    parameter_mean: np.ndarray
    parameter_cov: np.ndarray
    parameter_linear_cov: np.ndarray
    parameter_max: np.ndarray
    parameter_percentiles: np.ndarray
    rms_mean: np.ndarray
    rms_percentiles: np.ndarray
    rms_max: np.ndarray
    compensated_mean: np.ndarray
    compensated_rms: np.ndarray
    compensated_percentiles: np.ndarray
    compensated_max: np.ndarray
    compensated_linear_rms: np.ndarray
    settings: dict

    @property
    def std(self) -> np.ndarray:
        """``(V, 15)`` the sampled standard deviations of the validation errors (the roots of ``cov``'s diagonal)."""
        return mc.standard_deviations(self.cov)

    @property
    def linear_std(self) -> np.ndarray:
        """The first-order standard deviations beside :attr:`std` (the roots of ``linear_cov``'s diagonal)."""
        return mc.standard_deviations(self.linear_cov)

    @property
    def kind(self) -> str:
        """``"calibrated"``: what the figures shared with Monte Carlo results label the errors."""
        return "calibrated"

    def _compensated_json(self, v: int) -> dict:
        q = lambda a: dict(zip(COMPENSATED_QUANTITIES, a.tolist()))  # noqa: E731
        return {
            "mean": dict(zip(COMPENSATED, self.compensated_mean[v].tolist())),
            "rms": q(self.compensated_rms[v]),
            "linear_rms": q(self.compensated_linear_rms[v]),
            "max": q(self.compensated_max[v]),
            "percentiles": {f"{p:g}": q(self.compensated_percentiles[k, v]) for k, p in enumerate(mc.PERCENTILES)},
        }

    def to_json(self) -> dict:
        """JSON-ready summary (floats round-trip exactly)."""
        rows = []
        for v in range(len(self.validation)):
            rows.append(
                {
                    "q": self.validation[v].tolist(),
                    **({"task": self.validation_task[v].tolist()} if self.validation_task is not None else {}),
                    "samples_used": int(self.count[v]),
                    **mc.place_json(self, v, COMPONENTS, QUANTITIES),  # linear_std: the reading's 6 only
                    "after_compensation": self._compensated_json(v),
                }
            )
        par = {
            n: {
                "mean": float(self.parameter_mean[k]),
                "std": float(np.sqrt(self.parameter_cov[k, k])),
                "linear_std": float(np.sqrt(self.parameter_linear_cov[k, k])),
                "identified": bool(self.free[k]),
                "max_abs": float(self.parameter_max[k]),
                "percentiles_abs": {f"{p:g}": float(self.parameter_percentiles[j, k]) for j, p in enumerate(mc.PERCENTILES)},
            }
            for k, n in enumerate(self.parameter_names)
        }
        return {
            "samples": self.samples,
            "seed": self.seed,
            "used": self.used,
            "calibration_status": {Status(s).name: int(self.status[s]) for s in range(mc.N_STATUS)},
            **self.settings,
            "units": {
                "q": "m",
                "task": "z in m, psi, theta in rad",
                "errors": "x, y, z, A_i, position, joints in m; rx, ry, rz (rotation vector in {W}) in rad",
                "parameters": "m for lengths, rad for angles",
                "rms": "position m, angle rad",
                "after_compensation": "z in m; nx, ny, nz of the tool axis (unit vector, ~rad); axis: its angle in rad",
            },
            "measured_q": self.q.tolist(),
            "components": list(COMPONENTS),
            "quantities": list(QUANTITIES),
            "residual_rms": {
                "mean": dict(zip(RMS, self.rms_mean.tolist())),
                "max": dict(zip(RMS, self.rms_max.tolist())),
                "percentiles": {f"{p:g}": dict(zip(RMS, self.rms_percentiles[k].tolist())) for k, p in enumerate(mc.PERCENTILES)},
            },
            "parameters": par,
            "validation": rows,
        }


def results_csv(result: CalibrationStudy) -> str:
    """One row per validation configuration: q, the task, samples used, mean / std / first-order
    std of the reading's errors, percentiles and maximum of every magnitude; every header names its unit."""
    unit = lambda n: "rad" if n in ("rx", "ry", "rz") else "m"  # noqa: E731
    cols = {f"q{i + 1}_m": result.validation[:, i] for i in range(3)}
    if result.validation_task is not None:
        cols.update({h: result.validation_task[:, i] for i, h in enumerate(("z_m", "psi_rad", "theta_rad"))})
    cols["samples_used"] = result.count
    for label, a, names in (
        ("mean", result.mean, COMPONENTS),
        ("std", result.std, COMPONENTS),
        ("linear_std", result.linear_std, COMPONENTS[:6]),
    ):
        cols.update({f"{label}_{n}_{unit(n)}": a[:, i] for i, n in enumerate(names)})
    for k, p in enumerate(mc.PERCENTILES):
        cols.update({f"p{p:g}_{n}_{unit(n)}": result.percentiles[k, :, i] for i, n in enumerate(QUANTITIES)})
    cols.update({f"max_{n}_{unit(n)}": result.max[:, i] for i, n in enumerate(QUANTITIES)})
    cunit = lambda n: "m" if n == "z" else "rad"  # noqa: E731
    for label, a in (
        ("rms", result.compensated_rms),
        ("linear_rms", result.compensated_linear_rms),
        ("p95", result.compensated_percentiles[list(mc.PERCENTILES).index(95)]),
        ("max", result.compensated_max),
    ):
        cols.update({f"compensated_{label}_{n}_{cunit(n)}": a[:, i] for i, n in enumerate(COMPENSATED_QUANTITIES)})
    lines = [",".join(cols)]
    for r in range(len(result.validation)):
        lines.append(",".join(str(int(v[r])) if k == "samples_used" else repr(float(v[r])) for k, v in cols.items()))
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------- one chunk


@functools.partial(jit, static_argnames=("n_meas",))
def _draws(key, index, bound, sigma, n_meas):
    """Per sample: errors ``(n, 22)``, frames ``(n, 6)`` twice (uniform in the instrument box)
    and standard normal noise draws ``(n, n_meas, 6)``."""
    delta = mc.sample_errors(key, index, bound, sigma)
    second = jax.random.split(key)[1]
    base_box, plat_box = (jnp.asarray(INSTRUMENT_BOX[k], bound.dtype) for k in ("base", "platform"))

    def one(i):
        kf, kn = jax.random.split(jax.random.fold_in(second, i))
        u = jax.random.uniform(kf, (12,), bound.dtype, -1.0, 1.0)
        return u[:6] * base_box, u[6:] * plat_box, jax.random.normal(kn, (n_meas, 6), bound.dtype)

    base, plat, z = jax.vmap(one)(index)
    return delta, base, plat, z


def _simulate(params, nominal, qb, z, noise, targets, measurement):
    """What an instrument reads for models ``params (n, P)`` at ``qb (n, N, 3)``, with noise
    ``noise * z`` (``z (n, N, 6)`` standard normal): readings ``(n, N, m)``, the joint centres
    in {W} ``(n, N, 9)`` and reachability ``(n, N)``, configuration by configuration (:func:`by_rows`)."""
    measurement = meas.kind(measurement)  # (one static value per kind: "pose" and POSE would compile twice)
    m = components(measurement, 0 if targets is None else len(targets))
    fn = lambda th, qq, zz: _simulate_rows(th, nominal, qq, zz, noise, targets, measurement)  # noqa: E731
    return by_rows(fn, params, (qb, z), ((m,), (9,), ()))


@kept(static_argnames=("measurement",))
def _simulate_rows(params, nominal, qb, z, noise, targets, measurement):
    sol = fds(qb, row_geometry(params, nominal))
    kind = meas.kind(measurement)
    out = kind.noisy(kind.model(sol.pose, row_frames(params), targets), z, noise)
    out = out.reshape(out.shape[:2] + (-1,))
    return jnp.where(sol.converged[..., None], out, 0.0), _world_joints(params, nominal, sol.pose), sol.converged


@jit
def _world_joints(params, nominal, pose):
    """The spherical joint centres in {W} ``(n, N, 9)`` (m) of the models ``params (n, P)`` at
    their poses ``(n, N, 6)``."""
    a = kin.spherical_joints(pose, row_geometry(params, nominal))  # (n, N, 3, 3)
    rot, t = pose_matrix(unpack(params, nominal)[1].base)
    return (jnp.einsum("nij,nvkj->nvki", rot, a) + t[:, None, None, :]).reshape(a.shape[:2] + (9,))


def _validation_errors(params, params_true, qv, nominal, measurement):
    """Identified minus true at ``qv (V, 3)``: ``(n, V, 15)``, both models reachable ``(n, V)``,
    and the reading's Jacobian ``(n, V, 6, P)`` for the first-order prediction. A point
    instrument's calibration is validated on {O'} (its platform frame is {O'})."""
    n = params.shape[0]
    qb = jnp.broadcast_to(jnp.asarray(qv), (n,) + qv.shape)
    params, params_true = (jnp.asarray(a)[:, :34] for a in (params, params_true))
    zero = jnp.zeros(qb.shape[:2] + (6,), params.dtype)
    reading, joints_t, ok_t = _simulate(params_true, nominal, qb, zero, jnp.zeros(2), None, "pose")
    r, jac, ok, pose = evaluate(params, qb, reading, nominal, "pose", 0, poses=True)
    both = ok & ok_t
    e = jnp.concatenate([r, _world_joints(params, nominal, pose) - joints_t], -1)
    return jnp.where(both[..., None], e, 0.0), both, jac, reading


def _tool_axis(psi, theta):
    """The tool's z axis ``R e_z`` in {W} from the angles of its pose (3 arrays)."""
    return jnp.sin(theta) * jnp.cos(psi), -jnp.sin(psi), jnp.cos(theta) * jnp.cos(psi)


def _compensated_errors(params, params_true, reading, nominal):
    """The true machine's tool error after compensation: the targets are its own noise-free
    readings ``reading (n, V, 6)`` at the validation configurations, commanded through the
    identified model ``params (n, P)``; the true machine's FDS at the commands, read by its
    instrument. Signed ``(dz, dn) (n, V, 4)``, magnitudes ``(|dz|, axis angle) (n, V, 2)``, and
    where both solves succeeded ``(n, V)``."""
    g, fr, g_t, fr_t = _per_sample_models(jnp.asarray(params), jnp.asarray(params_true), nominal)
    target = jnp.asarray(reading)[..., 2:5]
    c = compensate(target, g, fr)
    sol = fds(c.q, g_t)
    return _landing_errors(sol.pose, fr_t, target, (c.status == Status.CONVERGED) & sol.converged)


@jit
def _per_sample_models(params, params_true, nominal):
    """The identified and the true geometry and frames of ``params``, ``params_true (n, P)``,
    each leaf ``(n, 1, ...)`` (one per sample, over the validation configurations)."""
    return row_geometry(params, nominal), row_frames(params), row_geometry(params_true, nominal), row_frames(params_true)


@jit
def _landing_errors(pose, frames, target, ok):
    """Where the true machine's tool landed (its FDS ``pose (n, V, 6)`` read by its instrument
    ``frames``) against ``target (n, V, 3)``: signed ``(dz, dn)``, magnitudes ``(|dz|, axis
    angle)``, both zero where not ``ok (n, V)``, and ``ok``."""
    landed = measure(pose, frames)
    dn = [a - b for a, b in zip(_tool_axis(landed[..., 3], landed[..., 4]), _tool_axis(target[..., 1], target[..., 2]))]
    e = jnp.stack([landed[..., 2] - target[..., 0], *dn], -1)
    angle = 2.0 * jnp.arcsin(jnp.minimum(0.5 * jnp.sqrt(dn[0] ** 2 + dn[1] ** 2 + dn[2] ** 2), 1.0))
    return jnp.where(ok[..., None], e, 0.0), jnp.where(ok[..., None], jnp.stack([jnp.abs(e[..., 0]), angle], -1), 0.0), ok


def _compensated_linear(s, reading):
    """Per sample and validation configuration, the first-order mean squares of ``(dz, |dn|)``
    ``(n, V, 2)``: the model's error at the target ``e`` (covariance ``s = J C J^T``, ``(n, V, 6,
    6)``) is what the compensation leaves, ``dz = -e_z`` and ``dn = n x omega``."""
    n = np.stack([np.asarray(a) for a in _tool_axis(reading[..., 3], reading[..., 4])], -1)  # (n, V, 3)
    cross = np.zeros(n.shape + (3,))  # [n]x
    cross[..., 0, 1], cross[..., 0, 2], cross[..., 1, 2] = -n[..., 2], n[..., 1], -n[..., 0]
    cross -= np.swapaxes(cross, -1, -2)
    axis = np.einsum("nvij,nvjk,nvik->nv", cross, s[..., 3:6, 3:6], cross)
    return np.stack([s[..., 2, 2], axis], -1)


_moments = jit(mc.moment_stats)
_magnitudes = jit(mc.magnitudes)


def _equivalent_truth(params_true, params0, qb, readings, nominal, measurement, n_targets, held, prior_w):
    """The true parameters ``(n, P)`` moved along the directions the measurements (and the
    prior's rows, ``prior_w (P,)`` 1 / std) cannot see until the ``held`` ones (not identified)
    are at their nominal values: what a perfect calibration of the free parameters returns, and
    what their errors are measured against.

    The null directions come from each sample's identification Jacobian at ``params0``, the
    nominal geometry with its true frames (first order: exact up to products of errors).
    """
    if not held.any():
        return params_true
    n = params_true.shape[0]
    names = parameter_names(measurement, n_targets)
    # The Jacobian at the samples' own readings (residuals of the order of the errors: the
    # null directions to first order, which is all this needs).
    _, jac, _ = evaluate(jnp.asarray(params0), qb, jnp.asarray(readings), nominal, measurement, n_targets)
    length = length_scale(nominal)
    scale = parameter_scale(names, length)
    j = (np.asarray(jac) * row_weights(measurement, None, length, n_targets)[:, None] * scale).reshape(n, -1, len(names))
    rows = np.diag(prior_w * scale)[prior_w > 0]
    j = np.concatenate([j, np.broadcast_to(rows, (n,) + rows.shape)], 1)
    # (the SVD of the triangular factor: the same singular values and right vectors, a P x P problem)
    sv, vt = np.linalg.svd(np.linalg.qr(j, mode="r"))[1:]
    rank = np.sum(sv > RANK_RTOL * sv[:, :1], -1)
    out = np.array(params_true)
    for i in range(n):
        null = vt[i, rank[i] :].T  # (P, P - rank) in scaled units
        d = (params_true[i] - params0[i]) / scale
        c = np.linalg.lstsq(null[held], -d[held], rcond=None)[0]
        out[i] = params_true[i] + (null @ c) * scale
    return out


def _empty(v, p):
    out = {f"v_{k}": a for k, a in mc.empty_totals(v).items()}
    out.update({f"p_{k}": a for k, a in mc.empty_totals(1, p, p).items()})
    out.update({f"r_{k}": a for k, a in mc.empty_totals(1, 2, 2).items()})
    out.update({f"c_{k}": a for k, a in mc.empty_totals(v, len(COMPENSATED), len(COMPENSATED_QUANTITIES)).items()})
    out.update(lin_v=np.zeros((v, 6, 6)), lin_p=np.zeros((p, p)), lin_c=np.zeros((v, 2)), lin_n=np.zeros((), np.int64))
    return out


def _fold(totals, prefix, part):
    sub = {k[len(prefix) :]: a for k, a in totals.items() if k.startswith(prefix)}
    mc.combine(sub, {k: np.asarray(a[0]) for k, a in part.items()})
    totals.update({prefix + k: a for k, a in sub.items()})


# ---------------------------------------------------------------------------- the study


def _checked_arguments(spec, nominal, q, noise, samples, measurement, targets):
    """``q (N, 3)``, ``noise (2,)`` and ``targets`` as arrays, after a one-line ValueError for any bad argument."""
    if not isinstance(spec, tol.ToleranceSpec):
        raise ValueError(f"spec must be a ToleranceSpec, got {type(spec).__name__}")
    if not isinstance(nominal, Geometry) or nominal.batch_shape != ():
        raise ValueError("nominal must be one rpsjax.Geometry (batch shape ())")
    kind = meas.kind(measurement)
    if not isinstance(samples, (int, np.integer)) or samples < 1 or samples >= 2**31:
        raise ValueError(f"samples must be an integer in [1, 2**31), got {samples!r}")
    q = np.asarray(q, np.float64)
    if q.ndim != 2 or q.shape[1] != 3 or not np.all(np.isfinite(q)):
        raise ValueError(f"q must be finite with shape (N, 3), got {q.shape}")
    noise = np.broadcast_to(np.asarray(noise, np.float64), (2,)).copy()
    needed = noise[: kind.sigma_count]
    if not np.all(np.isfinite(noise)) or np.any(needed <= 0):
        raise ValueError(f"noise must be positive standard deviations (position m, angle rad), got {noise.tolist()}")
    return q, noise, kind.checked_targets(targets)


def _validation_set(validation, nominal):
    """The validation leg variables ``(V, 3)`` and their tasks (None when given as legs)."""
    task = None
    if validation is None:
        task = mc.workspace_grid(*VALIDATION_GRID)
        validation = np.asarray(ids(task, nominal).q)
    validation = np.asarray(validation, np.float64)
    if validation.ndim != 2 or validation.shape[1] != 3 or not np.all(np.isfinite(validation)):
        raise ValueError(f"validation must be finite with shape (V, 3), got {validation.shape}")
    return validation, task


def _study_result(totals, samples, seed, q, validation, task, names, free_mask, settings) -> CalibrationStudy:
    """The statistics of a finished run's running totals."""
    t = {pre: {k[len(pre) :]: a for k, a in totals.items() if k.startswith(pre)} for pre in ("v_", "p_", "r_", "c_")}
    mean, cov = mc.covariance(t["v_"])
    p_mean, p_cov = mc.covariance(t["p_"])
    r_mean, _ = mc.covariance(t["r_"])
    n_lin = max(int(totals["lin_n"]), 1)
    c_mean, c_cov = mc.covariance(t["c_"])
    c_sq = c_mean**2 + np.diagonal(c_cov, axis1=-2, axis2=-1)  # mean squares of dz, dnx, dny, dnz
    c_rms = np.sqrt(np.stack([c_sq[:, 0], c_sq[:, 1:].sum(-1)], -1))
    return CalibrationStudy(
        samples=int(samples),
        seed=int(seed),
        q=q,
        validation=validation,
        validation_task=task,
        parameter_names=names,
        free=free_mask,
        used=int(t["p_"]["count"][0]),
        status=t["p_"]["status"][0],
        count=t["v_"]["count"],
        mean=mean,
        cov=cov,
        linear_cov=totals["lin_v"] / n_lin,
        max=t["v_"]["max"],
        percentiles=mc.percentiles(t["v_"]["hist"], t["v_"]["count"], t["v_"]["max"]),
        hist=t["v_"]["hist"],
        parameter_mean=p_mean[0],
        parameter_cov=p_cov[0],
        parameter_linear_cov=totals["lin_p"] / n_lin,
        parameter_max=t["p_"]["max"][0],
        parameter_percentiles=mc.percentiles(t["p_"]["hist"], t["p_"]["count"], t["p_"]["max"])[:, 0],
        rms_mean=r_mean[0],
        rms_percentiles=mc.percentiles(t["r_"]["hist"], t["r_"]["count"], t["r_"]["max"])[:, 0],
        rms_max=t["r_"]["max"][0],
        compensated_mean=c_mean,
        compensated_rms=c_rms,
        compensated_percentiles=mc.percentiles(t["c_"]["hist"], t["c_"]["count"], t["c_"]["max"]),
        compensated_max=t["c_"]["max"],
        compensated_linear_rms=np.sqrt(totals["lin_c"] / n_lin),
        settings=settings,
    )


class _Fitted(NamedTuple):
    """What a study keeps of a chunk's calibrations (gathered from every process)."""

    parameters: np.ndarray
    status: np.ndarray
    rms_after: np.ndarray
    covariance: np.ndarray


def _first_devices() -> list:
    """The first device of every process, in process order."""
    first: dict = {}
    for d in jax.devices():
        first.setdefault(d.process_index, d)
    return [first[p] for p in sorted(first)]


def _share(devices, chunk: int):
    """This process's rows of a chunk split equally over ``devices`` (whose processes' devices
    must be contiguous, in process order, as ``jax.devices()`` lists them) and its devices."""
    owners = [d.process_index for d in devices]
    if owners != sorted(owners):
        raise ValueError("devices must list each process's devices together, in process order")
    per = chunk // len(devices)
    mine = [i for i, o in enumerate(owners) if o == jax.process_index()]
    if not mine:
        raise ValueError("devices include none of this process's devices")
    return slice(mine[0] * per, (mine[-1] + 1) * per), tuple(devices[i] for i in mine)


class _Plan(NamedTuple):
    """What every chunk of a calibration study shares (``P`` parameters, ``N`` configurations)."""

    spec: ToleranceSpec
    nominal: Geometry
    q: np.ndarray  # (N, 3) m
    noise: np.ndarray  # (position m, angle rad)
    kind: meas.Measurement
    targets: np.ndarray | None  # (K, 3) m
    frames: Frames | None
    free_names: tuple
    free_mask: np.ndarray  # (P,) bool
    prior: ToleranceSpec | None
    names: tuple
    validation: np.ndarray  # (V, 3)
    samples: int
    chunk: int
    rows: slice  # this process's rows of a chunk
    local: tuple  # its devices
    max_steps: int
    gather: Callable  # (arrays) -> the arrays of every process, concatenated

    @property
    def configurations(self) -> np.ndarray:
        """``(chunk, N, 3)`` m: every sample measured at the same configurations (a view of ``q``)."""
        return np.broadcast_to(self.q, (self.chunk,) + self.q.shape)

    @property
    def n_targets(self) -> int:
        return 0 if self.targets is None else len(self.targets)


_LABEL = "rpsjax calibration-study"


def _plan(spec, nominal, q, noise, measurement, targets, frames, free, prior, validation, samples, chunk, devices, max_steps):
    """The :class:`_Plan` of a study's checked arguments (``free`` None: the identifiable subset
    at the nominal; ``chunk`` None: 256, rounded up to the device count)."""
    devices = tuple(_first_devices() if devices is None else devices)
    chunk = runs.chunk_size(chunk or None, 256, samples, len(devices))
    names = parameter_names(measurement, 0 if targets is None else len(targets))
    ident = identifiability(q, nominal, frames, measurement=measurement, targets=targets, prior=prior)
    free_names = ident.identifiable if free is None else tuple(free)
    rows, local = _share(devices, chunk)
    free_mask = np.array([n in free_names for n in names])
    kind = meas.kind(measurement)
    return _Plan(spec, nominal, q, noise, kind, targets, frames, free_names, free_mask, prior, names, validation, samples, chunk,
                 rows, local, max_steps, runs.gather_function())  # fmt: skip


def _settings(plan: _Plan) -> dict:
    """The settings a study's results record."""
    return {
        "spec": plan.spec.to_dict(),
        "nominal": plan.nominal.to_dict(),
        "noise": plan.noise.tolist(),
        "measurement": plan.kind.name,
        "frames": "random per sample" if plan.frames is None else plan.frames.to_dict(),
        "free": list(plan.free_names),
        "chunk": plan.chunk,
        "max_steps": int(plan.max_steps),
        "rpsjax_version": runs.version(),
    }


def _config(plan: _Plan, seed: int) -> dict:
    """What a checkpoint must match to be resumed."""
    return {
        "q": plan.q.tolist(),
        "validation": plan.validation.tolist(),
        "noise": plan.noise.tolist(),
        "measurement": plan.kind.name,
        "samples": int(plan.samples),
        "seed": int(seed),
        "chunk": plan.chunk,
        "bound": plan.spec.bound.tolist(),
        "sigma": plan.spec.sigma.tolist(),
        "nominal": plan.nominal.to_dict(),
        "free": list(plan.free_names),
        "frames": None if plan.frames is None else plan.frames.to_dict(),
        "max_steps": int(plan.max_steps),
        "prior": None if plan.prior is None else plan.prior.to_dict(),
        "targets": None if plan.targets is None else plan.targets.tolist(),
        "bins": [mc.LOG_LO, mc.LOG_HI, mc.BINS_PER_DECADE],
    }


def _chunk_readings(plan: _Plan, key, i):
    """Chunk ``i``'s samples: which are real ``(chunk,)``, the true and the nominal parameters
    ``(chunk, P)`` (the nominal geometry, measured by the sample's instrument), the readings
    ``(chunk, N, ...)`` and where the true model assembles ``(chunk, N)``."""
    chunk, n_targets, tg = plan.chunk, plan.n_targets, None if plan.targets is None else jnp.asarray(plan.targets)
    index = i * chunk + jnp.arange(chunk, dtype=jnp.int32)
    delta, base, plat, z = _draws(key, index, jnp.asarray(plan.spec.bound), jnp.asarray(plan.spec.sigma), len(plan.q))
    if plan.frames is not None:
        base = jnp.broadcast_to(jnp.asarray(plan.frames.base, base.dtype), base.shape)
        plat = jnp.broadcast_to(jnp.asarray(plan.frames.platform, plat.dtype), plat.shape)
    all_tg = None if tg is None else jnp.broadcast_to(tg, (chunk, n_targets, 3))
    true_params = np.asarray(pack(add_errors(plan.nominal, delta), Frames(base, plat), all_tg))
    nominal_params = true_params.copy()
    nominal_params[:, : len(NAMES)] = np.asarray(parameters(plan.nominal))
    qb, noise = jnp.asarray(plan.configurations), jnp.asarray(plan.noise)
    readings, _, reach = (np.asarray(a) for a in _simulate(jnp.asarray(true_params), plan.nominal, qb, z, noise, tg, plan.kind))
    if not reach.all():  # the true model cannot assemble there: the nominal's readings, the sample is dropped
        model, _, _ = _simulate(jnp.asarray(nominal_params), plan.nominal, qb, jnp.zeros_like(z), noise, tg, plan.kind)
        readings = np.where(reach[..., None], readings, np.asarray(model))
    readings = readings.reshape(readings.shape[:2] + plan.kind.reading_shape(n_targets))
    return np.asarray(index < plan.samples), true_params, nominal_params, readings, reach


def _calibrated(plan: _Plan, readings) -> _Fitted:
    """This process's share of a chunk calibrated, the results of every process gathered."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = calibrate(
            plan.configurations[plan.rows],
            readings[plan.rows],
            plan.nominal,
            plan.frames,
            measurement=plan.kind,
            targets=plan.targets,
            free=plan.free_names,
            sigma=plan.noise[: plan.kind.sigma_count],
            prior=plan.prior,
            loss="linear",
            max_steps=plan.max_steps,
            devices=plan.local,
        )
    return _Fitted(*(np.asarray(a) for a in plan.gather((res.parameters, res.status, res.rms_after, res.covariance))))


def _simulated_and_calibrated(plan: _Plan, key, i) -> tuple:
    """Chunk ``i``'s samples simulated from the study's random ``key`` (:func:`_chunk_readings`)
    and calibrated (:func:`_calibrated`)."""
    readings = _chunk_readings(plan, key, i)
    return readings, _calibrated(plan, readings[3])


def _collect(plan: _Plan, totals: dict, chunk_readings: tuple, res: _Fitted) -> None:
    """Validate a chunk's calibrations ``res`` of its samples ``chunk_readings``, folding its
    moments into ``totals``."""
    valid, true_params, nominal_params, readings, reach = chunk_readings
    status, chunk, ok = res.status, plan.chunk, jnp.asarray(valid)
    used = valid & (status == Status.CONVERGED) & reach.all(-1)
    no_codes = jnp.zeros((chunk, 1), jnp.int32)
    e, both, jac, reading = _validation_errors(res.parameters, true_params, plan.validation, plan.nominal, plan.kind)
    w = jnp.asarray(used)[:, None] & both
    _fold(totals, "v_", _moments(e, _magnitudes(e), w, jnp.zeros(w.shape, jnp.int32), ok))
    ec, mags, ok_c = _compensated_errors(res.parameters, true_params, reading, plan.nominal)
    _fold(totals, "c_", _moments(ec, mags, w & ok_c, jnp.zeros(w.shape, jnp.int32), ok))
    precision = prior_precision(plan.prior, plan.names) * plan.free_mask
    qb, n_targets = jnp.asarray(plan.configurations), plan.n_targets
    reference = _equivalent_truth(
        true_params, nominal_params, qb, readings, plan.nominal, plan.kind, n_targets, ~plan.free_mask, precision
    )
    dp = jnp.asarray(res.parameters - reference)[:, None, :]
    _fold(totals, "p_", _moments(dp, jnp.abs(dp), jnp.asarray(used)[:, None], jnp.asarray(status)[:, None], ok))
    rms = jnp.asarray(np.nan_to_num(res.rms_after)[:, None, :])
    _fold(totals, "r_", _moments(rms, rms, jnp.asarray(used)[:, None], no_codes, ok))
    cov = res.covariance[used]
    jv, cv = np.asarray(jac)[used][..., :34], cov[:, :34, :34]  # the geometry and frames (not targets)
    reading_cov = (jv @ cv[:, None]) @ np.swapaxes(jv, -1, -2)  # per sample: the reading's first-order covariance
    totals["lin_v"] = totals["lin_v"] + reading_cov.sum(0)
    totals["lin_p"] = totals["lin_p"] + cov.sum(0)
    totals["lin_c"] = totals["lin_c"] + _compensated_linear(reading_cov, np.asarray(reading)[used]).sum(0)
    totals["lin_n"] = totals["lin_n"] + int(used.sum())


def calibration_study(
    spec: tol.ToleranceSpec,
    nominal: Geometry,
    q: ArrayLike,
    *,
    noise: ArrayLike,
    samples: int,
    measurement: str | meas.Measurement = "pose",
    seed: int = 0,
    validation: ArrayLike | None = None,
    frames: Frames | None = None,
    targets: ArrayLike | None = None,
    free: Sequence[str] | None = None,
    max_steps: int = 100,
    prior: ToleranceSpec | dict | None = tol.PAPER_SPEC,
    run: runs.RunSettings | None = None,
) -> CalibrationStudy:
    """Calibrate ``samples`` simulated manipulators and measure how good the identified models are.

    Args:
      spec: the tolerances the true manipulators are drawn from (as for :func:`rpsjax.montecarlo`).
      nominal: the nominal manipulator (the calibrations start from it).
      q: ``(N, 3)`` the configurations to measure (m).
      noise: the instrument's standard deviations ``(position m, angle rad)`` (points: position).
      samples: manipulators to draw; seed: the random seed.
      measurement: ``"pose"`` or ``"points"`` (then ``targets (K, 3)`` in {O'}, m).
      validation: ``(V, 3)`` leg variables to validate at (default: the nominal IDS of the task
        grid :data:`VALIDATION_GRID`, 75 configurations).
      frames: the instrument's frames, the same for every sample (default: random per sample in
        :data:`rpsjax._frames.INSTRUMENT_BOX`; the calibrations estimate them from the data).
      free: parameters to identify (default: the identifiable subset at the nominal, of the
        measurements and the prior).
      max_steps: Levenberg iterations per calibration.
      run: where the study goes and how it runs (:class:`rpsjax.RunSettings`: the folder for
        ``state.npz`` and ``results.json``, resume, overwrite, progress, checkpoints). Its
        ``chunk``: calibrations per batch (default 256, rounded up to the device count). Its
        ``devices``: the devices to split each chunk's calibrations over, each process's
        together in process order (default: the first device of every process): each process
        calibrates its devices' share, the results are gathered to every process, and process
        0 writes. A calibration's iterates depend on its batch at rounding level, so another
        split changes the numbers within the fits' convergence (``jax.devices()`` uses every
        device).

      prior: the calibrations' prior, as for :func:`rpsjax.calibrate` (default, as there, the
        paper's error box; None: plain least squares). The first-order covariance the study
        reports beside the sampled spread is the mean of what the calibrations report (with a
        prior, the posterior): it matches the spread where the prior's std is the spec's.

    Each sample is fitted with the linear loss (the simulated readings have no outliers). The
    next chunk is simulated and calibrated in a second thread while a chunk is validated (JAX's
    thread-local settings, such as a ``jax.default_device`` context, do not reach it: use
    ``run.devices``).
    """
    prior = prior_spec(prior)
    q, noise, targets = _checked_arguments(spec, nominal, q, noise, samples, measurement, targets)
    run = runs.run_settings(run)
    validation, task = _validation_set(validation, nominal)
    plan = _plan(
        spec, nominal, q, noise, measurement, targets, frames, free, prior, validation, samples, run.chunk, run.devices, max_steps
    )
    blank, config = _empty(len(validation), len(plan.names)), _config(plan, seed)
    state = runs.ChunkedRun(run, config, blank, samples=samples, chunk=plan.chunk, label=_LABEL)
    key = jax.random.PRNGKey(seed)
    # The next chunk is simulated and calibrated in a second thread while this one is validated:
    # the calibration loop leaves part of the CPU idle, and so does the host's share of the validation.
    pool = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="rpsjax-study")
    try:
        start = lambda i: pool.submit(_simulated_and_calibrated, plan, key, i)  # noqa: E731
        totals = state.run(start, lambda i, started: _collect(plan, state.totals, *started.result()))
    finally:
        pool.shutdown(cancel_futures=True)
    result = _study_result(totals, samples, seed, q, validation, task, plan.names, plan.free_mask, _settings(plan))
    if run.out and state.writer:
        write_text(os.path.join(run.out, runs.RESULTS_FILE), json_text(result.to_json(), indent=1))
    return result
