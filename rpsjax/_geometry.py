"""The manipulator's architecture: per-branch parameters as one batchable pytree."""

from __future__ import annotations

import dataclasses
import json
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from ._files import json_text, write_text

#: The eight per-branch fields, in the order the paper's Table 1 lists them.
FIELDS = ("r_b", "r_p", "alpha", "beta", "zeta", "kappa", "gamma", "dq")

#: Fields in metres; the others are radians.
LENGTH_FIELDS = ("r_b", "r_p", "dq")
#: The paper's error box (its study and accuracy tests): every angle within +-2.5 deg (rad),
#: every length within +-1.3 mm (m).
ERROR_ANGLE = math.radians(2.5)
ERROR_LENGTH = 1.3e-3
#: The paper's workspace box (its accuracy tests): z (m) and the largest tilt |psi|, |theta| (deg).
WORKSPACE_Z, WORKSPACE_TILT_DEG = (1.6, 2.1), 15.0
#: Leg lengths (m) where the paper's manipulator has its working mode: its strokes by default.
STROKE = (1.75, 2.15)

#: Nominal branch angles of the paper's manipulator (rad).
NOMINAL_ANGLES = (0.0, 2.0 * math.pi / 3.0, 4.0 * math.pi / 3.0)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Geometry:
    """Per-branch parameters of the extended 3-RPS model (paper Table 1).

    Every field has shape ``(..., 3)``: one entry per branch, with any leading batch
    shape (one geometry per Monte Carlo sample, say). Lengths in metres, angles in
    radians.

    Attributes:
      r_b: radius of B_i (revolute/prismatic intersection) in {O}.
      r_p: radius of the spherical joint centre A_i in {O'}.
      alpha: angle of A_i in {O'}.
      beta: angle of B_i in {O}.
      zeta: revolute axis rotated about b_i (out of the X-Y plane).
      kappa: revolute axis rotated about the local Y (out of perpendicularity with b_i).
      gamma: prismatic axis out of perpendicularity with the revolute axis.
      dq: prismatic joint offset; the leg length is ``q + dq``.
    """

    r_b: Any
    r_p: Any
    alpha: Any
    beta: Any
    zeta: Any
    kappa: Any
    gamma: Any
    dq: Any

    @classmethod
    def nominal(cls, r_b: float = 1.0, r_p: float = 0.5, **errors) -> Geometry:
        """The ideal manipulator (branches at 0/120/240 deg, all errors zero).

        ``errors`` sets any field outright, e.g. ``Geometry.nominal(zeta=[0, 0, 0.01])``.
        """
        values = _nominal_values(r_b, r_p)
        for name, value in errors.items():
            if name not in FIELDS:
                raise ValueError(f"unknown Geometry field {name!r}; expected one of {FIELDS}")
            values[name] = value
        return cls(**{k: _as_branch_array(k, v) for k, v in values.items()})

    @classmethod
    def from_dict(cls, data: dict) -> Geometry:
        """Build from a mapping of field -> 3 numbers (or a scalar, broadcast).

        A missing field takes its value in :meth:`nominal`; an unknown key is a ValueError.
        """
        unknown = sorted(set(data) - set(FIELDS))
        if unknown:
            raise ValueError(f"unknown geometry key(s) {unknown}; expected keys from {list(FIELDS)} ({FIELD_KINDS})")
        for key, value in data.items():
            _check_file_value(key, value)
            _check_plausible(key, np.asarray(value, float))
        return cls.nominal(**data)

    @classmethod
    def from_json(cls, path) -> Geometry:
        """Read a JSON file holding the eight fields, SI units (metres, radians).

        A file with a ``"geometry"`` object (what ``rpsjax calibrate`` writes) is read from it.
        """
        parse = lambda d: cls.from_dict(d["geometry"] if isinstance(d.get("geometry"), dict) else d)  # noqa: E731
        return read_json_object(path, parse, f"a JSON object with keys from {list(FIELDS)}")

    def to_dict(self) -> dict:
        """Field -> nested lists (JSON-ready)."""
        return {k: np.asarray(getattr(self, k)).tolist() for k in FIELDS}

    def to_json(self, path) -> None:
        """Write the eight fields to the JSON file ``path`` (SI units), atomically."""
        write_text(path, json_text(self.to_dict(), indent=2))

    @property
    def batch_shape(self) -> tuple:
        """The broadcast leading shape of the fields (``()`` for one manipulator)."""
        return jnp.broadcast_shapes(*(jnp.shape(getattr(self, k))[:-1] for k in FIELDS))

    def replace(self, **fields) -> Geometry:
        """A copy with some fields replaced."""
        return dataclasses.replace(self, **fields)


