"""The displacement problems: ideal IDS (closed form), extended IDS and FDS (batched LM).

Both numerical solves return a :class:`Solution` and are differentiable by the implicit
function theorem (:mod:`rpsjax._tangents`). The LM itself solves a reduced system of 3
equations in 3 unknowns (see below), whose zeros are exactly those of the 9 loop equations.
"""

from __future__ import annotations

import functools
import warnings
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from . import _kinematics as kin
from . import _vec as vec
from ._batching import as_batch, device_array, one_problem, prepare, reshaped, run_batched
from ._fusion import arctan2, cos_sin, cos_sin_each, stored
from ._geometry import Geometry
from ._lm import Status, dense_jacobian, forward_jacobian, least_squares
from ._programs import jit, kept
from ._tangents import Elimination, batch_last, tangent_solve

DEFAULT_MAX_STEPS = 100


class Solution(NamedTuple):
    """Result of a displacement solve, batch shape ``...``.

    Attributes:
      pose: ``(..., 6)`` ``(x, y, z, psi, theta, phi)``, metres and radians.
      q: ``(..., 3)`` prismatic joint variables (m); the leg length is ``q + dq``.
      lam: ``(..., 3)`` revolute joint variables (rad).
      status: ``(...)`` int32 :class:`Status` code; 0 is converged.
      converged: ``(...)`` bool, ``status == 0``.
      residual: ``(...)`` max abs of the 9 loop equations at the returned point (m).
      iterations: ``(...)`` int32 LM trial steps taken.
      cond: ``(...)`` 1-norm condition number of the reduced 3x3 Jacobian at the returned point
        (large near a singularity; ``SINGULAR`` above 1/(1000 eps); NaN for ``ids_ideal``).
    """

    pose: jax.Array
    q: jax.Array
    lam: jax.Array
    status: jax.Array
    converged: jax.Array
    residual: jax.Array
    iterations: jax.Array
    cond: jax.Array


# ---------------------------------------------------------------------------- the two problems
# Each problem is one object: its unknowns and their packing, the reduced system the LM solves,
# the closed-form recovery of the rest, the start point and the problem-specific parts of the
# linearisation (:func:`rpsjax._tangents.linearised`). The solver, the tangents and the tolerance code take it.
#
# The LM runs on a reduced system of 3 equations in 3 unknowns; the rest follows in closed form.
# IDS: given the pose, each leg's joint variables follow from v_i = M_i^T (A_i - b_i) (see
#   kinematics.leg_local): q_i + dq_i = |v_i|, lam_i = atan2(v_iy, v_ix); what is left per
#   branch is that v_i makes the angle gamma_i with the revolute plane,
#   v_iz + |v_i| sin gamma_i = 0: 3 equations in (x, y, phi). As |v_i| = |A_i - b_i| and
#   v_iz = w_i . (A_i - b_i), with w_i the revolute axis (third column of M_i), the frame
#   enters only through its axis.
# FDS: given lam, the leg side places the three joints A_i(lam_i); they close the loop exactly
#   when they form the platform's triangle, |A_i - A_j| = |a'_i - a'_j|: 3 equations in lam.
#   The pose is then the rigid fit of the platform triangle (kinematics.pose_from_points).
# The 9-equation loop residual is evaluated at the recovered (pose, q, lam) and reported.
# The per-component methods work on batch-last arrays: v (3, B), known (3, B), branches from
# kinematics.branches(geometry, axis=0).
_PAIRS = ((0, 1), (1, 2), (2, 0))


