"""Joint limits of a real manipulator, and the margin of a solution to each.

A 3-RPS has, per leg, a stroke ``q_min <= q <= q_max`` (m), a revolute joint with a range
``lam_min <= lam <= lam_max`` (rad, about the revolute frame's x axis, as ``lam``), a spherical
joint whose leg may lean at most ``cone`` (rad, half angle) from the joint's platform-side axis
(the platform normal), and legs of a diameter that must not touch (the shortest distance
between two legs' axes, the segments ``B_i A_i``). Each limit is optional. A margin is positive
inside, in the limit's unit; the binding limit is the one of least margin.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np

from . import _kinematics as kin
from . import _vec as vec
from ._files import json_text, write_text
from ._geometry import Geometry, read_json_object
from ._programs import jit

#: The per-leg limits (three numbers each) and the one shared by the legs.
PER_LEG = ("q_min", "q_max", "lam_min", "lam_max", "cone")
SHARED = ("leg_diameter",)
UNITS = {"q_min": "m", "q_max": "m", "lam_min": "rad", "lam_max": "rad", "cone": "rad", "leg_diameter": "m"}
_PAIRS = ((0, 1), (1, 2), (2, 0))


@dataclasses.dataclass(frozen=True)
class Limits:
    """Joint limits, each None (no limit) or, per leg, 3 numbers (SI units; see the module)."""

    q_min: Any = None
    q_max: Any = None
    lam_min: Any = None
    lam_max: Any = None
    cone: Any = None
    leg_diameter: Any = None

    def __post_init__(self):
        for key in PER_LEG + SHARED:
            value = getattr(self, key)
            if value is not None:
                object.__setattr__(self, key, _checked(key, value))
        for lo, hi in (("q_min", "q_max"), ("lam_min", "lam_max")):
            a, b = getattr(self, lo), getattr(self, hi)
            if a is not None and b is not None and np.any(a >= b):
                raise ValueError(f"limits {lo!r} must be below {hi!r} for every leg, got {a.tolist()} and {b.tolist()}")

    @classmethod
    def from_dict(cls, data: dict) -> Limits:
        """From ``{"q_min": [3 numbers] or a number, ...}`` (SI units; a missing key is no limit; a
        ``"units"`` entry, as :meth:`to_json` writes, is ignored)."""
        data = {k: v for k, v in data.items() if k != "units"}
        unknown = sorted(set(data) - set(PER_LEG + SHARED))
        if unknown:
            raise ValueError(f"unknown limits key(s) {unknown}; expected some of {list(PER_LEG + SHARED)}")
        return cls(**data)

    @classmethod
    def from_json(cls, path) -> Limits:
        """Limits from a JSON object of the limit names (SI units); a one-line ValueError naming the file otherwise."""
        return read_json_object(
            path, cls.from_dict, "a JSON object of limits (q_min, q_max, lam_min, lam_max, cone, leg_diameter)"
        )

    def to_dict(self) -> dict:
        """The limits given, as lists (per leg) and numbers."""
        return {k: np.asarray(getattr(self, k)).tolist() for k in PER_LEG + SHARED if getattr(self, k) is not None}

    def to_json(self, path) -> None:
        """Write :meth:`to_dict` and the units to ``path``."""
        write_text(path, json_text({**self.to_dict(), "units": {k: UNITS[k] for k in self.to_dict()}}, indent=2))

    def values(self) -> tuple:
        """The limits in the order of :data:`PER_LEG` and :data:`SHARED` (None: not given)."""
        return tuple(getattr(self, k) for k in PER_LEG + SHARED)

    def names(self) -> tuple:
        """The margins' names, in :func:`check_limits`' order: ``q_min_1 .. cone_3``, ``legs_12 ..``."""
        out = tuple(f"{k}_{i + 1}" for k in PER_LEG if getattr(self, k) is not None for i in range(3))
        return out + (tuple(f"legs_{i + 1}{j + 1}" for i, j in _PAIRS) if self.leg_diameter is not None else ())


def _checked(key, value):
    """A limit as a float array: 3 finite numbers per leg (one number for all), or one
    non-negative number for the leg diameter; a one-line ValueError naming the key."""
    shape = (3,) if key in PER_LEG else ()
    try:
        a = np.broadcast_to(np.asarray(value, np.float64), shape).copy()
    except (TypeError, ValueError):
        raise ValueError(
            f"limits {key!r} must be {'3 numbers (or one)' if shape else 'one number'} in {UNITS[key]}, got {value!r}"
        ) from None
    if not np.all(np.isfinite(a)) or (key in ("cone", "leg_diameter") and np.any(a < 0)):
        raise ValueError(
            f"limits {key!r} must be finite{' and not negative' if key in ('cone', 'leg_diameter') else ''} "
            f"({UNITS[key]}), got {np.asarray(value).tolist()}"
        )
    return a


class LimitCheck(NamedTuple):
    """Margins of solutions to limits, batch shape ``...``.

    Attributes:
      names: ``(K,)`` the margins' names (:meth:`Limits.names`).
      margins: ``(..., K)`` positive inside, in each limit's unit (m or rad); NaN for an unsolved problem.
      binding: ``(...)`` int, the index of the least margin (-1: no limits given).
      inside: ``(...)`` bool: solved and every margin positive.
    """

    names: tuple
    margins: Any
    binding: Any
    inside: Any

    def binding_cells(self, i: int) -> tuple:
        """Problem ``i`` of a flat check: its binding limit's name and margin as text for a CSV
        (``repr`` of the float), both empty where none binds (no limits, or unsolved)."""
        k = int(np.asarray(self.binding)[i])
        margin = float(np.asarray(self.margins)[i, k]) if k >= 0 else math.nan
        return (self.names[k], repr(margin)) if math.isfinite(margin) else ("", "")


def segment_distance(p0, p1, q0, q1):
    """The shortest distance between segments ``p0 p1`` and ``q0 q1`` (points as 3-tuples of
    arrays over a batch, :mod:`rpsjax._vec`), m."""
    d1, d2, r = vec.sub(p1, p0), vec.sub(q1, q0), vec.sub(p0, q0)
    a, e, f = vec.dot(d1, d1), vec.dot(d2, d2), vec.dot(d2, r)
    b, c = vec.dot(d1, d2), vec.dot(d1, r)
    denom = a * e - b * b
    s = jnp.clip(jnp.where(denom > 1e-30, (b * f - c * e) / jnp.where(denom > 1e-30, denom, 1.0), 0.0), 0.0, 1.0)
    t = (b * s + f) / e
    s = jnp.where(t < 0, jnp.clip(-c / a, 0.0, 1.0), jnp.where(t > 1, jnp.clip((b - c) / a, 0.0, 1.0), s))
    t = jnp.clip(t, 0.0, 1.0)
    return vec.norm(vec.sub(vec.add(r, vec.scale(s, d1)), vec.scale(t, d2)))


def check_limits(solution: Any, geometry: Geometry, limits: Limits) -> LimitCheck:
    """The margin of each solution of ``ids``, ``fds`` or ``compensate`` to each of ``limits``.

    ``solution`` has ``pose (..., 6)``, ``q (..., 3)``, ``lam (..., 3)`` and ``status``;
    ``geometry`` broadcasts against it. Margins in the order of :meth:`Limits.names`.
    """
    if not isinstance(limits, Limits):
        raise ValueError(f"limits must be an rpsjax.Limits, got {type(limits).__name__}")
    args = (jnp.asarray(solution.pose), jnp.asarray(solution.q), jnp.asarray(solution.lam), jnp.asarray(solution.status))
    margins, binding, inside = limit_margins(*args, geometry, limits.values())
    return LimitCheck(limits.names(), margins, binding, inside)


@jit
def limit_margins(pose, q, lam, status, geometry, values, joints=None):
    """:func:`check_limits` on arrays, for use inside a program: margins ``(..., K)``, the binding
    index and inside, for limits ``values`` (:meth:`Limits.values`; None: not given). ``joints``:
    the spherical joint centres as three 3-tuples of ``(...)`` arrays where the solver gave them
    (else computed from the pose). Computed per component (one elementwise loop over the batch
    each; inside from the columns directly, so a program that keeps only inside builds no
    margins array)."""
    q_min, q_max, lam_min, lam_max, cone, diameter = values
    q, lam = kin.split(q, 3), kin.split(lam, 3)
    columns = []
    for low, value, high in ((q_min, q, q_max), (lam_min, lam, lam_max)):
        if low is not None:
            columns += [v - lo for v, lo in zip(value, _legs(low))]
        if high is not None:
            columns += [hi - v for v, hi in zip(value, _legs(high))]
    if cone is not None or diameter is not None:
        branch_factors = kin.branches(geometry)
        if joints is None:
            p = kin.split(pose, 6)
            t = kin.rotation_entries(p[3], p[4], p[5])
            joints = [kin.platform_point(br, p[:3], t) for br in branch_factors]
        a = joints
        b = [(br.b[0], br.b[1], jnp.zeros_like(br.b[0])) for br in branch_factors]
    if cone is not None:
        # The platform normal T e_z, as the normal of the joints' plane (each a'_i has z' = 0, and
        # the joints go counterclockwise about it).
        normal = vec.unit(vec.cross(vec.sub(a[1], a[0]), vec.sub(a[2], a[0])))
        for ai, bi, c in zip(a, b, _legs(cone)):
            leg = vec.sub(ai, bi)
            columns.append(c - jnp.arccos(jnp.clip(vec.dot(leg, normal) / vec.norm(leg), -1.0, 1.0)))
    if diameter is not None:
        columns += [segment_distance(b[i], a[i], b[j], a[j]) - diameter for i, j in _PAIRS]
    batch = status.shape
    solved = status == 0
    if not columns:
        return jnp.zeros(batch + (0,)), jnp.full(batch, -1), solved
    columns = [jnp.broadcast_to(c, batch) for c in columns]
    inside = functools.reduce(jnp.logical_and, [c > 0 for c in columns], solved)
    margins = jnp.where(solved[..., None], jnp.stack(columns, -1), jnp.nan)
    return margins, jnp.argmin(jnp.where(jnp.isnan(margins), math.inf, margins), -1), inside


def _legs(value):
    """A per-leg limit's three values (:meth:`Limits.values` holds 3 per leg)."""
    return tuple(value[i] for i in range(3))
