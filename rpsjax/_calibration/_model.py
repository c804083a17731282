"""The calibration parameter vector (errors, frames, targets) and the readings' model: residuals
and their Jacobian at parameters ``params (C, P)``."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .. import _measurements as meas
from .._batching import run_batched, two_sizes
from .._frames import FRAME_NAMES, Frames
from .._geometry import FIELDS, LENGTH_FIELDS, Geometry, parameters, with_parameters
from .._geometry import NAMES as ERROR_NAMES
from .._programs import kept
from .._solve import fds
from .._tolerance import sensitivity

#: The kinds of reading by name (:mod:`rpsjax._measurements`).
MEASUREMENTS = tuple(meas.MEASUREMENTS)


def parameter_names(measurement: str | meas.Measurement = "pose", targets: int = 0) -> tuple:
    """The calibration parameters' names: 22 errors, 12 frame parameters, then ``3 targets`` coordinates."""
    return tuple(ERROR_NAMES) + FRAME_NAMES + meas.kind(measurement).parameter_names(targets)


def is_angle(name: str) -> bool:
    head, tail = name.rsplit("_", 1)
    return head not in LENGTH_FIELDS if head in FIELDS else tail in ("psi", "theta", "phi")


def length_scale(geometry: Geometry) -> float:
    """``L`` (m per rad) that makes angle parameters comparable with lengths: the largest base radius."""
    return float(np.max(np.abs(np.asarray(geometry.r_b))))


def parameter_scale(names, length: float) -> np.ndarray:
    """``(P,)`` column scaling: 1 for a length, ``length`` for an angle."""
    return np.array([length if is_angle(n) else 1.0 for n in names])


def pack(geometry: Geometry, frames: Frames, targets=None):
    """The parameter vector ``(..., P)`` of a geometry, frames and (for points) targets ``(..., K, 3)``."""
    parts = [parameters(geometry), jnp.asarray(frames.base), jnp.asarray(frames.platform)]
    if targets is not None:
        t = jnp.asarray(targets)
        parts.append(t.reshape(t.shape[:-2] + (-1,)))
    shape = jnp.broadcast_shapes(*(p.shape[:-1] for p in parts))
    return jnp.concatenate([jnp.broadcast_to(p, shape + p.shape[-1:]) for p in parts], -1)


def unpack(params, nominal: Geometry, targets: int = 0):
    """``(geometry, frames, targets or None)`` from parameter vectors ``(..., P)``."""
    n = len(ERROR_NAMES)
    g = with_parameters(nominal, params[..., :n])
    fr = Frames(params[..., n : n + 6], params[..., n + 6 : n + 12])
    t = params[..., n + 12 :].reshape(params.shape[:-1] + (targets, 3)) if targets else None
    return g, fr, t


def residual_of_pose(params, measured, nominal, measurement, targets):
    """The readings' residual ``fn(pose, *args)``, its Jacobians ``jac(pose, *args)`` and ``args``
    (the frames or targets of each calibration, and the readings)."""
    tg = unpack(params, nominal, targets)[2]
    return meas.kind(measurement).residual(row_frames(params), None if tg is None else tg[:, None], measured)


def row_geometry(params, nominal):
    """The geometry of each calibration, leaves ``(C, 1, 3)`` (one per calibration, over N)."""
    return jax.tree_util.tree_map(lambda a: a[:, None, :], unpack(params, nominal)[0])


def row_frames(params):
    """The measurement frames of each calibration, leaves ``(C, 1, 6)`` (one per calibration, over N)."""
    n = len(ERROR_NAMES)
    return Frames(params[:, None, n : n + 6], params[:, None, n + 6 : n + 12])


def readings(params, q, measured, nominal, measurement, targets, start=None):
    """The model's residuals at parameters ``params (C, P)`` (:func:`pack`) and encoder readings
    ``q (C, N, 3)``: prediction minus ``measured``, ``(C, N, m)``, zero where the FDS did not
    converge, and the FDS :class:`rpsjax.Solution` ``(C, N)``. ``targets``: the number of targets
    (0 for poses); ``start``: the FDS's start poses ``(C, N, 6)`` (None: its own).
    """
    sol = fds(q, row_geometry(params, nominal), start=start)
    fn, _, args = residual_of_pose(params, measured, nominal, measurement, targets)
    ok = sol.converged[..., None]
    return jnp.where(ok, fn(jnp.where(ok, sol.pose, 0.0), *args), 0.0), sol


