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

from . import _measurements as meas
from ._frames import INSTRUMENT_BOX, Frames, measure, pose_matrix
from ._geometry import ERROR_ANGLE, ERROR_LENGTH, STROKE, WORKSPACE_TILT_DEG, WORKSPACE_Z, Geometry, with_errors
from ._solve import fds

_TILT = math.radians(WORKSPACE_TILT_DEG)
#: The workspace box of the accuracy tests: z (m), psi and theta (rad).
TASK_BOX = {"z": WORKSPACE_Z, "psi": (-_TILT, _TILT), "theta": (-_TILT, _TILT)}
#: Leg lengths (m) where the paper's manipulator has its working mode.
Q_BOX = STROKE
#: Four reflectors on the paper's platform (m, in {O'}): three near the joints, one raised.
TARGETS = np.array([[0.4, 0.0, 0.05], [-0.2, 0.35, 0.05], [-0.2, -0.35, 0.05], [0.0, 0.0, 0.25]])


def compiled_solvers() -> int:
    """How many batched FDS/IDS programs this process holds compiled (for tests that a call
    compiles nothing new: the count before and after)."""
    from . import _solve as solve

    return solve.solve_batch.programs()


def random_errors(rng, n: int | None = None, scale: float = 1.0, nominal: Geometry | None = None) -> Geometry:
    """Random error sets uniform in ``scale`` times the paper's box; leaves ``(n, 3)`` (``(3,)`` for n None).

    Branch 1's ``alpha`` and ``beta`` stay at their nominal values (they fix the frames).
    """
    shape = (3,) if n is None else (n, 3)
    d = lambda s: scale * rng.uniform(-s, s, shape)  # noqa: E731
    frame = np.array([0.0, 1.0, 1.0])
    return with_errors(
        Geometry.nominal() if nominal is None else nominal,
        zeta=d(ERROR_ANGLE),
        kappa=d(ERROR_ANGLE),
        gamma=d(ERROR_ANGLE),
        alpha=d(ERROR_ANGLE) * frame,
        beta=d(ERROR_ANGLE) * frame,
        r_p=d(ERROR_LENGTH),
        r_b=d(ERROR_LENGTH),
        dq=d(ERROR_LENGTH),
    )


def random_tasks(rng, n: int) -> np.ndarray:
    """``(n, 3)`` ``(z, psi, theta)`` uniform in :data:`TASK_BOX`."""
    return np.stack([rng.uniform(*TASK_BOX[k], n) for k in ("z", "psi", "theta")], -1)


def random_q(rng, n: int) -> np.ndarray:
    """``(n, 3)`` leg lengths uniform in :data:`Q_BOX` (m)."""
    return rng.uniform(*Q_BOX, (n, 3))


def random_frames(rng, n: int | None = None) -> Frames:
    """Measurement frames of an instrument anywhere, uniform in the box a calibration study draws
    them from (base origin within 5 m, any heading, tilts within +-60 deg; the measured frame
    within 0.2 m of {O'}, angles within +-30 deg)."""
    shape = () if n is None else (n,)
    base, platform = (rng.uniform(-1.0, 1.0, shape + (6,)) * np.asarray(INSTRUMENT_BOX[k]) for k in ("base", "platform"))
    return Frames(jnp.asarray(base), jnp.asarray(platform))


def simulate(
    q,
    geometry: Geometry,
    frames: Frames,
    *,
    measurement: str | meas.Measurement = "pose",
    targets=None,
    noise=(0.0, 0.0),
    rng=None,
):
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
    kind = meas.kind(measurement)
    out = np.array(kind.model(sol.pose, fr, targets))
    if rng is not None and noise[: kind.sigma_count].any():
        out = np.asarray(kind.noisy(out, rng.normal(size=out.shape), noise))
    return out, np.asarray(sol.converged)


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


def central_difference(f, x, h) -> np.ndarray:
    """Central differences of ``f`` (array -> array) at ``x``: ``f(x).shape + (x.size,)``, ``h`` one
    step or one per entry of ``x`` (in ``x``'s units)."""
    x = np.asarray(x, float)
    h = np.broadcast_to(np.asarray(h, float), x.shape)
    cols = []
    for j in range(x.size):
        e = np.zeros_like(x)
        e.flat[j] = h.flat[j]
        cols.append((np.asarray(f(x + e)) - np.asarray(f(x - e))) / (2 * h.flat[j]))
    return np.stack(cols, -1)


def assert_matches_differences(jac, fd, rtol: float = 1e-6, floor: float = 1e-8) -> None:
    """Every entry of ``jac`` within ``rtol`` of the finite differences ``fd`` where ``|fd|`` is
    above ``floor`` times its largest entry (below that, the differences are rounding)."""
    jac, fd = np.asarray(jac), np.asarray(fd)
    big = np.abs(fd) > floor * np.max(np.abs(fd))
    rel = np.abs(jac - fd)[big] / np.abs(fd)[big]
    assert np.max(rel) <= rtol, f"largest relative difference {np.max(rel):.3g} > {rtol:g}"


