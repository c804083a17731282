"""Pure kinematic functions of the ideal and extended 3-RPS models (paper §2).

Shapes: a pose is ``(..., 6)`` as ``(x, y, z, psi, theta, phi)``; joint variables ``q`` and
``lam`` are ``(..., 3)``; points are ``(..., 3, 3)`` indexed ``[..., branch, xyz]``. Metres and
radians throughout. Every function broadcasts its arguments against the Geometry's batch shape.

Inside, the loop equations are written per component: a vector is a tuple of three arrays and a
matrix a tuple of three rows, every entry an array over the batch. This is the solver's hot
path; in this form XLA compiles each equation to a few contiguous vector loops, several times
faster than stacked 3x3 products under ``vmap``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from ._fusion import arctan2, cos_sin, cos_sin_each
from ._geometry import Geometry
from ._vec import cross, dot, mtv, mv, sub, unit

# ---------------------------------------------------------------------------- component form


def _rx(a):
    c, s = cos_sin(a)
    return ((1.0, 0.0, 0.0), (0.0, c, -s), (0.0, s, c))


def _ry(a):
    c, s = cos_sin(a)
    return ((c, 0.0, s), (0.0, 1.0, 0.0), (-s, 0.0, c))


def _rz(a):
    c, s = cos_sin(a)
    return ((c, -s, 0.0), (s, c, 0.0), (0.0, 0.0, 1.0))


def rotation_entries(psi, theta, phi):
    """The entries of ``T = Ry(theta) Rx(psi) Rz(phi)`` (rows of arrays)."""
    return rotation_from(*sum(cos_sin_each(psi, theta, phi), ()))


def rotation_rates(psi, theta):
    """The angular velocities of ``T = Ry(theta) Rx(psi) Rz(phi)`` per unit rate of ``psi, theta,
    phi`` (three 3-tuples), in the frame ``T`` maps into: ``dT / d angle = [w]x T``."""
    (cps, sps), (cth, sth) = cos_sin_each(psi, theta)
    return (cth, 0.0, -sth), (0.0, 1.0, 0.0), (sth * cps, -sps, cth * cps)


def rotation_from(cps, sps, cth, sth, cph, sph):
    # T from the cosines and sines of psi, theta, phi, as written out in paper eq. 1.
    return (
        (cth * cph + sps * sth * sph, -cth * sph + sps * sth * cph, cps * sth),
        (cps * sph, cps * cph, -sps),
        (-sth * cph + sps * cth * sph, sth * sph + sps * cth * cph, cps * cth),
    )


def euler_angles(t):
    """``(psi, theta, phi)`` of a rotation given by rows, ``T = Ry(theta) Rx(psi) Rz(phi)`` with
    ``psi`` in ``[-pi/2, pi/2]``: ``T_23 = -sin psi``, ``T_13 / T_33 = tan theta``, ``T_21 / T_22 = tan phi``."""
    psi = arctan2(-t[1][2], jnp.sqrt(t[0][2] * t[0][2] + t[2][2] * t[2][2]))
    return psi, arctan2(t[0][2], t[2][2]), arctan2(t[1][0], t[1][1])


class Branch(NamedTuple):
    """Geometry-only factors of one branch's loop equation (entries: arrays over the batch)."""

    b: tuple  # (b_x, b_y) of B_i in {O}
    radial: tuple  # (cos beta_i, sin beta_i)
    frame: tuple  # 3x3 rows of Rz(beta) Rx(pi/2 + zeta) Ry(kappa): the revolute frame {V_i}
    cos_gamma: jax.Array
    sin_gamma: jax.Array
    a: tuple  # (a'_x, a'_y) of A_i in {O'}
    dq: jax.Array


def _frame(cb, sb, cz, sz, ck, sk):
    """Rows of ``Rz(beta) Rx(pi/2 + zeta) Ry(kappa)`` from the cosines and sines of beta, zeta, kappa.

    Written out (``cos(pi/2 + zeta) = -sin zeta``, ``sin(pi/2 + zeta) = cos zeta``): the product
    of the three rotations as arrays would multiply by their zeros and ones too.
    """
    scz, ccz = sb * cz, cb * cz
    return (
        (cb * ck - scz * sk, sb * sz, cb * sk + scz * ck),
        (sb * ck + ccz * sk, -cb * sz, sb * sk - ccz * ck),
        (sz * sk, cz, -sz * ck),
    )