class Problem:
    """A displacement problem: 9 unknowns ``u``, 3 known variables ``known``, 3 reduced unknowns ``v``.

    Instances are immutable singletons (:data:`IDS`, :data:`FDS`, and
    :data:`rpsjax._compensation.COMPENSATION`, whose known variables include the frames), usable as
    static arguments of jitted functions; :func:`problem` looks up the first two by name.
    """

    name: str  #: "ids" or "fds"
    known: str  #: the argument's name in messages
    regular_known: tuple  #: a known value the nominal manipulator reaches (for sanitising)
    pose_unknowns: tuple | None  #: per pose entry, its index in ``u`` (None: a known variable); None: u is not the pose
    known_angles: tuple = ()  #: the known variables that are angles (rad), by index
    no_solution: str = ""  #: what a failed solve means, in words
    known_names: tuple = ()  #: the known variables' names (CSV columns)

    @property
    def known_units(self) -> str:
        """The known variables with their units, in words ("z in m, psi, theta in rad")."""
        lengths = [n for i, n in enumerate(self.known_names) if i not in self.known_angles]
        angles = [self.known_names[i] for i in self.known_angles]
        return ", ".join(f"{', '.join(group)} in {unit}" for group, unit in ((lengths, "m"), (angles, "rad")) if group)

    def implausible(self, known) -> tuple:
        """``(rows (B,) bool, what)``: the known variables ``(B, 3)`` no physical manipulator has."""
        raise NotImplementedError

    def commanding(self, task, geometry):
        """The known variables ``(B, 3)`` that command tasks ``(B, 3)`` (z m, psi, theta rad) on ``geometry``."""
        raise NotImplementedError

    def __repr__(self):
        return self.name.upper()

    def unpack(self, u, known):
        """``(pose, q, lam)`` from the unknowns ``u (..., 9)`` and the known variables ``known (..., 3)``."""
        raise NotImplementedError

    def pack(self, pose, q, lam):
        """The unknowns ``u (..., 9)`` from a solution's pose, q and lam."""
        raise NotImplementedError

    def reduced_unknowns(self, u):
        """The reduced unknowns ``v (..., 3)`` in the unknowns ``u (..., 9)``."""
        raise NotImplementedError

    def known_last(self, known):
        """The known variables of a flat batch, batch-last: ``(B, 3) -> (3, B)``."""
        return known.T

    def solve(
        self, x, geometry: Geometry, *, start=None, max_steps: int = DEFAULT_MAX_STEPS, exact_size: bool = False
    ) -> Solution:
        """:func:`ids` or :func:`fds`: ``x (..., 3)`` the known variables."""
        return _solve_public(self, x, geometry, start, max_steps, exact_size)

    def residual(self, u, known, geometry):
        """The 9 loop equations (m) at the unknowns ``u (..., 9)``."""
        return kin.loop_residual(*self.unpack(u, known), geometry)

    def atol_scale(self, known):
        """The known variables' part of the size that sets the tolerance (m), ``(B,)``."""
        raise NotImplementedError

    def residual_args(self, known, branch_factors):
        """What the reduced residual reads: only what it needs, so that each LM step reads little."""
        raise NotImplementedError

    def reduced_residual(self, v, args):
        """The 3 reduced equations (m) at ``v`` (3 arrays ``(B,)``)."""
        raise NotImplementedError

    def residual_and_jacobian(self, v, args):
        """The reduced equations and their Jacobian (3 rows of 3 arrays, None for an entry that
        is zero by the problem's structure), as :func:`rpsjax._lm.least_squares` takes them:
        by default in forward mode."""
        return forward_jacobian(self.reduced_residual, v, args)

    def recover(self, v, known, branch_factors):
        """(pose, q, lam) as lists of 6, 3, 3 arrays from the reduced unknowns, in closed form."""
        raise NotImplementedError

    def joint_centres(self, v, known, branch_factors):
        """The spherical joint centres ``A_i`` (three 3-tuples, m) at the reduced unknowns ``v``,
        from the side of the loop that needs no other unknown (equal to the other at a solution)."""
        raise NotImplementedError

    def start(self, known, geometry_last, branch_factors, start):
        """The LM's reduced unknowns at the start, ``(3, B)``: the default estimate or ``start``
        (None, a pose (B, 6) or, for the FDS, the revolute angles themselves (B, 3)); ``geometry_last`` the
        geometry batch-last."""
        return (
            self.default_start(known, geometry_last, branch_factors)
            if start is None
            else self.start_from(start.T, branch_factors)
        )

    def default_start(self, known, geometry_last, branch_factors):
        """The reduced unknowns ``(3, B)`` the solve starts from when no start is given."""
        raise NotImplementedError

    def start_from(self, s, branch_factors):
        """The reduced unknowns ``(3, B)`` from a given start ``s`` (a pose ``(6, B)``, or for the
        FDS the angles ``(3, B)``)."""
        raise NotImplementedError

    def eliminated_matrix(self, e: Elimination):
        """The 3x3 matrix (nested lists of ``(B,)``) left by eliminating the linearised loop equations."""
        raise NotImplementedError

    def known_tangent(self, i, dk, e: Elimination):
        """What a tangent ``dk`` of the known variables adds to branch ``i``: to its leg length
        and to its platform point (a 3-tuple)."""
        raise NotImplementedError

    def unknowns_tangent(self, explicit, e: Elimination, solve3, store):
        """The unknowns' tangents ``du`` (9 arrays) and the leg sides' unknown parts (3 vectors)
        from the explicit parts of the loop equations' tangents (3 vectors)."""
        raise NotImplementedError


