"""Choosing the configurations to measure: maximise an observability index of the identification
Jacobian by gradient ascent, through the implicit derivatives of the FDS (and IDS).

The index is a function of the singular values of the weighted, column-scaled identification
Jacobian of the identifiable parameters (as :func:`rpsjax.identifiability` computes it, at the
nominal geometry): ``noise_amplification`` (``s_min^2 / s_max``, Nahvi and Hollerbach's O4),
``product`` (``(prod s)^(1/P)``, D-optimal), ``min_singular`` (E-optimal) or ``condition``
(``s_max / s_min``, minimised). Every start is a set of ``n`` configurations; all starts climb
at once (one batch), by projected Adam (optax) in coordinates scaled to the bounds.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.typing import ArrayLike

from .. import _measurements as meas
from .._frames import Frames
from .._geometry import STROKE, Geometry
from .._programs import kept
from .._solve import fds, ids
from ._identifiability import identifiability
from ._model import components, evaluate, length_scale, pack, parameter_names, parameter_scale, row_weights

INDICES = ("noise_amplification", "product", "min_singular", "condition")
#: Default leg strokes (m) of the paper's manipulator, where it has its working mode.
DEFAULT_STROKE = STROKE
TASK_KEYS = ("z", "psi", "theta")


class Design(NamedTuple):
    """A designed set of configurations.

    ``q (n, 3)`` the configurations (m); ``task (n, 3)`` their ``(z, psi, theta)`` (m, rad) with
    task bounds, else None; ``index``: the index reached (the best start); ``indices``: all four
    indices of the design (:func:`rpsjax._calibration.observability_indices`); ``start_index`` and
    ``final_index`` ``(starts,)``: per start, and ``start_q (starts, n, 3)`` the starting sets;
    ``history (steps + 1, starts)``: the best index of each start so far; ``free``: the
    parameters the index is about.
    """

    q: np.ndarray
    start_q: np.ndarray
    task: np.ndarray | None
    index_name: str
    index: float  # type: ignore[assignment]  # (a field named as tuple.index)
    indices: dict
    start_index: np.ndarray
    final_index: np.ndarray
    history: np.ndarray
    free: tuple


def _log_index(s, name):
    """The log of the index to maximise, from singular values ``(..., P)`` sorted largest first."""
    log = jnp.log(s)
    if name == "noise_amplification":
        return 2 * log[..., -1] - log[..., 0]
    if name == "product":
        return jnp.mean(log, -1)
    if name == "min_singular":
        return log[..., -1]
    return log[..., -1] - log[..., 0]  # condition, minimised: maximise its inverse


def index_value(log_index, name):
    """The index itself from :func:`_log_index`'s value (``condition``: ``s_max / s_min``)."""
    return np.exp(-log_index) if name == "condition" else np.exp(log_index)


class _Held(NamedTuple):
    """What a design's index depends on besides the configurations."""

    lo: jax.Array  # (3,) lower bounds: leg strokes (m), or z (m), psi, theta (rad)
    hi: jax.Array  # (3,) upper bounds
    params: jax.Array  # (S, P) each start's parameters (the nominal geometry, frames, targets)
    nominal: Geometry
    w: jax.Array  # (m,) the row weights of one reading
    scale: jax.Array  # (P,) the column scaling
    free_cols: jax.Array  # (F,) int, the columns of the parameters the index is about
    targets: jax.Array | None  # (K, 3) a point instrument's targets in {O'} (m)


class _Index(NamedTuple):
    """Which index of which measurement, over which bounds (static: one program each)."""

    by_task: bool  # bounds on (z, psi, theta) instead of the leg strokes
    measurement: meas.Measurement
    targets: int  # K
    name: str  # one of INDICES