_ANGLES = ("beta", "alpha", "zeta", "kappa", "gamma")  # the fields a Branch takes the cosine and sine of


def branch(r_b, r_p, alpha, beta, zeta, kappa, gamma, dq) -> Branch:
    """One branch's factors from its eight parameters (arrays of any common shape)."""
    return _branch(r_b, r_p, dq, cos_sin_each(beta, alpha, zeta, kappa, gamma), jnp.result_type(beta, float))


def _branch(r_b, r_p, dq, trig, dtype) -> Branch:
    """:func:`branch` from the cosines and sines of beta, alpha, zeta, kappa, gamma."""
    (cb, sb), (ca, sa), (cz, sz), (ck, sk), (cg, sg) = trig
    br = Branch((r_b * cb, r_b * sb), (cb, sb), _frame(cb, sb, cz, sz, ck, sk), cg, sg, (r_p * ca, r_p * sa), dq)
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), br)


def branches(geometry: Geometry, axis: int = -1) -> tuple:
    """The three Branch factors; ``axis`` is the geometry's branch axis (-1, or 0 for batch-last)."""
    take = (lambda x, i: x[..., i]) if axis == -1 else (lambda x, i: x[i])
    field = lambda f: jnp.asarray(getattr(geometry, f))  # noqa: E731
    trig = cos_sin_each(*(field(f) for f in _ANGLES))  # (all three branches at once)
    dtype = jnp.result_type(field("beta"), float)
    return tuple(
        _branch(
            take(field("r_b"), i), take(field("r_p"), i), take(field("dq"), i), [(take(c, i), take(s, i)) for c, s in trig], dtype
        )
        for i in range(3)
    )


def leg_point(br: Branch, q, lam):
    """A_i from the leg side: ``b_i + (q_i + dq_i) M_i (cos lam cos gamma, sin lam cos gamma, -sin gamma)``."""
    return leg_point_and_rate(br, q, lam)[0]


def leg_point_and_rate(br: Branch, q, lam):
    """:func:`leg_point` and its derivative by ``lam``, ``(q_i + dq_i) M_i (-sin lam cos gamma,
    cos lam cos gamma, 0)``: two 3-tuples."""
    length = q + br.dq
    c, s = cos_sin(lam)
    d = mv(br.frame, (c * br.cos_gamma, s * br.cos_gamma, -br.sin_gamma))
    u, w = -s * br.cos_gamma, c * br.cos_gamma
    rate = tuple(length * (row[0] * u + row[1] * w) for row in br.frame)
    return (br.b[0] + length * d[0], br.b[1] + length * d[1], length * d[2]), rate


def platform_point(br: Branch, p, t):
    """A_i from the platform side, ``p + T a'_i``, for position ``p`` and rotation entries ``t``."""
    return tuple(p[r] + t[r][0] * br.a[0] + t[r][1] * br.a[1] for r in range(3))


def leg_local(br: Branch, point):
    """``v_i = M_i^T (A_i - b_i)``: the leg vector B_i -> A_i in the revolute frame {V_i}.

    The loop closes exactly when ``v_i = (q_i + dq_i) (cos lam cos gamma, sin lam cos gamma,
    -sin gamma)``: ``|v_i|`` is the leg length and ``atan2(v_iy, v_ix)`` is ``lam_i``.
    """
    return mtv(br.frame, (point[0] - br.b[0], point[1] - br.b[1], point[2]))


def _triangle_frame(p0, p1, p2):
    e1 = unit(sub(p1, p0))
    e3 = unit(cross(sub(p1, p0), sub(p2, p0)))
    return (e1, cross(e3, e1), e3)  # rows


def pose_from_points(points, branch_factors):
    """The pose carrying the platform points ``a'_i`` onto ``points`` (three 3-tuples).

    Exact when the triangles are congruent: ``T = F_O^T F_O'`` from the two triangle frames,
    ``p`` from the centroids, then the angles of ``T = Ry(theta) Rx(psi) Rz(phi)``:
    ``T_23 = -sin psi``, ``T_13 / T_33 = tan theta``, ``T_21 / T_22 = tan phi``. Returns 6 arrays.
    """
    zero = jnp.zeros_like(branch_factors[0].a[0])
    plat = [(br.a[0], br.a[1], zero) for br in branch_factors]
    fb, fp = _triangle_frame(*points), _triangle_frame(*plat)
    t = tuple(tuple(sum(fb[k][r] * fp[k][c] for k in range(3)) for c in range(3)) for r in range(3))
    cb = tuple(sum(pt[r] for pt in points) / 3.0 for r in range(3))
    cp = tuple(sum(pt[r] for pt in plat) / 3.0 for r in range(3))
    p = sub(cb, mv(t, cp))
    return (*p, *euler_angles(t))