#: Which fields are absolute values and which are errors, for messages.
FIELD_KINDS = "r_b, r_p (m) and alpha, beta (rad) are absolute values; zeta, kappa, gamma (rad) and dq (m) are errors"


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _check_file_value(key, value) -> None:
    """A geometry file holds one manipulator: a finite number or a list of 3 finite numbers per key."""
    if _is_number(value) or (isinstance(value, list) and len(value) == 3 and all(_is_number(v) for v in value)):
        return
    raise ValueError(
        f"geometry {key!r} must have shape (..., 3): one finite number or a list of 3 finite numbers "
        f"(a file holds one manipulator), got {json.dumps(value)}; {FIELD_KINDS}"
    )


def _check_plausible(key, value) -> None:
    """Radii are positive lengths (m); an angle beyond 2 pi is a value in degrees (the files hold rad)."""
    if key in ("r_b", "r_p") and np.any(value <= 0):
        raise ValueError(f"geometry {key!r} is a radius and must be > 0 m, got {value.tolist()}; {FIELD_KINDS}")
    if key not in LENGTH_FIELDS and np.any(np.abs(value) > 2 * math.pi):
        raise ValueError(f"geometry {key!r} has values beyond 2 pi rad, got {value.tolist()}: degrees? the file is in radians")


def read_json_object(path, parse, expected: str):
    """Load a JSON object from ``path`` and ``parse`` it; every error is a ValueError naming the file."""
    with open(path) as f:
        try:
            data = json.load(f)
        except json.JSONDecodeError as e:
            raise ValueError(f"{path}: line {e.lineno} column {e.colno}: invalid JSON: {e.msg}") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected {expected}")
    try:
        return parse(data)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None


def _nominal_values(r_b: float, r_p: float) -> dict:
    return dict(
        r_b=r_b,  # a scalar broadcasts to the three branches
        r_p=r_p,
        alpha=list(NOMINAL_ANGLES),
        beta=list(NOMINAL_ANGLES),
        zeta=[0.0] * 3,
        kappa=[0.0] * 3,
        gamma=[0.0] * 3,
        dq=[0.0] * 3,
    )


def _as_branch_array(name: str, value) -> jax.Array:
    """Convert one field to an array of shape (..., 3); a scalar broadcasts."""
    try:
        arr = np.asarray(value, dtype=float) if not isinstance(value, jax.Array) else value
    except (TypeError, ValueError):
        raise ValueError(f"Geometry field {name!r} must be numbers, got {value!r}") from None
    if arr.ndim == 0:
        arr = np.broadcast_to(arr, (3,)) if isinstance(arr, np.ndarray) else jnp.broadcast_to(arr, (3,))
    if arr.shape[-1] != 3:
        raise ValueError(f"Geometry field {name!r} must have shape (..., 3), got {arr.shape}")
    return jnp.asarray(arr)