class _IDS(Problem):
    """IDS: unknowns ``(x, y, phi, q1, q2, q3, lam1, lam2, lam3)``, known ``(z, psi, theta)``."""

    name, known, regular_known = "ids", "task", (2.0, 0.0, 0.0)
    pose_unknowns = (0, 1, None, None, None, 2)
    known_angles, no_solution = (1, 2), "the task has no inverse solution"
    known_names = ("z", "psi", "theta")

    def implausible(self, known):
        return np.asarray(known)[:, 0] <= 0, "have z <= 0 (m)"

    def commanding(self, task, geometry):
        """The tasks themselves."""
        return np.asarray(task)

    def unpack(self, u, known):
        pose = jnp.stack([u[..., 0], u[..., 1], known[..., 0], known[..., 1], known[..., 2], u[..., 2]], -1)
        return pose, u[..., 3:6], u[..., 6:9]

    def pack(self, pose, q, lam):
        return jnp.concatenate([pose[..., 0:2], pose[..., 5:6], q, lam], -1)

    def reduced_unknowns(self, u):  # (x, y, phi)
        return u[..., 0:3]

    def atol_scale(self, known):
        return jnp.abs(known[0])

    def residual_args(self, known, branch_factors):
        # z, the cosines and sines of psi, theta, and per branch (b, a, axis, sin gamma)
        task = (known[0], *sum(cos_sin_each(known[1], known[2]), ()))
        return task, tuple((br.b, br.a, tuple(row[2] for row in br.frame), br.sin_gamma) for br in branch_factors)

    def reduced_residual(self, v, args):
        (z, cps, sps, cth, sth), legs = args
        t = kin.rotation_from(cps, sps, cth, sth, *cos_sin(v[2]))
        out = []
        for b, a, axis, sin_gamma in legs:
            w = tuple(p + t[r][0] * a[0] + t[r][1] * a[1] for r, p in enumerate((v[0] - b[0], v[1] - b[1], z)))
            out.append(vec.dot(axis, w) + vec.norm(w) * sin_gamma)
        return tuple(jnp.broadcast_arrays(*out))

    def recover(self, v, known, branch_factors):
        pose = (v[0], v[1], known[0], known[1], known[2], v[2])
        t = kin.rotation_entries(pose[3], pose[4], pose[5])
        legs = [kin.leg_local(br, kin.platform_point(br, pose[:3], t)) for br in branch_factors]
        lam = [arctan2(w[1], w[0]) for w in legs]
        q = [vec.norm(w) - br.dq for w, br in zip(legs, branch_factors)]
        return list(pose), q, lam

    def joint_centres(self, v, known, branch_factors):  # the platform side
        t = kin.rotation_entries(known[1], known[2], v[2])
        return [kin.platform_point(br, (v[0], v[1], known[0]), t) for br in branch_factors]

    def default_start(self, known, geometry_last, branch_factors):  # the ideal closed form
        x, y, cph, sph = kin.ideal_platform(*sum(cos_sin_each(known[1], known[2]), ()), branch_factors)
        return jnp.stack(jnp.broadcast_arrays(x, y, arctan2(sph, cph)))

    def start_from(self, s, branch_factors):  # only (x, y, phi): the task gives z, psi, theta
        return jnp.stack(jnp.broadcast_arrays(s[0], s[1], s[5]))

    def eliminated_matrix(self, e):  # the dot with g_i removes dq_i and dlam_i
        return [[e.g[i][0], e.g[i][1], vec.dot(e.g[i], e.r_rate[i][2])] for i in range(3)]

    def known_tangent(self, i, dk, e):
        return 0.0, vec.add((0.0, 0.0, dk[0]), vec.add(vec.scale(dk[1], e.r_rate[i][0]), vec.scale(dk[2], e.r_rate[i][1])))

    def unknowns_tangent(self, explicit, e, solve3, store):
        dx, dy, dphi = store(lambda x: solve3([vec.dot(e.g[i], x[i]) for i in range(3)]), explicit)
        z = [vec.sub(vec.add(vec.scale(dphi, e.r_rate[i][2]), (dx, dy, 0.0)), explicit[i]) for i in range(3)]  # m dq + t dlam
        du = (dx, dy, dphi, *(vec.dot(e.m[i], z[i]) for i in range(3)), *(vec.dot(e.n[i], z[i]) / e.tl[i] for i in range(3)))
        return du, z