def loop_equations(pose, q, lam, branch_factors):
    """The 9 loop equations (leg side minus platform side) as a list of 9 arrays, metres."""
    t = rotation_entries(pose[3], pose[4], pose[5])
    out = []
    for i, br in enumerate(branch_factors):
        out += list(sub(leg_point(br, q[i], lam[i]), platform_point(br, pose[:3], t)))
    return out


# ---------------------------------------------------------------------------- array form


def _stack_points(points):
    return jnp.stack([jnp.stack(jnp.broadcast_arrays(*pt), -1) for pt in points], -2)


def rot_x(a):
    """Rotation about X, ``(...,) -> (..., 3, 3)``."""
    return _stack_matrix(_rx(a), a)


def rot_y(a):
    """Rotation about Y, ``(...,) -> (..., 3, 3)``."""
    return _stack_matrix(_ry(a), a)


def rot_z(a):
    """Rotation about Z, ``(...,) -> (..., 3, 3)``."""
    return _stack_matrix(_rz(a), a)


def _stack_matrix(m, like):
    shape = jnp.shape(like)
    for row in m:
        for x in row:
            shape = jnp.broadcast_shapes(shape, jnp.shape(x))
    return jnp.stack(
        [jnp.stack([jnp.broadcast_to(jnp.asarray(x, jnp.result_type(like, float)), shape) for x in row], -1) for row in m], -2
    )


def platform_rotation(psi: ArrayLike, theta: ArrayLike, phi: ArrayLike) -> jax.Array:
    """``T = Ry(theta) Rx(psi) Rz(phi)`` (paper eq. 1), ``(...,) -> (..., 3, 3)``."""
    psi, theta, phi = jnp.broadcast_arrays(psi, theta, phi)
    return _stack_matrix(rotation_entries(psi, theta, phi), psi)


def base_points(geometry: Geometry):
    """``b_i = r_b[i] (cos beta_i, sin beta_i, 0)``, shape ``(..., 3, 3)``."""
    return _stack_points([(br.b[0], br.b[1], jnp.zeros_like(br.b[0])) for br in branches(geometry)])


def platform_points(geometry: Geometry):
    """``a'_i = r_p[i] (cos alpha_i, sin alpha_i, 0)`` in {O'}, shape ``(..., 3, 3)``."""
    return _stack_points([(br.a[0], br.a[1], jnp.zeros_like(br.a[0])) for br in branches(geometry)])


def revolute_frames(geometry: Geometry):
    """``Rz(beta_i) Rx(pi/2 + zeta_i) Ry(kappa_i)``: frame {V_i} of each revolute joint, ``(..., 3, 3, 3)``.

    Its third column is the revolute axis in {O}.
    """
    return jnp.stack([_stack_matrix(br.frame, br.cos_gamma) for br in branches(geometry)], -3)


def split(x, n):
    x = jnp.asarray(x)
    return [x[..., k] for k in range(n)]


def leg_joints(q: ArrayLike, lam: ArrayLike, geometry: Geometry) -> jax.Array:
    """Spherical joint centres from the leg side (paper §2.3.1), ``(..., 3, 3)``.

    ``A_i = b_i + Rz(beta_i) Rx(pi/2 + zeta_i) Ry(kappa_i) Rz(lam_i) Ry(pi/2 + gamma_i) (0, 0, q_i + dq_i)``.
    """
    q, lam = split(q, 3), split(lam, 3)
    return _stack_points([leg_point(br, q[i], lam[i]) for i, br in enumerate(branches(geometry))])


def spherical_joints(pose: ArrayLike, geometry: Geometry) -> jax.Array:
    """Spherical joint centres from the platform side, ``A_i = p + T a'_i``, ``(..., 3, 3)``.

    Args:
      pose: ``(..., 6)`` as ``(x, y, z, psi, theta, phi)``.
    """
    pose = split(pose, 6)
    t = rotation_entries(pose[3], pose[4], pose[5])
    return _stack_points([platform_point(br, pose[:3], t) for br in branches(geometry)])


