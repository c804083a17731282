"""The external measurement frames (the paper's Table 1, X_B ... phi_P) and what an instrument reports.

An instrument (laser tracker, CMM, camera) has its own frame {W}. ``base`` is the pose of the
base frame {O} in {W}; ``platform`` is the pose of the measured frame {P} in the platform frame
{O'}. Both are ``(x, y, z, psi, theta, phi)`` with ``T = Ry(theta) Rx(psi) Rz(phi)``, as the
manipulator's pose, metres and radians. A 6-DOF instrument reports
``T_W = T(base) T(pose) T(platform)``; a point instrument reports reflector ``k`` (at ``t_k``
in {O'}) at ``T(base) (p + T t_k)``.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from ._files import json_text, write_text
from ._geometry import read_json_object

#: The six pose coordinates, in order.
POSE_NAMES = ("x", "y", "z", "psi", "theta", "phi")

#: The 12 frame parameters: the base frame's 6, then the measured platform frame's 6.
FRAME_NAMES = tuple(f"base_{c}" for c in POSE_NAMES) + tuple(f"platform_{c}" for c in POSE_NAMES)


def pose_matrix(pose):
    """Rotation ``(..., 3, 3)`` and translation ``(..., 3)`` of poses ``(..., 6)``.

    NumPy in, NumPy out (no dispatch cost in Python loops); anything else goes through JAX.
    """
    xp = np if isinstance(pose, np.ndarray) else jnp
    pose = xp.asarray(pose)
    cps, sps = xp.cos(pose[..., 3]), xp.sin(pose[..., 3])
    cth, sth = xp.cos(pose[..., 4]), xp.sin(pose[..., 4])
    cph, sph = xp.cos(pose[..., 5]), xp.sin(pose[..., 5])
    rows = (
        (cth * cph + sps * sth * sph, -cth * sph + sps * sth * cph, cps * sth),
        (cps * sph, cps * cph, -sps),
        (-sth * cph + sps * cth * sph, sth * sph + sps * cth * cph, cps * cth),
    )
    return xp.stack([xp.stack(r, -1) for r in rows], -2), pose[..., :3]


def matrix_pose(rot, t):
    """Poses ``(..., 6)`` from rotations ``(..., 3, 3)`` and translations ``(..., 3)``.

    Inverts ``T = Ry(theta) Rx(psi) Rz(phi)`` with ``psi`` in ``[-pi/2, pi/2]``. NumPy in, NumPy out.
    """
    xp = np if isinstance(rot, np.ndarray) else jnp
    psi = xp.arctan2(-rot[..., 1, 2], xp.hypot(rot[..., 0, 2], rot[..., 2, 2]))
    theta = xp.arctan2(rot[..., 0, 2], rot[..., 2, 2])
    phi = xp.arctan2(rot[..., 1, 0], rot[..., 1, 1])
    return xp.concatenate([xp.asarray(t, dtype=psi.dtype), xp.stack([psi, theta, phi], -1)], -1)


#: Half-widths of a randomly placed instrument, as ``(x, y, z, psi, theta, phi)`` (m, rad): the
#: base frame within 5 m, tilts within +-60 deg, any heading; the measured frame within 0.2 m of
#: {O'} and 30 deg.
INSTRUMENT_BOX = {"base": (5.0, 5.0, 5.0, 1.05, 1.05, math.pi), "platform": (0.2, 0.2, 0.2, 0.52, 0.52, 0.52)}


def exp_rotation(w):
    """Rotation matrices ``(..., 3, 3)`` of rotation vectors ``(..., 3)`` (rad), Rodrigues' formula.
    NumPy in, NumPy out."""
    xp = np if isinstance(w, np.ndarray) else jnp
    w = xp.asarray(w)
    angle = xp.sqrt(xp.sum(w * w, -1))[..., None, None]
    zero = xp.zeros_like(w[..., 0])
    k = xp.stack(
        [
            xp.stack([zero, -w[..., 2], w[..., 1]], -1),
            xp.stack([w[..., 2], zero, -w[..., 0]], -1),
            xp.stack([-w[..., 1], w[..., 0], zero], -1),
        ],
        -2,
    )
    safe = xp.where(angle > 0, angle, 1.0)
    return xp.eye(3) + xp.sin(safe) / safe * k + (1 - xp.cos(safe)) / safe**2 * (k @ k)


def perturb(readings, z, noise):
    """Pose readings ``(..., 6)`` with instrument noise: ``z (..., 6)`` standard normal draws,
    ``noise = (position m, angle rad)`` standard deviations; the position moves by
    ``noise[0] z[:3]``, the orientation by the rotation ``noise[1] z[3:]`` (in {W})."""
    rot, t = pose_matrix(readings)
    return matrix_pose(exp_rotation(noise[1] * z[..., 3:]) @ rot, t + noise[0] * z[..., :3])


def compose(a, b):
    """The pose of ``T(a) T(b)``, ``(..., 6)``."""
    ra, ta = pose_matrix(a)
    rb, tb = pose_matrix(b)
    return matrix_pose(ra @ rb, ta + jnp.einsum("...ij,...j->...i", ra, tb))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Frames:
    """The two measurement frames, each ``(..., 6)`` as ``(x, y, z, psi, theta, phi)`` (m, rad).

    Attributes:
      base: pose of the base frame {O} in the instrument frame {W}.
      platform: pose of the measured frame {P} in the platform frame {O'}.
    """

    base: Any
    platform: Any

    @classmethod
    def identity(cls) -> Frames:
        """The instrument at {O} measuring {O'} itself."""
        return cls(jnp.zeros(6), jnp.zeros(6))

    @classmethod
    def from_dict(cls, data: dict) -> Frames:
        """From ``{"base": [6 numbers], "platform": [6 numbers]}`` (a missing key is the identity)."""
        unknown = sorted(set(data) - {"base", "platform"})
        if unknown:
            raise ValueError(f"unknown frames key(s) {unknown}; expected 'base' and 'platform'")
        out = {}
        for key in ("base", "platform"):
            value = data.get(key, [0.0] * 6)
            if (
                not isinstance(value, list)
                or len(value) != 6
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value)
            ):
                raise ValueError(f"frames {key!r} must be 6 finite numbers (x, y, z in m, psi, theta, phi in rad), got {value!r}")
            out[key] = jnp.asarray(value, float)
        return cls(**out)

    @classmethod
    def from_json(cls, path) -> Frames:
        """Read ``{"base": [...], "platform": [...]}`` from a JSON file (m, rad).

        A file with a ``"frames"`` object (what ``rpsjax calibrate`` writes) is read from it.
        """
        parse = lambda d: cls.from_dict(d["frames"] if isinstance(d.get("frames"), dict) else d)  # noqa: E731
        return read_json_object(path, parse, "a JSON object with keys 'base' and 'platform'")

    def to_dict(self) -> dict:
        """``{"base": [6 numbers], "platform": [6 numbers]}`` (nested lists for a batch)."""
        return {"base": np.asarray(self.base).tolist(), "platform": np.asarray(self.platform).tolist()}

    def to_json(self, path) -> None:
        """Write the frames to a JSON file (m, rad)."""
        write_text(path, json_text(self.to_dict(), indent=2))

    @property
    def batch_shape(self) -> tuple:
        """The batch shape of the frames (``()`` for one pair)."""
        return jnp.broadcast_shapes(jnp.shape(self.base)[:-1], jnp.shape(self.platform)[:-1])


def measure(pose: ArrayLike, frames: Frames) -> jax.Array:
    """The pose of {P} in {W} the instrument reports, ``T(base) T(pose) T(platform)``: ``(..., 6)``."""
    return compose(compose(frames.base, pose), frames.platform)


def measure_points(pose: ArrayLike, frames: Frames, targets: ArrayLike) -> jax.Array:
    """Positions in {W} of targets ``(K, 3)`` fixed in {O'}: ``(..., K, 3)``, ``T(base) (p + T t_k)``."""
    rb, tb = pose_matrix(frames.base)
    r, p = pose_matrix(pose)
    local = p[..., None, :] + jnp.einsum("...ij,...kj->...ki", r, jnp.asarray(targets))
    return tb[..., None, :] + jnp.einsum("...ij,...kj->...ki", rb, local)
