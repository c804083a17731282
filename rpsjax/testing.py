"""Known-answer problems for tests and benchmarks (rpsjax's own and a user's pytest suite).

Everything here draws from a NumPy ``Generator`` in a stated box, so that a test says what it
sampled: the paper's error box (+-2.5 deg, +-1.3 mm), its workspace box (z in [1.6, 2.1] m,
psi and theta in [-15, 15] deg), leg lengths in [1.75, 2.15] m.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from .frames import Frames, matrix_pose, measure, measure_points, pose_matrix
from .geometry import Geometry, with_errors
from .solve import fds

#: The paper's error box: angles (rad) and lengths (m).
ERROR_ANGLE = math.radians(2.5)
ERROR_LENGTH = 1.3e-3
#: The workspace box of the accuracy tests: z (m), psi and theta (rad).
TASK_BOX = {"z": (1.6, 2.1), "psi": (-math.radians(15), math.radians(15)), "theta": (-math.radians(15), math.radians(15))}
#: Leg lengths (m) where the paper's manipulator has its working mode.
Q_BOX = (1.75, 2.15)
#: Four reflectors on the paper's platform (m, in {O'}): three near the joints, one raised.
TARGETS = np.array([[0.4, 0.0, 0.05], [-0.2, 0.35, 0.05], [-0.2, -0.35, 0.05], [0.0, 0.0, 0.25]])


def random_errors(rng, n: int | None = None, scale: float = 1.0, nominal: Geometry | None = None) -> Geometry:
    """Random error sets uniform in ``scale`` times the paper's box; leaves ``(n, 3)`` (``(3,)`` for n None).

    Branch 1's ``alpha`` and ``beta`` stay at their nominal values (they fix the frames).
    """
    shape = (3,) if n is None else (n, 3)
    d = lambda s: scale * rng.uniform(-s, s, shape)  # noqa: E731
    frame = np.array([0.0, 1.0, 1.0])
    return with_errors(
        Geometry.nominal() if nominal is None else nominal,
        zeta=d(ERROR_ANGLE), kappa=d(ERROR_ANGLE), gamma=d(ERROR_ANGLE), alpha=d(ERROR_ANGLE) * frame,
        beta=d(ERROR_ANGLE) * frame, r_p=d(ERROR_LENGTH), r_b=d(ERROR_LENGTH), dq=d(ERROR_LENGTH),
    )


def random_tasks(rng, n: int) -> np.ndarray:
    """``(n, 3)`` ``(z, psi, theta)`` uniform in :data:`TASK_BOX`."""
    return np.stack([rng.uniform(*TASK_BOX[k], n) for k in ("z", "psi", "theta")], -1)


def random_q(rng, n: int) -> np.ndarray:
    """``(n, 3)`` leg lengths uniform in :data:`Q_BOX` (m)."""
    return rng.uniform(*Q_BOX, (n, 3))


def random_frames(rng, n: int | None = None) -> Frames:
    """Measurement frames of an instrument anywhere: base origin within 5 m, any heading, tilts
    within +-60 deg; the measured frame within 0.2 m of {O'}, angles within +-30 deg."""
    shape = () if n is None else (n,)
    base = np.concatenate([rng.uniform(-5, 5, shape + (3,)), rng.uniform(-1.05, 1.05, shape + (2,)),
                           rng.uniform(-math.pi, math.pi, shape + (1,))], -1)
    platform = np.concatenate([rng.uniform(-0.2, 0.2, shape + (3,)), rng.uniform(-0.52, 0.52, shape + (3,))], -1)
    return Frames(jnp.asarray(base), jnp.asarray(platform))


def simulate(q, geometry: Geometry, frames: Frames, *, measurement: str = "pose", targets=None,
             noise=(0.0, 0.0), rng=None):
    """What an instrument reports at configurations ``q (..., N, 3)``, with Gaussian noise.

    ``noise``: ``(position m, angle rad)`` standard deviations for poses; its first entry for
    points; pose noise is a random rotation of ``noise[1]`` rad per axis. Returns
    ``(..., N, 6)`` or ``(..., N, K, 3)`` and the FDS convergence ``(..., N)`` (a reading where
    it is False is meaningless: draw ``q`` with :func:`reachable_q`).
    Geometry and frames leaves with a leading batch broadcast against ``q``'s leading axes.
    """
    expand = lambda a: jnp.asarray(a)[..., None, :]  # noqa: E731  (one per calibration, over N)
    g = geometry if not geometry.batch_shape else jax.tree_util.tree_map(expand, geometry)
    fr = frames if not frames.batch_shape else Frames(expand(frames.base), expand(frames.platform))
    sol = fds(q, g)
    noise = np.broadcast_to(np.asarray(noise, float), (2,))
    if measurement == "pose":
        if rng is not None and noise.any():
            # position noise, and a small random rotation (noise[1] rad per axis, in {W})
            rot, t = (np.asarray(a) for a in pose_matrix(measure(sol.pose, fr)))
            t = t + rng.normal(size=t.shape) * noise[0]
            w = rng.normal(size=t.shape) * noise[1]
            rot = np.einsum("...ij,...jk->...ik", _exp_so3(w), rot)
            out = np.array(matrix_pose(jnp.asarray(rot), jnp.asarray(t)))
        else:
            out = np.array(measure(sol.pose, fr))
    else:
        out = np.array(measure_points(sol.pose, fr, targets))
        if rng is not None and noise[0] > 0:
            out = out + rng.normal(size=out.shape) * noise[0]
    return out, np.asarray(sol.converged)


def _exp_so3(w):
    """Rotation matrices ``(..., 3, 3)`` of rotation vectors ``(..., 3)`` (Rodrigues)."""
    theta = np.linalg.norm(w, axis=-1)[..., None, None]
    k = np.zeros(w.shape[:-1] + (3, 3))
    k[..., 0, 1], k[..., 0, 2], k[..., 1, 2] = -w[..., 2], w[..., 1], -w[..., 0]
    k = k - np.swapaxes(k, -1, -2)
    safe = np.where(theta > 0, theta, 1.0)
    return (np.eye(3) + np.sin(safe) / safe * k + (1 - np.cos(safe)) / safe ** 2 * k @ k)


def reachable_q(rng, geometry: Geometry, n: int) -> np.ndarray:
    """``(..., n, 3)`` random leg lengths in :data:`Q_BOX` that ``geometry`` (leaves ``(..., 3)``)
    assembles in its working mode; rows where the FDS finds no solution are drawn again."""
    batch = geometry.batch_shape
    q = rng.uniform(*Q_BOX, batch + (n, 3))
    g = geometry if not batch else jax.tree_util.tree_map(lambda a: jnp.asarray(a)[..., None, :], geometry)
    for _ in range(100):
        bad = ~np.asarray(fds(q, g).converged)
        if not bad.any():
            return q
        q[bad] = rng.uniform(*Q_BOX, (int(bad.sum()), 3))
    raise RuntimeError("could not draw reachable leg lengths")