class _FDS(Problem):
    """FDS: unknowns ``(x, y, z, psi, theta, phi, lam1, lam2, lam3)``, known ``(q1, q2, q3)``."""

    name, known, regular_known = "fds", "q", (2.0, 2.0, 2.0)
    pose_unknowns = (0, 1, 2, 3, 4, 5)
    no_solution = "the legs cannot be assembled"
    known_names = ("q1", "q2", "q3")

    def commanding(self, task, geometry):
        """The legs of ``geometry``'s IDS of the tasks."""
        return np.asarray(ids(task, geometry).q)

    def implausible(self, known):
        return np.any(np.asarray(known) <= 0, -1), "have a leg length <= 0 (m): no physical leg"

    def unpack(self, u, known):
        return u[..., 0:6], known, u[..., 6:9]

    def pack(self, pose, q, lam):
        return jnp.concatenate([pose, lam], -1)

    def reduced_unknowns(self, u):  # the revolute angles
        return u[..., 6:9]

    def atol_scale(self, known):
        return functools.reduce(jnp.maximum, [jnp.abs(known[i]) for i in range(3)])

    def residual_args(self, known, branch_factors):  # the known leg variables and the Branch factors
        return known, branch_factors

    def reduced_residual(self, v, args):
        known, branch_factors = args
        pts = [kin.leg_point(br, known[i], v[i]) for i, br in enumerate(branch_factors)]
        return tuple(jnp.broadcast_arrays(*(self._closure(pts, branch_factors, i, j)[0] for i, j in _PAIRS)))

    def residual_and_jacobian(self, v, args):
        # In closed form: the pair (i, j)'s equation reads lam_i and lam_j only. With a geometry
        # per problem the joints and their rates are stored once (each of the nine entries would
        # otherwise recompute them from the Branch factors, 14 arrays a leg); with one shared
        # by the batch, recomputing them from q and lam costs less than storing them.
        known, branch_factors = args

        def joints(v):
            out = [kin.leg_point_and_rate(br, known[i], v[i]) for i, br in enumerate(branch_factors)]
            return jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, v[0].shape), out)

        shared = not any(jnp.ndim(x) for x in jax.tree_util.tree_leaves(branch_factors))
        legs = joints(v) if shared else stored(v[0], joints, v)
        pts = [p for p, _ in legs]
        r, jac = [], [[None] * 3 for _ in range(3)]
        for row, (i, j) in enumerate(_PAIRS):
            res, d, scale = self._closure(pts, branch_factors, i, j)
            r.append(res)
            jac[row][i], jac[row][j] = vec.dot(d, legs[i][1]) / scale, -vec.dot(d, legs[j][1]) / scale
        return tuple(r), tuple(tuple(row) for row in jac)

    @staticmethod
    def _closure(pts, branch_factors, i, j):
        """The pair's equation ``(|A_i - A_j|^2 - |a'_i - a'_j|^2) / (2 |a'_i - a'_j|)`` (m, about
        ``|A_i - A_j| - |a'_i - a'_j|``), ``A_i - A_j`` and ``|a'_i - a'_j|``."""
        d = vec.sub(pts[i], pts[j])
        s2 = (branch_factors[i].a[0] - branch_factors[j].a[0]) ** 2 + (branch_factors[i].a[1] - branch_factors[j].a[1]) ** 2
        side = jnp.sqrt(s2)
        return (vec.dot(d, d) - s2) / (2.0 * side), d, side

    def recover(self, v, known, branch_factors):
        return list(kin.pose_from_points(self.joint_centres(v, known, branch_factors), branch_factors)), list(known), list(v)

    def joint_centres(self, v, known, branch_factors):  # the leg side
        return [kin.leg_point(br, known[i], v[i]) for i, br in enumerate(branch_factors)]

    def default_start(self, known, geometry_last, branch_factors):
        return self._closing_angles(*_fds_start(known, geometry_last.r_b, geometry_last.r_p, branch_factors), branch_factors)

    def start_from(self, s, branch_factors):
        if s.shape[0] == 3:  # the revolute angles themselves
            return s
        return self._closing_angles((s[0], s[1], s[2]), sum(cos_sin_each(*s[3:]), ()), branch_factors)

    @staticmethod
    def _closing_angles(p, cs, branch_factors):
        """``lam`` closing each leg at the pose ``p, cs`` (the angle of ``v_i``, see kinematics.leg_local)."""
        t = kin.rotation_from(*cs)
        legs = [kin.leg_local(br, kin.platform_point(br, p, t)) for br in branch_factors]
        ys, xs = (jnp.stack(jnp.broadcast_arrays(*(w[k] for w in legs))) for k in (1, 0))
        return arctan2(ys, xs)  # (one evaluation for the three legs)

    def eliminated_matrix(self, e):  # dots of branch differences with r_i - r_j remove dp and omega
        a = [[jnp.zeros_like(e.tl[0])] * 3 for _ in range(3)]
        for row, (i, j) in enumerate(_PAIRS):
            d = vec.sub(e.r[i], e.r[j])
            a[row][i], a[row][j] = e.tl[i] * vec.dot(d, e.n[i]), -e.tl[j] * vec.dot(d, e.n[j])
        return a

    def known_tangent(self, i, dk, e):
        return dk[i], (0.0, 0.0, 0.0)

    def unknowns_tangent(self, explicit, e, solve3, store):
        r = e.r
        dlam = store(lambda x: solve3([-vec.dot(vec.sub(r[i], r[j]), vec.sub(x[i], x[j])) for i, j in _PAIRS]), explicit)
        z = [vec.scale(e.tl[i] * dlam[i], e.n[i]) for i in range(3)]  # leg side, unknown part
        y = [vec.add(z[i], explicit[i]) for i in range(3)]  # = dp + omega x r_i
        # omega and dp from the rigid motion of the three joints, the angle rates from omega
        ra, rb = vec.sub(r[1], r[0]), vec.sub(r[2], r[0])
        ya, yb = vec.sub(y[1], y[0]), vec.sub(y[2], y[0])
        nn = vec.cross(ra, rb)
        nsq = vec.dot(nn, nn)
        c_a, c_b = vec.dot(yb, nn) / nsq, -vec.dot(ya, nn) / nsq
        c_n = vec.dot(ya, vec.cross(nn, ra)) / (nsq * vec.dot(ra, ra))
        omega = store(lambda *c: vec.add(vec.scale(c[0], ra), vec.add(vec.scale(c[1], rb), vec.scale(c[2], nn))), c_a, c_b, c_n)
        dp = vec.sub(y[0], vec.cross(omega, r[0]))
        cps, sps, cth, sth = e.angles
        dphi = (sth * omega[0] + cth * omega[2]) / cps
        return (*dp, cth * omega[0] - sth * omega[2], omega[1] + sps * dphi, dphi, *dlam), z