@kept(static_argnames=("index",))
def _objective(y, held: _Held, index: _Index):
    """Log index per start ``(S,)`` of configurations ``lo + (hi - lo) y`` (``y (S, n, 3)`` in [0, 1]),
    and whether every configuration of the start is reachable."""
    x = held.lo + (held.hi - held.lo) * y
    if index.by_task:
        inv = ids(x, held.nominal)
        q, ok_ids = inv.q, inv.converged
    else:
        q, ok_ids = x, jnp.ones(x.shape[:-1], bool)
    sol = fds(q, held.nominal)
    fr = Frames(held.params[:, None, 22:28], held.params[:, None, 28:34])
    own = index.measurement.model(sol.pose, fr, held.targets)
    ok = sol.converged.reshape(sol.converged.shape + (1,) * (own.ndim - sol.converged.ndim))
    safe = jnp.where(ok, own, 0.0)
    _, jac, ok = evaluate(held.params, q, safe, held.nominal, index.measurement, index.targets)
    j = (jac * held.w[:, None] * held.scale).reshape(y.shape[0], -1, held.scale.shape[0])[..., held.free_cols]
    s = jnp.linalg.svd(j, compute_uv=False)
    good = jnp.all(ok & ok_ids, -1)
    return jnp.where(good, _log_index(s, index.name), -jnp.inf), good


@kept(static_argnames=("index",))
def _gradient(y, held: _Held, index: _Index):
    """The gradient ``(S, n, 3)`` of the reachable starts' summed log index by ``y``."""

    def total(y):
        v, good = _objective(y, held, index)
        return jnp.sum(jnp.where(good, v, 0.0))

    return jax.grad(total)(y)


def _bounds(bounds):
    """``(lo (3,), hi (3,), by_task)`` from ``{"q": (lo, hi) or [(lo, hi)] * 3}`` or
    ``{"z": (lo, hi), "psi": (lo, hi), "theta": (lo, hi)}``."""
    if bounds is None:
        bounds = {"q": DEFAULT_STROKE}
    if not isinstance(bounds, dict) or not bounds:
        raise ValueError('bounds must be {"q": (lo, hi)} (leg strokes, m) or {"z": .., "psi": .., "theta": ..} (m, rad)')
    if set(bounds) == {"q"}:
        b = np.broadcast_to(np.asarray(bounds["q"], float), (3, 2))
        by_task = False
    elif set(bounds) == set(TASK_KEYS):
        b = np.array([np.asarray(bounds[k], float) for k in TASK_KEYS])
        by_task = True
        if b.shape != (3, 2):
            raise ValueError("each of z, psi, theta needs (lo, hi)")
    else:
        raise ValueError(f"bounds keys must be q, or z, psi and theta; got {sorted(bounds)}")
    if not np.all(np.isfinite(b)) or np.any(b[:, 1] <= b[:, 0]):
        raise ValueError(f"bounds must be finite with lo < hi, got {b.tolist()}")
    return b[:, 0], b[:, 1], by_task


def _held(lo, hi, nominal, frames, kind, targets, names, free_names, starts) -> _Held:
    """What the index holds fixed for ``starts`` sets (no noise: unit position and angle weights)."""
    k = 0 if targets is None else len(targets)
    length = length_scale(nominal)
    params = np.broadcast_to(np.asarray(pack(nominal, frames, targets)), (starts, len(names)))
    return _Held(
        jnp.asarray(lo),
        jnp.asarray(hi),
        jnp.asarray(params),
        nominal,
        jnp.asarray(row_weights(kind, None, length, k)),
        jnp.asarray(parameter_scale(names, length)),
        jnp.asarray(np.flatnonzero([nm in free_names for nm in names])),
        None if targets is None else jnp.asarray(targets),
    )


def _reachable_starts(value, y, rng, tries: int = 20):
    """``(y, v)``: the starts ``y (S, n, 3)`` with those the manipulator cannot reach drawn
    again (a few tries), and their index values ``(S,)``."""
    for _ in range(tries):
        v, good = (np.asarray(a) for a in value(y))
        if good.all():
            return y, v
        y[~good] = rng.uniform(size=(int((~good).sum()), y.shape[1], 3))
    raise ValueError("could not draw starting sets inside the bounds that the manipulator can reach")


def _ascent(value, gradient, y, v, steps: int, learning_rate: float):
    """Adam on the index from every start, the steps clipped to the bounds' box (an unreachable
    step is not taken). Returns the best sets ``(S, n, 3)``, their values ``(S,)`` and the best
    value after each step ``(steps + 1, S)``."""
    opt = optax.adam(learning_rate)
    state = opt.init(jnp.asarray(y))
    best_y, best_v = y.copy(), v.copy()
    history = [best_v.copy()]
    for _ in range(steps):
        with jax.numpy_dtype_promotion("standard"):  # optax raises a float to its int32 step count
            upd, state = opt.update(-gradient(y), state)
        trial = np.clip(np.asarray(optax.apply_updates(jnp.asarray(y), upd)), 0.0, 1.0)
        tv, tgood = (np.asarray(a) for a in value(trial))
        keep = tgood & np.isfinite(tv)
        y = np.where(keep[:, None, None], trial, y)
        v = np.where(keep, tv, v)
        better = v > best_v
        best_y[better], best_v[better] = y[better], v[better]
        history.append(best_v.copy())
    return best_y, best_v, history