def with_errors(geometry: Geometry, **deltas) -> Geometry:
    """Add error deltas to fields (paper eqs. 6-9: ``r_b + d r_b``, ``beta + d beta``, ...).

    Example: ``with_errors(Geometry.nominal(), beta=[0, 0.01, 0])``.
    """
    new = {}
    for name, delta in deltas.items():
        if name not in FIELDS:
            raise ValueError(f"unknown Geometry field {name!r}; expected one of {FIELDS}")
        current, delta = getattr(geometry, name), jnp.asarray(delta)
        try:
            shape = jnp.broadcast_shapes(jnp.shape(current), delta.shape)
        except ValueError:
            shape = None
        if shape is None or (delta.ndim and delta.shape[-1] not in (1, 3)):
            raise ValueError(
                f"with_errors: {name} must have shape (..., 3) (one delta per branch) broadcasting "
                f"against {jnp.shape(current)}, got {delta.shape}"
            )
        new[name] = current + delta
    return geometry.replace(**new)


# The paper's Case 2 error set (Fig. 5b): angles in degrees, lengths in millimetres.
# Branch 1's d alpha, d beta, d r_p, d r_b are N/A in the paper (zero here).
_CASE2_TABLE = {
    "zeta": (-1.97, 1.37, 1.06),
    "kappa": (-1.49, -1.05, -0.6),
    "gamma": (-1.58, 1.00, 1.68),
    "alpha": (0.0, 1.29, 1.47),
    "beta": (0.0, 0.78, 0.86),
    "r_p": (0.0, 0.9, -0.6),
    "r_b": (0.0, -1.2, -0.9),
}


def case2_errors() -> dict:
    """The paper's Case 2 error set as SI deltas (rad, m), keyed by Geometry field."""
    return {k: [v * (1e-3 if k in LENGTH_FIELDS else math.pi / 180.0) for v in vals] for k, vals in _CASE2_TABLE.items()}


def paper_case2() -> Geometry:
    """The nominal manipulator with the paper's Case 2 error set applied."""
    return with_errors(Geometry.nominal(), **case2_errors())


# ---------------------------------------------------------------------------- the error parameters

#: (field, branch) of every error parameter, in a fixed order.
PARAMETERS = tuple((f, b) for f in FIELDS for b in range(3) if not (f in ("alpha", "beta") and b == 0))
NAMES = tuple(f"{f}_{b + 1}" for f, b in PARAMETERS)
#: Each error parameter's entry among the 24 flat Geometry entries (``3 * field index + branch``).
PARAMETER_ENTRIES = np.array([FIELDS.index(f) * 3 + b for f, b in PARAMETERS])


def parameters(geometry: Geometry) -> jax.Array:
    """The 22 error parameters of a geometry, ``(..., 22)`` (absolute values: ``r_b``, not ``d r_b``)."""
    flat = jnp.concatenate(jnp.broadcast_arrays(*(jnp.asarray(getattr(geometry, f)) for f in FIELDS)), -1)
    return flat[..., PARAMETER_ENTRIES]


def with_parameters(geometry: Geometry, p: ArrayLike) -> Geometry:
    """``geometry`` with its 22 error parameters replaced by ``p`` ``(..., 22)``."""
    p = jnp.asarray(p)
    shape = jnp.broadcast_shapes(p.shape[:-1], geometry.batch_shape)
    flat = jnp.concatenate([jnp.broadcast_to(jnp.asarray(getattr(geometry, f)), shape + (3,)) for f in FIELDS], -1)
    flat = flat.at[..., PARAMETER_ENTRIES].set(jnp.broadcast_to(p, shape + (len(NAMES),)))
    return Geometry(**{f: flat[..., 3 * i : 3 * i + 3] for i, f in enumerate(FIELDS)})


def add_errors(geometry: Geometry, delta) -> Geometry:
    """``geometry`` with parameter errors ``delta`` ``(..., 22)`` added (slices: a gather or a
    scatter of columns runs several times slower on the CPU)."""
    delta = jnp.asarray(delta)
    zero = jnp.zeros_like(delta[..., :1])
    fields = {}
    for f in FIELDS:
        cols = [
            delta[..., i : i + 1] if i >= 0 else zero
            for i in (NAMES.index(f"{f}_{b + 1}") if (f, b) in PARAMETERS else -1 for b in range(3))
        ]
        fields[f] = jnp.asarray(getattr(geometry, f)) + jnp.concatenate(cols, -1)
    return Geometry(**fields)