#: The extended inverse displacement problem and the forward one.
IDS, FDS = _IDS(), _FDS()
PROBLEMS = {"ids": IDS, "fds": FDS}


def problem(kind) -> Problem:
    """The :class:`Problem` named ``kind`` ("ids" or "fds"); a Problem passes through."""
    if isinstance(kind, Problem):
        return kind
    if kind not in PROBLEMS:
        raise ValueError(f"kind must be 'fds' or 'ids', got {kind!r}")
    return PROBLEMS[kind]


# ---------------------------------------------------------------------------- start points


def fds_start_pose(q: ArrayLike, geometry: Geometry) -> jax.Array:
    """Working-mode start pose for the FDS from leg lengths alone, ``(..., 3) -> (..., 6)``.

    As the paper does, first estimate ``(z, psi, theta)``: each ideal leg's joint sits at
    height ``h_i = sqrt((q_i + dq_i)^2 - (r_b_i - r_p_i)^2)`` above ``r_p_i (cos alpha_i, sin alpha_i)``;
    the plane through the three points gives the platform normal, hence ``psi`` and ``theta``,
    and its height gives ``z``. The closed-form ideal IDS then supplies ``x, y, phi``. (Refining
    this ideal-model guess does not save LM steps: the model errors dominate the start error.)
    """
    g = geometry
    p, cs = _fds_start(kin.split(q, 3), kin.split(g.r_b, 3), kin.split(g.r_p, 3), kin.branches(g))
    angles = arctan2(*(jnp.stack(jnp.broadcast_arrays(*cs[k::2])) for k in (1, 0)))  # psi, theta, phi
    return jnp.stack(jnp.broadcast_arrays(*p, *angles), -1)


def _fds_start(q, r_b, r_p, branch_factors):
    """:func:`fds_start_pose` per component: ``(x, y, z)`` and ``(cos, sin)`` of psi, theta, phi."""
    pts = []
    for i, br in enumerate(branch_factors):
        length = q[i] + br.dq
        h = jnp.sqrt(jnp.maximum(length * length - (r_b[i] - r_p[i]) ** 2, 0.0))
        pts.append((br.a[0], br.a[1], h))
    nx, ny, nz = vec.cross(vec.sub(pts[1], pts[0]), vec.sub(pts[2], pts[0]))
    nz_sign = jnp.where(nz < 0, -1.0, 1.0)
    rho = jnp.sqrt(nx * nx + nz * nz)
    size = jnp.sqrt(rho * rho + ny * ny)
    # Unit normal (sin theta cos psi, -sin psi, cos theta cos psi), pointing up.
    cps, sps = rho / size, -nz_sign * ny / size
    pos = rho > 0
    rho = jnp.where(pos, rho, 1.0)
    cth, sth = jnp.where(pos, nz_sign * nz / rho, 1.0), jnp.where(pos, nz_sign * nx / rho, 0.0)
    # Platform centre height: mean of the joint heights less their offsets (T a'_i)_z at phi = 0.
    z = sum(pt[2] - (-sth * br.a[0] + sps * cth * br.a[1]) for pt, br in zip(pts, branch_factors)) / 3.0
    x, y, cph, sph = kin.ideal_platform(cps, sps, cth, sth, branch_factors)
    return (x, y, z), (cps, sps, cth, sth, cph, sph)


def fds_start_angles(q, geometry: Geometry):
    """The revolute angles the FDS starts from by default: flat ``q (B, 3)`` -> ``lam (B, 3)``.

    Geometry leaves ``(B, 3)`` or ``(3,)``. The same start as :func:`fds` without ``start``.
    """
    geometry_last, known_last = batch_last(geometry), q.T
    branch_factors = kin.branches(geometry_last, axis=0)
    return FDS.default_start(known_last, geometry_last, branch_factors).T


# ---------------------------------------------------------------------------- the solve


def default_atol(known, geometry, problem: Problem, dtype):
    """Residual tolerance (m) per problem: 16 ulps of the manipulator's size.

    ``known`` (3, B) and ``geometry`` batch-last (leaves (3, B) or (3,)).
    """
    eps = jnp.finfo(dtype).eps
    big = lambda a: functools.reduce(jnp.maximum, [jnp.abs(a[i]) for i in range(3)])  # noqa: E731
    scale = jnp.maximum(big(geometry.r_b), big(geometry.r_p))
    scale = jnp.maximum(scale, problem.atol_scale(known))
    return 16 * eps * jnp.maximum(scale, 1.0)


