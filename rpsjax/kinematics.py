"""Pure kinematic functions of the ideal and extended 3-RPS models (paper §2).

Shapes: a pose is ``(..., 6)`` as ``(x, y, z, psi, theta, phi)``; joint variables ``q`` and
``lam`` are ``(..., 3)``; points are ``(..., 3, 3)`` indexed ``[..., branch, xyz]``. Metres and
radians throughout. Every function broadcasts its arguments against the Geometry's batch shape.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from .geometry import Geometry


def rot_x(a):
    """Rotation about X, ``(...,) -> (..., 3, 3)``."""
    c, s, o, z = jnp.cos(a), jnp.sin(a), jnp.ones_like(a), jnp.zeros_like(a)
    return jnp.stack([o, z, z, z, c, -s, z, s, c], -1).reshape(jnp.shape(a) + (3, 3))


def rot_y(a):
    """Rotation about Y, ``(...,) -> (..., 3, 3)``."""
    c, s, o, z = jnp.cos(a), jnp.sin(a), jnp.ones_like(a), jnp.zeros_like(a)
    return jnp.stack([c, z, s, z, o, z, -s, z, c], -1).reshape(jnp.shape(a) + (3, 3))


def rot_z(a):
    """Rotation about Z, ``(...,) -> (..., 3, 3)``."""
    c, s, o, z = jnp.cos(a), jnp.sin(a), jnp.ones_like(a), jnp.zeros_like(a)
    return jnp.stack([c, -s, z, s, c, z, z, z, o], -1).reshape(jnp.shape(a) + (3, 3))


def _rotation_entries(psi, theta, phi):
    # The entries of T = Ry(theta) Rx(psi) Rz(phi) as written out in paper eq. 1.
    cps, sps, cth, sth, cph, sph = jnp.cos(psi), jnp.sin(psi), jnp.cos(theta), jnp.sin(theta), jnp.cos(phi), jnp.sin(phi)
    return (
        (cth * cph + sps * sth * sph, -cth * sph + sps * sth * cph, cps * sth),
        (cps * sph, cps * cph, -sps),
        (-sth * cph + sps * cth * sph, sth * sph + sps * cth * cph, cps * cth),
    )


def platform_rotation(psi, theta, phi):
    """``T = Ry(theta) Rx(psi) Rz(phi)`` (paper eq. 1), ``(...,) -> (..., 3, 3)``."""
    rows = _rotation_entries(*jnp.broadcast_arrays(psi, theta, phi))
    return jnp.stack([jnp.stack(row, -1) for row in rows], -2)


def base_points(geometry: Geometry):
    """``b_i = r_b[i] (cos beta_i, sin beta_i, 0)``, shape ``(..., 3, 3)``."""
    g = geometry
    return jnp.stack([g.r_b * jnp.cos(g.beta), g.r_b * jnp.sin(g.beta), jnp.zeros_like(g.r_b)], -1)


def platform_points(geometry: Geometry):
    """``a'_i = r_p[i] (cos alpha_i, sin alpha_i, 0)`` in {O'}, shape ``(..., 3, 3)``."""
    g = geometry
    return jnp.stack([g.r_p * jnp.cos(g.alpha), g.r_p * jnp.sin(g.alpha), jnp.zeros_like(g.r_p)], -1)


def revolute_frames(geometry: Geometry):
    """``Rz(beta_i) Rx(pi/2 + zeta_i) Ry(kappa_i)``: frame {V_i} of each revolute joint, ``(..., 3, 3, 3)``.

    Its third column is the revolute axis in {O}.
    """
    g = geometry
    return rot_z(g.beta) @ rot_x(jnp.pi / 2 + g.zeta) @ rot_y(g.kappa)


class LoopConstants(NamedTuple):
    """Geometry-only factors of the loop equations, computed once per solve."""

    b: jax.Array  # (..., 3, 3) base points b_i
    frames: jax.Array  # (..., 3, 3, 3) revolute frames Rz(beta) Rx(pi/2 + zeta) Ry(kappa)
    cos_gamma: jax.Array  # (..., 3)
    sin_gamma: jax.Array  # (..., 3)
    a: jax.Array  # (..., 3, 3) platform points a'_i in {O'}
    dq: jax.Array  # (..., 3)


def loop_constants(geometry: Geometry) -> LoopConstants:
    """The geometry-only factors of :func:`loop_residual`."""
    g = geometry
    return LoopConstants(
        base_points(g), revolute_frames(g), jnp.cos(g.gamma), jnp.sin(g.gamma), platform_points(g), g.dq
    )


def _leg_directions(lam, c: LoopConstants):
    # Rz(lam) Ry(pi/2 + gamma) e_z = (cos lam cos gamma, sin lam cos gamma, -sin gamma), then the
    # revolute frame. Written per component (no tiny matrix products): it is the solver's hot
    # path, and autodiff of this form is several times faster than of stacked 3x3 products.
    branches = []
    for i in range(3):
        cg = c.cos_gamma[..., i]
        d = (jnp.cos(lam[..., i]) * cg, jnp.sin(lam[..., i]) * cg, -c.sin_gamma[..., i])
        m = c.frames[..., i, :, :]
        branches.append(jnp.stack([m[..., r, 0] * d[0] + m[..., r, 1] * d[1] + m[..., r, 2] * d[2] for r in range(3)], -1))
    return jnp.stack(branches, -2)


def leg_directions(lam, geometry: Geometry):
    """Unit prismatic axis of each leg in {O}, ``(..., 3, 3)``.

    ``Rz(beta) Rx(pi/2 + zeta) Ry(kappa) Rz(lam) Ry(pi/2 + gamma) e_z``; the last two factors
    applied to ``e_z`` give ``(cos lam cos gamma, sin lam cos gamma, -sin gamma)``.
    """
    return _leg_directions(lam, loop_constants(geometry))


def _leg_joints(q, lam, c: LoopConstants):
    return c.b + (q + c.dq)[..., None] * _leg_directions(lam, c)


def _platform_joints(pose, c: LoopConstants):
    x, y, z, psi, theta, phi = (pose[..., k] for k in range(6))
    t = _rotation_entries(psi, theta, phi)
    p = (x, y, z)
    branches = []
    for i in range(3):
        a = c.a[..., i, :]
        branches.append(jnp.stack([p[r] + t[r][0] * a[..., 0] + t[r][1] * a[..., 1] + t[r][2] * a[..., 2] for r in range(3)], -1))
    return jnp.stack(branches, -2)


def leg_joints(q, lam, geometry: Geometry):
    """Spherical joint centres from the leg side (paper §2.3.1), ``(..., 3, 3)``.

    ``A_i = b_i + Rz(beta_i) Rx(pi/2 + zeta_i) Ry(kappa_i) Rz(lam_i) Ry(pi/2 + gamma_i) (0, 0, q_i + dq_i)``.
    """
    return _leg_joints(q, lam, loop_constants(geometry))


def spherical_joints(pose, geometry: Geometry):
    """Spherical joint centres from the platform side, ``A_i = p + T a'_i``, ``(..., 3, 3)``.

    Args:
      pose: ``(..., 6)`` as ``(x, y, z, psi, theta, phi)``.
    """
    return _platform_joints(jnp.asarray(pose), loop_constants(geometry))


def leg_vectors_local(pose, c: LoopConstants):
    """``v_i = M_i^T (A_i - b_i)``: each leg vector B_i -> A_i in its revolute frame {V_i}, ``(..., 3, 3)``.

    The loop closes exactly when ``v_i = (q_i + dq_i) (cos lam_i cos gamma_i, sin lam_i cos gamma_i,
    -sin gamma_i)``, so ``|v_i|`` is the leg length and ``atan2(v_iy, v_ix)`` is ``lam_i``.
    """
    w = _platform_joints(pose, c) - c.b
    branches = []
    for i in range(3):
        m = c.frames[..., i, :, :]
        branches.append(jnp.stack([m[..., 0, j] * w[..., i, 0] + m[..., 1, j] * w[..., i, 1] + m[..., 2, j] * w[..., i, 2]
                                   for j in range(3)], -1))
    return jnp.stack(branches, -2)


def loop_residual_from_constants(pose, q, lam, c: LoopConstants):
    """:func:`loop_residual` with the geometry factors precomputed, ``(..., 9)``."""
    diff = _leg_joints(q, lam, c) - _platform_joints(pose, c)
    return diff.reshape(diff.shape[:-2] + (9,))


def loop_residual(pose, q, lam, geometry: Geometry):
    """The 9 loop-closure equations, leg side minus platform side, ``(..., 9)`` in metres."""
    return loop_residual_from_constants(pose, q, lam, loop_constants(geometry))


def leg_variables(pose, geometry: Geometry):
    """``(q, lam)`` that close each leg at a pose, for the ideal leg model.

    Exact when ``zeta = kappa = gamma = 0``; otherwise a start point for the extended solve.
    ``lam`` is the leg's angle from the outward radial direction in the branch's vertical plane.
    Returns two ``(..., 3)`` arrays.
    """
    g = geometry
    leg = spherical_joints(pose, geometry) - base_points(geometry)
    radial = leg[..., 0] * jnp.cos(g.beta) + leg[..., 1] * jnp.sin(g.beta)
    q = jnp.linalg.norm(leg, axis=-1) - g.dq
    lam = jnp.arctan2(leg[..., 2], radial)
    return q, lam


def ideal_pose(task, geometry: Geometry):
    """Closed-form ideal IDS: the full pose from ``task = (z, psi, theta)``, ``(..., 3) -> (..., 6)``.

    Each ideal leg moves in the vertical plane through O and B_i, so ``n_i . A_i = 0`` with
    ``n_i = (-sin beta_i, cos beta_i, 0)``. The three equations are linear in ``(x, y)`` and in
    ``(cos phi, sin phi)``: eliminating ``(x, y)`` leaves ``c P + s Q = 0``, solved by ``atan2``
    (the root with ``cos phi > 0``, the working mode), then ``(x, y)`` by back-substitution.
    Uses ``r_p``, ``alpha``, ``beta`` of the geometry; ignores the other fields.
    """
    task = jnp.asarray(task)
    g = geometry
    z, psi, theta = task[..., 0], task[..., 1], task[..., 2]
    m = rot_y(theta) @ rot_x(psi)  # (..., 3, 3); T = m Rz(phi)
    sb, cb = jnp.sin(g.beta), jnp.cos(g.beta)  # (..., 3)
    ax, ay = g.r_p * jnp.cos(g.alpha), g.r_p * jnp.sin(g.alpha)
    # T a' = m[:, :2] @ (c ax - s ay, s ax + c ay) = c u + s v with
    m0x, m1x = m[..., 0, 0, None], m[..., 0, 1, None]
    m0y, m1y = m[..., 1, 0, None], m[..., 1, 1, None]
    ux, vx = m0x * ax + m1x * ay, -m0x * ay + m1x * ax
    uy, vy = m0y * ax + m1y * ay, -m0y * ay + m1y * ax
    # n_i . A_i = -sb x + cb y + c P_i + s Q_i
    p = -sb * ux + cb * uy
    qq = -sb * vx + cb * vy
    # w annihilates the (x, y) columns: w = (-sb) x (cb), a cross product of the two columns.
    n0, n1 = -sb, cb
    w = jnp.stack(
        [
            n0[..., 1] * n1[..., 2] - n0[..., 2] * n1[..., 1],
            n0[..., 2] * n1[..., 0] - n0[..., 0] * n1[..., 2],
            n0[..., 0] * n1[..., 1] - n0[..., 1] * n1[..., 0],
        ],
        -1,
    )
    wp, wq = jnp.sum(w * p, -1), jnp.sum(w * qq, -1)
    # c wp + s wq = 0  ->  (c, s) = sigma (wq, -wp) / |.|, with sigma choosing cos phi > 0.
    sigma = jnp.where(wq < 0, -1.0, 1.0)
    phi = jnp.arctan2(-sigma * wp, sigma * wq)
    c, s = jnp.cos(phi), jnp.sin(phi)
    rhs = -(c[..., None] * p + s[..., None] * qq)  # n_i . (x, y) = rhs_i
    # Least squares on the 3 (consistent) equations: 2x2 normal equations.
    a11, a12, a22 = jnp.sum(n0 * n0, -1), jnp.sum(n0 * n1, -1), jnp.sum(n1 * n1, -1)
    b1, b2 = jnp.sum(n0 * rhs, -1), jnp.sum(n1 * rhs, -1)
    det = a11 * a22 - a12 * a12
    x = (a22 * b1 - a12 * b2) / det
    y = (a11 * b2 - a12 * b1) / det
    x, y, z, psi, theta = jnp.broadcast_arrays(x, y, z, psi, theta)
    phi = jnp.broadcast_to(phi, x.shape)
    return jnp.stack([x, y, z, psi, theta, phi], -1)


def safe_norm(v, axis=-1):
    """Euclidean norm whose derivative at the zero vector is 0 instead of NaN."""
    sq = jnp.sum(v * v, axis=axis)
    pos = sq > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


def joint_displacement(joints, joints_ref):
    """The paper's metric: sum over branches of ``|A_i - A_i_ref|``, ``(..., 3, 3) -> (...)`` metres."""
    return jnp.sum(safe_norm(joints - joints_ref), axis=-1)