def loop_residual(pose: ArrayLike, q: ArrayLike, lam: ArrayLike, geometry: Geometry) -> jax.Array:
    """The 9 loop-closure equations, leg side minus platform side, ``(..., 9)`` in metres."""
    eqs = loop_equations(split(pose, 6), split(q, 3), split(lam, 3), branches(geometry))
    return jnp.stack(jnp.broadcast_arrays(*eqs), -1)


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

    Uses ``r_p``, ``alpha``, ``beta`` of the geometry; ignores the other fields (see
    :func:`ideal_platform`).
    """
    task = jnp.asarray(task)
    z, psi, theta = task[..., 0], task[..., 1], task[..., 2]
    (cps, sps), (cth, sth) = cos_sin_each(psi, theta)
    x, y, cph, sph = ideal_platform(cps, sps, cth, sth, branches(geometry))
    x, y, z, psi, theta = jnp.broadcast_arrays(x, y, z, psi, theta)
    return jnp.stack([x, y, z, psi, theta, jnp.broadcast_to(jnp.arctan2(sph, cph), x.shape)], -1)


def ideal_platform(cps, sps, cth, sth, branch_factors):
    """``(x, y, cos phi, sin phi)`` of the ideal IDS from the cosines and sines of psi and theta.

    Each ideal leg moves in the vertical plane through O and B_i, so ``n_i . A_i = 0`` with
    ``n_i = (-sin beta_i, cos beta_i, 0)``. The three equations are linear in ``(x, y)`` and in
    ``(cos phi, sin phi)`` (and free of ``z``): eliminating ``(x, y)`` leaves ``c P + s Q = 0``,
    whose root with ``cos phi > 0`` is the working mode; then ``(x, y)`` by back-substitution.
    Component form: ``branch_factors`` are the three Branch factors, every entry an array over the batch.
    """
    # T a'_i = m Rz(phi) a'_i = c u_i + s v_i, m = Ry(theta) Rx(psi) (its row 1 is (0, cps, -sps)).
    m00, m01 = cth, sth * sps
    p, qq, n0, n1 = [], [], [], []
    for br in branch_factors:
        (ax, ay), (cb, sb) = br.a, br.radial
        ux, vx = m00 * ax + m01 * ay, m01 * ax - m00 * ay
        uy, vy = cps * ay, cps * ax
        p.append(-sb * ux + cb * uy)  # n_i . A_i = -sb x + cb y + c P_i + s Q_i
        qq.append(-sb * vx + cb * vy)
        n0.append(-sb)
        n1.append(cb)
    w = cross(n0, n1)  # annihilates the (x, y) columns
    wp, wq = dot(w, p), dot(w, qq)
    # c wp + s wq = 0  ->  (c, s) = sigma (wq, -wp) / |.|, with sigma choosing cos phi > 0.
    sigma = jnp.where(wq < 0, -1.0, 1.0)
    h = jnp.sqrt(wp * wp + wq * wq)
    pos = h > 0
    h = jnp.where(pos, h, 1.0)
    c, s = jnp.where(pos, sigma * wq / h, 1.0), jnp.where(pos, -sigma * wp / h, 0.0)
    rhs = [-(c * pi + s * qi) for pi, qi in zip(p, qq)]  # n_i . (x, y) = rhs_i
    # Least squares on the 3 (consistent) equations: 2x2 normal equations.
    a11, a12, a22 = dot(n0, n0), dot(n0, n1), dot(n1, n1)
    b1, b2 = dot(n0, rhs), dot(n1, rhs)
    det = a11 * a22 - a12 * a12
    return (a22 * b1 - a12 * b2) / det, (a11 * b2 - a12 * b1) / det, c, s


def safe_norm(v, axis=-1):
    """Euclidean norm whose derivative at the zero vector is 0 instead of NaN."""
    sq = jnp.sum(v * v, axis=axis)
    pos = sq > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


def joint_displacement(joints: ArrayLike, joints_ref: ArrayLike) -> jax.Array:
    """The paper's metric: sum over branches of ``|A_i - A_i_ref|``, ``(..., 3, 3) -> (...)`` metres."""
    return jnp.sum(safe_norm(jnp.asarray(joints) - jnp.asarray(joints_ref)), axis=-1)