def _degenerate(branch_factors, dtype):
    """(B,) True where two platform joints or two base joints (nearly) coincide."""
    scale = jnp.maximum(functools.reduce(jnp.maximum, [jnp.abs(br.b[0]) + jnp.abs(br.b[1]) for br in branch_factors]), 1.0)
    tiny = (1e3 * jnp.finfo(dtype).eps * scale) ** 2
    bad = False
    for i, j in _PAIRS:
        for side in ("a", "b"):
            p, q = getattr(branch_factors[i], side), getattr(branch_factors[j], side)
            bad = bad | ((p[0] - q[0]) ** 2 + (p[1] - q[1]) ** 2 <= tiny)
    return bad


def cond1(a):
    """1-norm condition number of 3x3 ``a`` (nested lists of (B,) arrays); inf if singular."""
    inv, det = vec.inverse3(a)
    norm1 = lambda m: functools.reduce(jnp.maximum, [sum(jnp.abs(m[i][j]) for i in range(3)) for j in range(3)])  # noqa: E731
    c = norm1(a) * norm1(inv)
    return jnp.where((det != 0) & jnp.isfinite(c), c, jnp.inf)


class System(NamedTuple):
    """The reduced system of a flat batch, as :func:`rpsjax._lm.least_squares` takes it."""

    fun: Callable  # (v, args) -> 3 residuals (B,)
    v0: jax.Array  # (3, B) start
    args: tuple
    axes: tuple
    atol: jax.Array  # (B,) m
    known: jax.Array  # (3, B)
    branches: tuple


def reduced_system(problem: Problem, known, geometry, start=None) -> System:
    """The reduced system of ``problem`` for a flat batch: ``known (B, 3)``, geometry leaves
    ``(B, 3)`` or ``(3,)``, start as for :func:`solve_batch`."""
    # Stored contiguous: a strided read keeps each consumer's loop from vectorising.
    like = jax.tree_util.tree_leaves(known)[0]
    geometry_last, known_last = stored(like, lambda g, x: (batch_last(g), problem.known_last(x)), geometry, known)
    branch_factors = kin.branches(geometry_last, axis=0)
    args = problem.residual_args(known_last, branch_factors)
    axes = jax.tree_util.tree_map(lambda x: -1 if x.ndim else None, args)
    atol = default_atol(known_last, geometry_last, problem, like.dtype)
    return System(
        problem.reduced_residual,
        problem.start(known_last, geometry_last, branch_factors, start),
        args,
        axes,
        atol,
        known_last,
        branch_factors,
    )


def solve_core(problem: Problem, known, geometry, start, max_steps, joints: bool):
    """Flat batch solve of any :class:`Problem`: known (B, known_last), geometry leaves (B, 3) or (3,),
    start None or as the problem's :meth:`Problem.start_from` takes it (batch-first).

    Returns the full unknowns u (B, n), status, steps, the 9-equation residual (B,), the
    condition number of the reduced Jacobian (B,), with ``joints`` the pose and the spherical
    joint centres batch-last ``(15, B)`` as the recovery computes them (else None), and the
    reduced unknowns ``v (3, B)`` (NaN where the geometry is degenerate). Not differentiable by
    itself: :func:`ids` and :func:`fds` wrap it in their implicit derivative.
    """
    like = jax.tree_util.tree_leaves(known)[0]
    dtype = like.dtype
    system = reduced_system(problem, known, geometry, start)
    known_last, branch_factors = system.known, system.branches
    res = least_squares(
        system.fun,
        system.v0,
        system.args,
        system.axes,
        atol=system.atol,
        max_steps=max_steps,
        jacobian=problem.residual_and_jacobian,
    )

    def finish(v, jac):  # the full unknowns, their loop residual, the condition number (, the joints)
        pose, q, lam = problem.recover(v, known_last, branch_factors)
        eqs = kin.loop_equations(pose, q, lam, branch_factors)
        resid = functools.reduce(jnp.maximum, [jnp.abs(e) for e in jnp.broadcast_arrays(*eqs)])
        u = problem.pack(*(jnp.stack(jnp.broadcast_arrays(*x), -1) for x in (pose, q, lam)))
        out = (u, resid, jnp.broadcast_to(cond1([list(row) for row in jac]), resid.shape))
        if joints:  # batch-last pose and joints, the same expressions as inside the recovery
            a = [c for p in problem.joint_centres(v, known_last, branch_factors) for c in p]
            out = out + (jnp.stack([jnp.broadcast_to(c, resid.shape) for c in pose + a]),)
        return out

    # Stored: each status test below would otherwise recompute the residual or the condition.
    u, resid, cond, *a = stored(like, finish, res.u, dense_jacobian(res.jac))
    # Converged means the reduced equations within atol (16 ulp of the size) and the 9 loop
    # equations within 4 atol (they follow from the reduced ones up to rounding); where they do
    # not, the result is not a solution yet: MAX_STEPS (the status codes page of the docs says so).
    status = jnp.where((res.status == Status.CONVERGED) & ~(resid <= 4 * system.atol), Status.MAX_STEPS, res.status)
    status = jnp.where((status == Status.CONVERGED) & ~(cond <= 1e-3 / jnp.finfo(dtype).eps), Status.SINGULAR, status)
    degenerate = jnp.broadcast_to(_degenerate(branch_factors, dtype), resid.shape)
    status = jnp.where(degenerate, Status.DEGENERATE, status)
    u = jnp.where(degenerate[:, None], jnp.nan, u)
    resid = jnp.where(degenerate, jnp.nan, resid)
    a = jnp.where(degenerate, jnp.nan, a[0]) if joints else None
    v = jnp.where(degenerate, jnp.nan, res.u)
    return u, status.astype(jnp.int32), res.steps, resid, cond, a, v