def fd_identification_jacobian(q, geometry: Geometry, frames: Frames, h: float = 1e-6) -> np.ndarray:
    """Central differences of the ``6N`` pose readings at ``q (N, 3)`` with respect to the 34
    calibration parameters ``(6N, 34)``: positions in m, the orientation change as a rotation
    vector in rad; columns per m or per rad. Independent of rpsjax's implicit derivatives (only
    its FDS is used), as a reference for the identification Jacobian."""
    from ._calibration import pack
    from ._geometry import with_parameters

    theta0 = np.asarray(pack(geometry, frames))
    p = len(theta0)
    thetas = np.concatenate([theta0 + h * np.eye(p), theta0 - h * np.eye(p)])  # (2P, P): +h, then -h
    poses = np.stack([np.asarray(fds(jnp.asarray(q), with_parameters(geometry, jnp.asarray(th[:22]))).pose) for th in thetas])
    # (the readings of every perturbation in one call, from NumPy arrays)
    rot, t = pose_matrix(np.asarray(measure(poses, Frames(thetas[:, None, 22:28], thetas[:, None, 28:34]))))
    d = np.einsum("cnij,cnkj->cnik", rot[:p], rot[p:])
    w = 0.5 * np.stack([d[..., 2, 1] - d[..., 1, 2], d[..., 0, 2] - d[..., 2, 0], d[..., 1, 0] - d[..., 0, 1]], -1)
    return (np.concatenate([t[:p] - t[p:], w], -1).reshape(p, -1) / (2 * h)).T


# ---------------------------------------------------------------------------- NumPy reference model


def numpy_rotation(a: float, axis: str) -> np.ndarray:
    """The elementary rotation about ``axis`` ("x", "y" or "z") by ``a`` rad, ``(3, 3)``."""
    c, s = np.cos(a), np.sin(a)
    return {
        "x": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
        "y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
        "z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]),
    }[axis]


def _numpy_rotation_derivative(a: float, axis: str) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return {
        "x": np.array([[0, 0, 0], [0, -s, -c], [0, c, -s]]),
        "y": np.array([[-s, 0, c], [0, 0, 0], [-c, 0, -s]]),
        "z": np.array([[-s, -c, 0], [c, -s, 0], [0, 0, 0]]),
    }[axis]


def numpy_geometry(geometry: Geometry, k: int | None = None) -> dict:
    """A Geometry's fields as NumPy ``(3,)`` arrays (problem ``k`` of a batched one)."""
    from ._geometry import FIELDS

    return {
        f: np.asarray(getattr(geometry, f), float) if k is None else np.asarray(getattr(geometry, f), float)[k] for f in FIELDS
    }


def numpy_leg(g: dict, i: int) -> tuple:
    """Leg ``i``'s fixed parts in NumPy, from the paper: the base joint ``b_i`` (m), the revolute
    joint's frame ``Rz(beta) Rx(pi/2 + zeta) Ry(kappa)`` and the prismatic axis
    ``Ry(pi/2 + gamma) (0, 0, 1)``; the spherical joint is ``b_i + frame Rz(lam) axis (q + dq)``.
    ``g`` from :func:`numpy_geometry`; one problem."""
    rot = numpy_rotation
    b = g["r_b"][i] * np.array([np.cos(g["beta"][i]), np.sin(g["beta"][i]), 0.0])
    frame = rot(g["beta"][i], "z") @ rot(np.pi / 2 + g["zeta"][i], "x") @ rot(g["kappa"][i], "y")
    return b, frame, rot(np.pi / 2 + g["gamma"][i], "y") @ np.array([0.0, 0.0, 1.0])


def numpy_loop(pose, q, lam, g: dict) -> np.ndarray:
    """The 9 loop equations written out in NumPy from the paper (leg side minus platform side, m):
    ``b_i + Rz(beta) Rx(pi/2 + zeta) Ry(kappa) Rz(lam) Ry(pi/2 + gamma) (0, 0, q + dq) - (p + T a'_i)``,
    ``T = Ry(theta) Rx(psi) Rz(phi)``. ``g`` from :func:`numpy_geometry`; one problem."""
    return numpy_loop_jacobian(pose, q, lam, g)[0]


def numpy_loop_jacobian(pose, q, lam, g: dict):
    """:func:`numpy_loop` and its analytic partial derivatives with respect to the pose
    ``(9, 6)``, the leg variables ``q (9, 3)`` and the revolute angles ``lam (9, 3)``."""
    x, y, z, psi, theta, phi = (float(v) for v in pose)
    rot = numpy_rotation
    ry, rx, rz = rot(theta, "y"), rot(psi, "x"), rot(phi, "z")
    t = ry @ rx @ rz
    dt = (
        ry @ _numpy_rotation_derivative(psi, "x") @ rz,
        _numpy_rotation_derivative(theta, "y") @ rx @ rz,
        ry @ rx @ _numpy_rotation_derivative(phi, "z"),
    )
    res, d_pose, d_q, d_lam = np.zeros(9), np.zeros((9, 6)), np.zeros((9, 3)), np.zeros((9, 3))
    for i in range(3):
        rows = slice(3 * i, 3 * i + 3)
        b, frame, axis = numpy_leg(g, i)
        a = g["r_p"][i] * np.array([np.cos(g["alpha"][i]), np.sin(g["alpha"][i]), 0.0])
        length = q[i] + g["dq"][i]
        res[rows] = b + frame @ rot(lam[i], "z") @ axis * length - (np.array([x, y, z]) + t @ a)
        d_pose[rows, :3] = -np.eye(3)
        for k in range(3):
            d_pose[rows, 3 + k] = -(dt[k] @ a)
        d_q[rows, i] = frame @ rot(lam[i], "z") @ axis
        d_lam[rows, i] = frame @ _numpy_rotation_derivative(lam[i], "z") @ axis * length
    return res, d_pose, d_q, d_lam
