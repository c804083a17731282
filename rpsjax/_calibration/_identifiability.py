"""Identifiability: which parameters (and combinations) a set of configurations determines,
from the SVD and pivoted QR of the scaled identification Jacobian."""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from .. import _measurements as meas
from .._frames import Frames
from .._geometry import Geometry
from .._solve import fds
from .._tolerance import ToleranceSpec
from ._model import evaluate, length_scale, pack, parameter_names, parameter_scale, row_list, row_weights
from ._prior import free_mask_of, held_by, prior_precision, with_prior_rows

#: Singular values of the scaled identification Jacobian below this fraction of the largest
#: count as zero (the structural null directions sit at 1e-13 and below, see the identifiability page of the docs).
RANK_RTOL = 1e-8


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


def analyse(jac, names, scale, length, free=None) -> Identifiability:
    """Identifiability of a scaled Jacobian ``(M, P)`` (rows weighted, columns already scaled)."""
    names = tuple(names)
    cols = np.arange(len(names)) if free is None else np.flatnonzero(free)
    j = np.asarray(jac)[:, cols]
    _, s, vt = np.linalg.svd(j, full_matrices=True)
    s_full = np.zeros(len(cols))
    s_full[: len(s)] = s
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
    return Identifiability(
        tuple(sub_names) if free is not None else names,
        s_full,
        rank,
        RANK_RTOL,
        np.asarray(scale)[cols],
        length,
        null,
        null_dirs,
        subset,
        observability_indices(s_sub),
    )


def scaled_jacobian(q, geometry, frames, measurement, targets):
    """The weighted, column-scaled identification Jacobian ``(M, P)`` at ``q (N, 3)``, and the scaling."""
    k = 0 if targets is None else int(np.shape(targets)[0])
    names = parameter_names(measurement, k)
    length = length_scale(geometry)
    scale = parameter_scale(names, length)
    params = pack(geometry, frames, targets)[None]
    q = jnp.asarray(q, float)[None]
    # At the model's own readings (zero residual), where the orientation rows are the angular velocity.
    pose = fds(q, geometry).pose
    own = meas.kind(measurement).model(pose, frames, targets)
    _, jac, ok = evaluate(params, q, jnp.where(jnp.isfinite(own), own, 0.0), geometry, measurement, k)
    w = row_weights(measurement, None, length, k)
    jac = np.asarray(jac[0]) * w[:, None] * scale
    return jac.reshape(-1, len(names)), names, scale, length, np.asarray(ok[0])


def identifiability(
    q: ArrayLike,
    geometry: Geometry,
    frames: Frames | None = None,
    *,
    measurement: str | meas.Measurement = "pose",
    targets: ArrayLike | None = None,
    free: Sequence[str] | None = None,
    prior: ToleranceSpec | dict | None = None,
) -> Identifiability:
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
    jac, names, scale, length, ok = scaled_jacobian(q, geometry, frames, measurement, targets)
    if not np.all(ok):
        raise ValueError(f"configuration(s) {row_list(~ok)} (0-based) have no FDS solution for this geometry")
    prior_w = prior_precision(prior, names)
    mask = free_mask_of(free, names) if free is not None else (None if prior is None else ~held_by(prior_w))
    return analyse(with_prior_rows(jac, prior_w, scale), names, scale, length, mask)


def beyond_box(std, covariance, box) -> tuple:
    """The parameters checked (``box > 0``) ``(K,)``, which of them have a std beyond their box
    ``(..., K)`` bool, and the eigenvalues and vectors of the covariance in box units ``(..., K)``,
    ``(..., K, K)`` (a combination is undetermined where its eigenvalue exceeds 1).
    ``std (..., P)``, ``covariance (..., P, P)``, ``box (P,)``; leading axes: calibrations."""
    checked = np.flatnonzero(box > 0)
    scaled = covariance[..., checked[:, None], checked] / np.outer(box[checked], box[checked])
    val, vec_ = np.linalg.eigh(scaled)
    return checked, std[..., checked] > box[checked], val, vec_


def undetermined(std, covariance, box, names) -> tuple:
    """What the data do not determine to within the tolerance box: the parameters whose std
    exceeds their box, and the combinations (unit vectors in box units, largest first, with
    their std in boxes) whose std exceeds one box. One calibration: ``std (P,)``,
    ``covariance (P, P)``, ``box (P,)`` (0: not checked)."""
    names = tuple(names)
    checked, beyond, val, vec_ = beyond_box(std, covariance, box)
    over = [names[i] for i in checked[beyond]]
    combos = []
    for lam, v in sorted(zip(val, vec_.T), key=lambda t: -t[0]):
        if lam <= 1.0:
            break
        order = [k for k in np.argsort(-np.abs(v)) if abs(v[k]) > 0.1 * np.max(np.abs(v))]
        combos.append(
            {
                "std_in_boxes": float(np.sqrt(lam)),
                "terms": [{"parameter": names[checked[k]], "coefficient": float(v[k])} for k in order[:6]],
            }
        )
    return over, combos