@functools.partial(jax.custom_jvp, nondiff_argnums=(0, 4))
def _solve_flat(problem: Problem, known, geometry, start, max_steps):
    """:func:`solve_core` without the joints: u, status, steps, residual, cond."""
    return solve_core(problem, known, geometry, start, max_steps, False)[:5]


@_solve_flat.defjvp
def _solve_flat_jvp(problem, max_steps, primals, tangents):
    known, geometry, start = primals
    dknown, dgeometry, _ = tangents  # the solution does not depend on the start point
    u, status, steps, resid, cond = _solve_flat(problem, known, geometry, start, max_steps)
    lead = lambda t: t[None]  # noqa: E731  (one direction)
    du = tangent_solve(
        problem, u, status == Status.CONVERGED, known, geometry, lead(dknown), jax.tree_util.tree_map(lead, dgeometry)
    )[0]
    zeros = lambda x: np.zeros(x.shape, jax.dtypes.float0)  # noqa: E731
    return (u, status, steps, resid, cond), (du, zeros(status), zeros(steps), jnp.zeros_like(resid), jnp.zeros_like(cond))


# ---------------------------------------------------------------------------- public API


def _check_x64(dtype):
    if dtype != jnp.float64:
        warn_low_precision(str(dtype))


@functools.cache
def warn_low_precision(dtype_name):
    """Warn, once per dtype and process (``warn_low_precision.cache_clear()`` re-arms it), that a
    solve runs below float64."""
    warnings.warn(
        f"rpsjax is solving in {dtype_name}: tolerances follow that dtype's precision "
        "(16 ulp of the manipulator: about 4e-6 m in float32, 7e-15 m in float64). Enable float64 with "
        "jax.config.update('jax_enable_x64', True) before any computation.",
        stacklevel=4,
    )


@kept(static_argnames=("problem", "max_steps"))
def solve_batch(problem: Problem, known, geometry, start, max_steps):
    """The jitted flat batch solve: ``known (B, 3)``, geometry leaves ``(B, 3)`` or ``(3,)``, start
    None, a pose ``(B, 6)`` or (FDS only) start angles ``lam (B, 3)``. Returns the fields of a
    :class:`Solution` in order (batch-first)."""
    u, status, steps, resid, cond = _solve_flat(problem, known, geometry, start, max_steps)
    pose, q, lam = problem.unpack(u, known)
    return pose, q, lam, status, status == Status.CONVERGED, resid, steps, cond


@kept(static_argnames=("problem", "max_steps"))
def _solve_one(problem, known, geometry, start, max_steps):
    """:func:`solve_batch` of one problem, ``known (3,)``, start None or ``(6,)``: the fields of a
    :class:`Solution` without a batch axis, in one program."""
    out = solve_batch(problem, known[None], geometry, None if start is None else start[None], max_steps)
    return tuple(x[0] for x in out)


def solve_batch_joints(problem: Problem, known, geometry, max_steps):
    """For sampling: the pose and the spherical joint centres batch-last, ``(15, B)`` as
    ``(x, y, z, psi, theta, phi, A_1x, A_1y, ..., A_3z)``, and the status ``(B,)`` of a flat
    batch solved from the default start (as :func:`solve_batch`); the joints are the solver's
    own recovery, not a second evaluation at the pose. Not differentiable."""
    known, geometry = jax.lax.stop_gradient((known, geometry))
    _, status, _, _, _, a, _ = solve_core(problem, known, geometry, None, max_steps, True)
    return a, status