def design_calibration(
    nominal: Geometry,
    frames: Frames | None = None,
    n: int = 30,
    *,
    bounds: dict[str, tuple[float, float]] | None = None,
    index: str = "noise_amplification",
    starts: int = 8,
    steps: int = 150,
    learning_rate: float = 0.02,
    seed: int = 0,
    measurement: str | meas.Measurement = "pose",
    targets: ArrayLike | None = None,
    free: Sequence[str] | None = None,
) -> Design:
    """Choose ``n`` configurations inside ``bounds`` that maximise an observability index.

    Args:
      nominal: the manipulator (nominal, or a current estimate); frames: where the instrument will
        be (default: identity; the index does not depend on the base frame's placement).
      n: configurations to measure.
      bounds: ``{"q": (lo, hi)}`` leg strokes (m; one pair, or one per leg), or ``{"z": (lo, hi),
        "psi": (lo, hi), "theta": (lo, hi)}`` task ranges (m, rad). Default: strokes
        :data:`DEFAULT_STROKE`.
      index: one of :data:`INDICES`.
      starts: random starting sets (uniform in the bounds), climbed at once; steps: Adam steps;
        learning_rate: in units of the bounds' widths.
      seed: of the starts; measurement, targets: as for :func:`rpsjax.calibrate`.
      free: the parameters the index is about (default: the identifiable subset of the first start).
    """
    if index not in INDICES:
        raise ValueError(f"index must be one of {INDICES}, got {index!r}")
    if not isinstance(n, (int, np.integer)) or n < 2:
        raise ValueError(f"n must be an integer >= 2, got {n!r}")
    if not isinstance(starts, (int, np.integer)) or starts < 1 or steps < 0:
        raise ValueError("starts must be >= 1 and steps >= 0")
    kind = meas.kind(measurement)
    lo, hi, by_task = _bounds(bounds)
    frames = Frames.identity() if frames is None else frames
    targets = kind.checked_targets(targets)
    k = 0 if targets is None else len(targets)
    rng = np.random.default_rng(seed)
    y = rng.uniform(size=(starts, n, 3))
    names = parameter_names(kind, k)
    m = components(kind, k)
    if n * m <= len(names):
        raise ValueError(
            f"n = {n} configurations give {n * m} measured values, no more than the {len(names)} parameters: "
            f"a calibration needs more (n >= {len(names) // m + 1})"
        )
    first_q = np.asarray(ids(lo + (hi - lo) * y[0], nominal).q) if by_task else lo + (hi - lo) * y[0]
    ident = identifiability(first_q, nominal, frames, measurement=kind, targets=targets)
    free_names = tuple(ident.identifiable if free is None else free)
    held = _held(lo, hi, nominal, frames, kind, targets, names, free_names, starts)
    climb = _Index(by_task, kind, k, index)
    value = lambda y: _objective(jnp.asarray(y), held, climb)  # noqa: E731
    y, v = _reachable_starts(value, y, rng)
    start_v, start_y = v.copy(), y.copy()
    best_y, best_v, history = _ascent(value, lambda y: _gradient(jnp.asarray(y), held, climb), y, v, steps, learning_rate)
    b = int(np.argmax(best_v))
    x = lo + (hi - lo) * best_y[b]
    to_q = lambda x: np.asarray(ids(x, nominal).q) if by_task else x  # noqa: E731
    q = to_q(x)
    start_q = np.stack([to_q(lo + (hi - lo) * s) for s in start_y])
    final = identifiability(q, nominal, frames, measurement=kind, targets=targets, free=free_names)
    return Design(
        q=q,
        start_q=start_q,
        task=x if by_task else None,
        index_name=index,
        index=float(index_value(best_v[b], index)),
        indices=final.indices,
        start_index=index_value(start_v, index),
        final_index=index_value(best_v, index),
        history=index_value(np.array(history), index),
        free=free_names,
    )