def readings_jacobian(params, q, measured, nominal, measurement, targets, sol):
    """The Jacobian ``(C, N, m, P)`` (natural units) of :func:`readings` at its solution ``sol``;
    zero where the FDS did not converge. The pose's by the implicit derivative of the FDS."""
    ok = sol.converged
    sens = sensitivity("fds", q, row_geometry(params, nominal), joints=False, solution=sol)
    _, jac, args = residual_of_pose(params, measured, nominal, measurement, targets)
    jp, j1, j2 = jac(jnp.where(ok[..., None], sol.pose, 0.0), *args)
    dpose = jnp.where(ok[..., None, None], sens.pose, 0.0)  # (C, N, 6, 22)
    # (one contraction: written as a sum of six products, XLA on the CPU runs a program that also
    # holds the FDS, as evaluate's does, several times slower)
    jgeom = jnp.einsum("...ik,...kj->...ij", jp, dpose)
    cols = meas.kind(measurement).jacobian_columns(jgeom, j1, j2)
    return jnp.where(ok[..., None, None], jnp.concatenate(cols, -1), 0.0)


#: Configurations per compiled program of the models evaluated configuration by configuration
#: (:func:`evaluate`, the studies' simulation): a call with at most ROWS_SMALL configurations in
#: all runs the program of that size, a larger one chunks of ROWS_LARGE, so that two programs
#: (each many seconds to compile) serve every number of calibrations and configurations.
ROWS_SMALL, ROWS_LARGE = 64, 4160


def by_rows(fn, params, per_row, tails):
    """``fn(params_rows (B, P), *rows)`` over the ``B = C N`` configurations of ``C`` calibrations
    at parameters ``params (C, P)``: each array of ``per_row`` ``(C, N, ...)`` is split into rows
    ``(B, 1, ...)``, each calibration's parameters repeated for its rows. ``fn``'s results (each
    ``(B, 1, ...)``) come back as ``(C, N) + tail``, one of ``tails`` each."""
    c, n = per_row[0].shape[:2]
    shapes = [(c, n) + tuple(t) for t in tails]
    # (concrete rows in NumPy: a jnp reshape of each new shape compiles; traced ones pass through run_batched)
    xp = jnp if any(isinstance(x, jax.core.Tracer) for x in (params, *per_row)) else np
    rows = [xp.reshape(xp.asarray(x), (c * n, 1) + x.shape[2:]) for x in per_row]
    plan = two_sizes(c * n, ROWS_SMALL, ROWS_LARGE)
    return run_batched(fn, c * n, (xp.repeat(xp.asarray(params), n, 0), *rows), shapes, plan=plan)


def components(measurement, targets: int) -> int:
    """``m``, the components of one reading (6 for a pose, 3 per target)."""
    return meas.kind(measurement).row_weights(None, 1.0, targets).shape[0]


@kept(static_argnames=("measurement", "targets"))
def _evaluate(params, q, measured, nominal, measurement, targets):
    r, sol = readings(params, q, measured, nominal, measurement, targets)
    jac = readings_jacobian(params, q, measured, nominal, measurement, targets, sol)
    return r, jac, sol.converged, sol.pose


def evaluate(params, q, measured, nominal, measurement, targets, poses: bool = False):
    """Residuals ``(C, N, m)`` (:func:`readings`), their Jacobian ``(C, N, m, P)``
    (:func:`readings_jacobian`) and reachability ``(C, N)`` at parameters ``params (C, P)``,
    configuration by configuration (:func:`by_rows`); with ``poses``, also the FDS poses ``(C, N, 6)``."""
    measurement = meas.kind(measurement)  # (one static value per kind: "pose" and POSE would compile twice)
    m = components(measurement, targets)
    fn = lambda th, qq, mm: _evaluate(th, qq, mm, nominal, measurement, targets)  # noqa: E731
    out = by_rows(fn, params, (q, measured), ((m,), (m, params.shape[-1]), (), (6,)))
    return out if poses else out[:3]


def row_weights(measurement, sigma, length, targets):
    """The rows' weights as :func:`calibrate` uses them: ``(m,)`` 1 / standard deviation of each
    residual component of one configuration (:meth:`rpsjax._measurements.Measurement.row_weights`)."""
    return meas.kind(measurement).row_weights(sigma, length, targets)


def row_list(mask, limit=8):
    idx = np.flatnonzero(np.asarray(mask).reshape(-1))
    text = ", ".join(str(i) for i in idx[:limit])
    return text + (f" and {len(idx) - limit} more" if limit is not None and len(idx) > limit else "")