def _solve_public(problem: Problem, x, geometry, start, max_steps, exact_size=False):
    start = start.pose if isinstance(start, Solution) else start
    flat_x, flat_g, flat_start, batch_shape, dtype = prepare(problem.known, x, geometry, start)
    _check_x64(dtype)
    if flat_x.shape[0] == 0:
        z = lambda n: jnp.zeros(batch_shape + ((n,) if n else ()), dtype)  # noqa: E731
        i = jnp.zeros(batch_shape, jnp.int32)
        return Solution(z(6), z(3), z(3), i, i.astype(bool), z(0), i, z(0))
    one = one_problem((flat_x, flat_g, flat_start), batch_shape)
    if one is not None:
        return Solution(*reshaped(_solve_one(problem, *one, max_steps), batch_shape))
    shapes = [batch_shape + ((w,) if w else ()) for w in (6, 3, 3, 0, 0, 0, 0, 0)]
    if exact_size:  # the solver compiled for this size: no padding, no copies
        return Solution(*as_batch(solve_batch(problem, flat_x, flat_g, flat_start, max_steps), shapes))
    return Solution(
        *run_batched(
            lambda x, g, st: solve_batch(problem, x, g, st, max_steps), flat_x.shape[0], (flat_x, flat_g, flat_start), shapes
        )
    )


def ids(
    task: ArrayLike,
    geometry: Geometry,
    *,
    start: Solution | ArrayLike | None = None,
    max_steps: int = DEFAULT_MAX_STEPS,
    exact_size: bool = False,
) -> Solution:
    """Extended inverse displacement solution: the full pose and joints from ``(z, psi, theta)``.

    Args:
      task: ``(..., 3)`` as ``(z, psi, theta)``, metres and radians.
      geometry: a Geometry whose batch shape broadcasts against ``task``'s.
      start: optional start pose ``(..., 6)`` (or a Solution), e.g. the previous point of a
        trajectory; its ``z, psi, theta`` are replaced by ``task``. Default: the ideal closed form.
      max_steps: LM trial steps allowed per problem.
      exact_size: compile the solver for this batch size instead of padding the batch to one of
        the compiled sizes (see :data:`BUCKETS`): seconds of compile once per size, then no
        padding and no copies; for many calls with one large batch size from JAX arrays.

    Returns a Solution of batch shape ``broadcast(task.shape[:-1], geometry.batch_shape)``.
    """
    return _solve_public(IDS, task, geometry, start, max_steps, exact_size)


def fds(
    q: ArrayLike,
    geometry: Geometry,
    *,
    start: Solution | ArrayLike | None = None,
    max_steps: int = DEFAULT_MAX_STEPS,
    exact_size: bool = False,
) -> Solution:
    """Extended forward displacement solution: the pose and revolute angles from leg lengths.

    Args:
      q: ``(..., 3)`` prismatic joint variables (m).
      geometry: a Geometry whose batch shape broadcasts against ``q``'s.
      start: optional start pose ``(..., 6)`` (or a Solution) selecting the assembly mode,
        e.g. the previous point of a trajectory. Default: the working-mode estimate of
        :func:`fds_start_pose`.
      max_steps: LM trial steps allowed per problem.
      exact_size: as for :func:`ids`.

    Returns a Solution of batch shape ``broadcast(q.shape[:-1], geometry.batch_shape)``.
    """
    return _solve_public(FDS, q, geometry, start, max_steps, exact_size)


def ids_ideal(task: ArrayLike, geometry: Geometry) -> Solution:
    """Closed-form ideal IDS: pose, ``q`` and ``lam`` from ``(z, psi, theta)``.

    Exact for the ideal leg model (``zeta = kappa = gamma = 0``), any branch angles ``alpha``,
    ``beta`` and radii. ``residual`` is the extended loop residual at the result, which is zero
    to rounding for an ideal geometry and measures the model error otherwise.
    """
    flat_x, flat_g, _, batch_shape, dtype = prepare("task", task, geometry, None)
    out = _ids_ideal_flat(flat_x, flat_g)
    if isinstance(out[0], jax.core.Tracer):
        shape = lambda a, n: a.reshape(batch_shape + ((n,) if n else ()))  # noqa: E731
    else:  # reshaped in NumPy (an eager reshape of each new shape compiles)
        out = jax.device_get(out)
        shape = lambda a, n: device_array(a.reshape(batch_shape + ((n,) if n else ())))  # noqa: E731
    pose, q, lam, status, resid, iterations, cond = out
    return Solution(
        shape(pose, 6),
        shape(q, 3),
        shape(lam, 3),
        shape(status, 0),
        shape(status == Status.CONVERGED, 0),
        shape(resid, 0),
        shape(iterations, 0),
        shape(cond, 0),
    )


@jit
def _ids_ideal_flat(task, geometry):
    """:func:`ids_ideal` on a flat batch: pose, q, lam, status, the extended loop residual, and
    the iterations (0) and condition numbers (NaN) of a closed form."""
    pose = kin.ideal_pose(task, geometry)
    q, lam = kin.leg_variables(pose, geometry)
    resid = jnp.max(jnp.abs(kin.loop_residual(pose, q, lam, geometry)), -1)
    status = jnp.where(jnp.all(jnp.isfinite(pose), -1), Status.CONVERGED, Status.NONFINITE).astype(jnp.int32)
    return pose, q, lam, status, resid, jnp.zeros_like(status), jnp.full_like(resid, jnp.nan)
