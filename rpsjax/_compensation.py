"""Compensation: the leg commands that put a (calibrated) manipulator's tool where it is asked.

A target is ``(z, psi, theta)`` of the tool frame {T} in the instrument's frame {W} (the angles
of its rotation in the pose convention): the three components a 3-RPS commands. The unknowns are
the other three, ``v = (x, y, phi)`` of {T} in {W}. The problem is the IDS's, written in {W}:
with ``T(base)`` placing {O} in {W} and ``T(tool)`` {T} in {O'}, the platform joint ``A_i`` is
at ``P_i = (x, y, z) + R_T w_i`` in {W}, ``w_i = R_tool^T (a'_i - t_tool)``, and each leg
vector ``P_i - B_i`` (``B_i`` and the revolute axis carried into {W} by the base frame) makes
the angle ``gamma_i`` with its revolute plane: three equations in ``v``. Written in the frame
of the target's ``Ry(theta) Rx(psi)``, each is linear in ``x, y`` and turns ``w_i`` about z by
``phi``: a step reads little more than the IDS's.
The legs then follow from the platform pose ``T(base)^-1 T_W T(tool)^-1`` in closed form. The
start is the ideal model's solution (closed form up to a short fixed point on ``phi``); the
solve is the displacement solver's (:func:`rpsjax._solve.solve_core`); derivatives are implicit
(forward and reverse mode, with respect to the target, the geometry and both frames).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from . import _batching as batching
from . import _kinematics as kin
from . import _solve as solve
from . import _tangents as tangents
from . import _vec as vec
from ._frames import Frames
from ._fusion import cos_sin, cos_sin_each, stored
from ._geometry import Geometry
from ._lm import MESSAGES, Status
from ._programs import kept

_PHI_PASSES = 3  # fixed-point passes on the ideal model's parasitic phi in the start
#: The condition number above which :func:`path_problems` names a path's row as near a singularity.
NEAR_SINGULAR = 1e6


class Compensation(NamedTuple):
    """Result of :func:`compensate`, batch shape ``...`` (the target's leading axes).

    Attributes:
      q: ``(..., 3)`` the leg commands (m, as commanded: before ``dq``).
      tool: ``(..., 6)`` the tool's predicted pose in {W}: the target's ``z, psi, theta`` and the
        parasitic ``x, y, phi`` a 3-DOF machine cannot command (m, rad).
      pose: ``(..., 6)`` the platform pose {O'} in {O}; ``lam``: ``(..., 3)`` revolute angles.
      status: ``(...)`` :class:`rpsjax.Status` (0: converged); ``residual``: ``(...)`` the largest
        of the 9 loop equations (m); ``iterations``; ``cond``: the reduced Jacobian's 1-norm
        condition number (large near a singularity).
    """

    q: jax.Array
    tool: jax.Array
    pose: jax.Array
    lam: jax.Array
    status: jax.Array
    residual: jax.Array
    iterations: jax.Array
    cond: jax.Array


def _frames(f):
    """Rotation rows and translations of the base frame and the tool frame from their poses
    ``f (12, B)`` (or ``(12,)``: shared by the batch)."""
    return (
        kin.rotation_entries(f[3], f[4], f[5]),
        (f[0], f[1], f[2]),
        kin.rotation_entries(f[9], f[10], f[11]),
        (f[6], f[7], f[8]),
    )


class _Compensation(solve.Problem):
    """Compensation: unknowns ``u`` the platform pose in {O}, ``q``, ``lam`` (12); known the
    target ``(z, psi, theta)`` of {T} in {W} ``(B, 3)`` and the frames ``(B, 12)`` or ``(12,)``
    (the base frame's pose in {W}, then the tool's in {O'}), as a pair; reduced unknowns
    ``(x, y, phi)`` of {T} in {W}. Its derivatives are :func:`_solution`'s."""

    name, known = "compensate", "target"
    regular_known = (2.0, 0.0, 0.0)  # the target's part: the level platform
    pose_unknowns = None

    # (Its known variables include the frames, which the other problems do not have.)
    def solve(self, x, geometry, *, frames: Frames, tool=None, start=None, max_steps: int = solve.DEFAULT_MAX_STEPS):  # type: ignore[override]
        """:func:`compensate`."""
        return compensate(x, geometry, frames, tool=tool, start=start, max_steps=max_steps)

    def known_last(self, known):
        target, frames = known
        return target.T, (frames.T if frames.ndim == 2 else frames)

    def unpack(self, u, known):
        return u[..., 0:6], u[..., 6:9], u[..., 9:12]

    def pack(self, pose, q, lam):
        return jnp.concatenate([pose, q, lam], -1)

    def atol_scale(self, known):  # the residual is formed in {W}: its coordinates set the rounding
        (t, f) = known
        return functools.reduce(jnp.maximum, [jnp.abs(x) for x in (t[0], f[0], f[1], f[2])])

    def residual_args(self, known, branch_factors):
        # In the frame A^T {W}, A = Ry(theta) Rx(psi) of the target, P_i - B_i is
        # x e_x + y e_y + c_i + Rz(phi) w_i: per problem the rows e_x, e_y of A, and per branch
        # c_i = A^T ((0, 0, z) - B_i), the revolute axis A^T R_base axis_i, w_i and sin gamma_i.
        def args(t, f, branch_factors):  # stored: every consumer would recompute them
            rb, tb, rt, tt = _frames(f)
            a = kin.rotation_from(*sum(cos_sin_each(t[1], t[2]), ()), 1.0, 0.0)
            legs = []
            for br in branch_factors:
                b = vec.add(vec.mv(rb, (br.b[0], br.b[1], 0.0)), tb)
                c = vec.mtv(a, vec.sub((0.0, 0.0, t[0]), b))
                axis = vec.mtv(a, vec.mv(rb, tuple(row[2] for row in br.frame)))
                w = vec.mtv(rt, vec.sub((br.a[0], br.a[1], 0.0), tt))
                legs.append((c, axis, w, br.sin_gamma))
            return (a[0], a[1]), tuple(legs)

        return stored(known[0][0], args, *known, branch_factors)

    def reduced_residual(self, v, args):
        (ex, ey), legs = args
        cph, sph = cos_sin(v[2])
        out = []
        for c, axis, w, sin_gamma in legs:
            turned = (cph * w[0] - sph * w[1], sph * w[0] + cph * w[1], w[2])
            d = tuple(v[0] * ex[r] + v[1] * ey[r] + c[r] + turned[r] for r in range(3))
            out.append(vec.dot(axis, d) + vec.norm(d) * sin_gamma)
        return tuple(jnp.broadcast_arrays(*out))

    def platform(self, v, known):
        """The platform pose in {O} (6 arrays) where {T} is at ``(v0, v1, z, psi, theta, v2)`` in {W}."""
        (t, f) = known
        rb, tb, rt, tt = _frames(f)
        r = vec.mm(vec.transpose(rb), vec.mm(kin.rotation_entries(t[1], t[2], v[2]), vec.transpose(rt)))
        p = vec.sub(vec.mtv(rb, vec.sub((v[0], v[1], t[0]), tb)), vec.mv(r, tt))
        return jnp.broadcast_arrays(*p, *kin.euler_angles(r))

    def recover(self, v, known, branch_factors):
        p = stored(v[0], self.platform, v, known)  # read by every leg
        return solve.IDS.recover((p[0], p[1], p[5]), (p[2], p[3], p[4]), branch_factors)

    def joint_centres(self, v, known, branch_factors):
        p = stored(v[0], self.platform, v, known)
        return solve.IDS.joint_centres((p[0], p[1], p[5]), (p[2], p[3], p[4]), branch_factors)

    def default_start(self, known, geometry_last, branch_factors):
        return jnp.stack(jnp.broadcast_arrays(*_ideal_start(*known, branch_factors)))

    def start_from(self, s, branch_factors):  # (x, y, phi) of {T} in {W}
        return s


#: The compensation problem, solved beside the IDS and the FDS by the same solver.
COMPENSATION = _Compensation()


def _ideal_start(t, f, branch_factors):
    """``(x, y, phi)`` of {T} in {W} for the ideal model, in closed form but for a few passes on
    the platform's parasitic ``phi'``. The tool's axis ``n = R_T e_z`` is fixed by the target;
    the platform's ``(psi', theta')`` turn ``c = Rz(phi') R_tool e_z`` onto ``m = R_base^T n``:
    ``c_y cos psi' - c_z sin psi' = m_y`` (of its two roots the one of larger cosine: the
    working mode), then ``theta'`` turns ``(c_x, (Rx(psi') c)_z)`` onto ``(m_x, m_z)``; the ideal
    IDS gives ``x', y', phi'`` of them, and the target's height ``z'``. Cosines and sines
    throughout (stored: each is read many times)."""
    rb, tb, rt, tt = _frames(f)
    (cps, sps), (cth, sth) = cos_sin_each(t[1], t[2])
    m, u = stored(t[0], lambda rb, rt: (vec.mtv(rb, (cps * sth, -sps, cps * cth)), tuple(row[2] for row in rt)), rb, rt)
    cph, sph = jnp.ones_like(t[0]), jnp.zeros_like(t[0])

    def orientation(cph, sph):  # (psi', theta', phi') of the platform as cosines and sines, one pass
        c = (cph * u[0] - sph * u[1], sph * u[0] + cph * u[1], u[2])
        r0 = jnp.hypot(c[1], c[2])
        cy, cz, mu = c[1] / r0, c[2] / r0, jnp.clip(m[1] / r0, -1.0, 1.0)
        root = jnp.sqrt(1.0 - mu * mu) * jnp.where(cz < 0, -1.0, 1.0)
        cps_p, sps_p = mu * cy + root * cz, -mu * cz + root * cy
        wz = sps_p * c[1] + cps_p * c[2]
        h = jnp.hypot(wz * m[2] + c[0] * m[0], wz * m[0] - c[0] * m[2])
        cth_p, sth_p = (wz * m[2] + c[0] * m[0]) / h, (wz * m[0] - c[0] * m[2]) / h
        return (cps_p, sps_p, cth_p, sth_p, *kin.ideal_platform(cps_p, sps_p, cth_p, sth_p, branch_factors))

    for _ in range(_PHI_PASSES):
        cps_p, sps_p, cth_p, sth_p, x, y, cph, sph = stored(t[0], orientation, cph, sph)
    r = kin.rotation_from(cps_p, sps_p, cth_p, sth_p, cph, sph)
    offset = vec.add(vec.mv(rb, vec.add((x, y, 0.0), vec.mv(r, tt))), tb)  # the tool's origin at z' = 0
    z = (t[0] - offset[2]) / rb[2][2]
    rot = vec.mm(rb, vec.mm(r, rt))
    return offset[0] + rb[0][2] * z, offset[1] + rb[1][2] * z, jnp.arctan2(rot[1][0], rot[1][1])


def _reduced(v, known_last, geometry_last):
    """The three reduced equations (m) at ``v`` (3 arrays), the known variables and the geometry batch-last."""
    return COMPENSATION.reduced_residual(v, COMPENSATION.residual_args(known_last, kin.branches(geometry_last, axis=0)))


@functools.partial(jax.custom_jvp, nondiff_argnums=(3,))
def _solution(known, geometry, start, max_steps):
    """``u (B, 12)``, ``v (3, B)``, status, steps, residual, cond of a flat batch; ``known`` the
    pair (target, frames)."""
    u, status, steps, resid, cond, _, v = solve.solve_core(COMPENSATION, known, geometry, start, max_steps, False)
    return u, v, status, steps, resid, cond


def _regular(converged, geometry, v, known):
    """Batch-last geometry, ``v`` and known with unconverged problems replaced by a regular one
    (see :func:`rpsjax._tangents.sanitized`): the target's part by the level platform, the frames by
    the identity."""
    target, frames = known
    geometry_last, vs, ts = tangents.sanitized(COMPENSATION, converged, tangents.batch_last(geometry, columns=True), v.T, target)
    keep = (converged[:, None] if frames.ndim == 2 else jnp.all(jnp.isfinite(frames))) & jnp.isfinite(frames)
    return geometry_last, tuple(vs.T), COMPENSATION.known_last((ts, jnp.where(keep, frames, 0.0)))


@_solution.defjvp
def _solution_jvp(max_steps, primals, directions):
    """The implicit function theorem on the reduced equations, ``J_v dv = -J_k dk - J_g dg``, then
    ``du`` by differentiating the closed-form recovery. Unconverged problems (and a singular
    ``J_v``) get zero tangents, their values first replaced by a regular problem so that no NaN
    enters the transposed map."""
    known, geometry, start = primals
    dknown, dgeometry, _ = directions
    out = _solution(known, geometry, start, max_steps)
    u, v, status = out[:3]
    geometry_last, v3, known_last = _regular(status == Status.CONVERGED, geometry, v, known)
    dk, dgl = COMPENSATION.known_last(dknown), tangents.batch_last(dgeometry, columns=True)
    one, zero = jnp.ones_like(v3[0]), jnp.zeros_like(v3[0])
    cols = [
        jax.jvp(lambda *w: _reduced(w, known_last, geometry_last), v3, tuple(one if j == i else zero for j in range(3)))[1]
        for i in range(3)
    ]
    jv = [[cols[c][r] for c in range(3)] for r in range(3)]
    _, det = vec.inverse3(jv)
    ok = (status == Status.CONVERGED) & (det != 0) & jnp.isfinite(det)
    inv = vec.inverse3([[jnp.where(ok, jv[i][j], float(i == j)) for j in range(3)] for i in range(3)])[0]
    rhs = jax.jvp(lambda known_last, g: _reduced(v3, known_last, g), (known_last, geometry_last), (dk, dgl))[1]
    dv = tuple(jnp.where(ok, -x, 0.0) for x in vec.mv(inv, rhs))
    recover = lambda w, known_last, g: COMPENSATION.pack(  # noqa: E731
        *(jnp.stack(jnp.broadcast_arrays(*x), -1) for x in COMPENSATION.recover(w, known_last, kin.branches(g, axis=0)))
    )
    du = jax.jvp(recover, (v3, known_last, geometry_last), (dv, dk, dgl))[1]
    zeros = lambda x: np.zeros(x.shape, jax.dtypes.float0)  # noqa: E731
    tangent_out = (
        jnp.where(ok[:, None], du, 0.0),
        jnp.stack(dv),
        zeros(status),
        zeros(out[3]),
        jnp.zeros_like(out[4]),
        jnp.zeros_like(out[5]),
    )
    return out, tangent_out


@kept(static_argnames=("max_steps",))
def _compensate_batch(target, frames, geometry, start, max_steps):
    """The jitted flat batch: ``target (B, 3)``, ``frames (B, 12)`` or ``(12,)`` (base, then tool),
    geometry leaves ``(B, 3)`` or ``(3,)``, start None or ``(B, 3)``; returns q, tool, pose, lam,
    status, residual, iterations, cond (batch-first)."""
    u, v, status, steps, resid, cond = _solution((target, frames), geometry, start, max_steps)
    pose, q, lam = COMPENSATION.unpack(u, None)
    tool = jnp.stack([v[0], v[1], target[:, 0], target[:, 1], target[:, 2], v[2]], -1)
    return q, tool, pose, lam, status, resid, steps, cond


@kept(static_argnames=("max_steps",))
def _compensate_one(target, frames, geometry, start, max_steps):
    """:func:`_compensate_batch` of one problem (``target (3,)``, ``frames (12,)``, start None or
    ``(3,)``): the fields of a :class:`Compensation` without a batch axis, in one program."""
    out = _compensate_batch(target[None], frames, geometry, None if start is None else start[None], max_steps)
    return tuple(a[0] for a in out)


def _poses(name, a, size=6):
    """A pose argument checked: real, ``(..., size)``."""
    a = a if isinstance(a, jax.core.Tracer) else np.asarray(a)
    if a.ndim < 1 or a.shape[-1] != size or np.dtype(a.dtype).kind not in "iuf":
        raise ValueError(f"{name} must be a real array of shape (..., {size}), got shape {np.shape(a)} and dtype {a.dtype}")
    return a


def _flat_arguments(target, geometry, frames: Frames, tool, start):
    """The arguments checked and flattened: target ``(B, 3)``, the frames ``(12,)`` when one
    instrument and tool serve the batch (else ``(B, 12)``), geometry leaves ``(B, 3)`` or ``(3,)``,
    start None or ``(B, 3)``; the batch shape and the dtype."""
    if not isinstance(frames, Frames):
        raise ValueError(f"frames must be an rpsjax.Frames, got {type(frames).__name__}")
    base = _poses("frames.base", frames.base)
    tool = _poses("tool", frames.platform if tool is None else tool)
    target = _poses("target", target, 3)
    try:
        shape = np.broadcast_shapes(target.shape[:-1], base.shape[:-1], tool.shape[:-1])
    except ValueError:
        raise ValueError(
            f"batch shapes do not broadcast: target {target.shape}, frames.base {base.shape}, tool {tool.shape}"
        ) from None
    xp = jnp if isinstance(target, jax.core.Tracer) else np
    flat_x, flat_g, _, batch, dtype = batching.prepare("target", xp.broadcast_to(target, shape + (3,)), geometry, None)
    size = flat_x.shape[0]
    traced = any(isinstance(a, jax.core.Tracer) for a in (flat_x, base, tool))
    if base.ndim == 1 and tool.ndim == 1 and not traced:  # one instrument and tool: shared by the batch
        pair = np.concatenate([base, tool]).astype(dtype)
    else:
        pair = (jnp if traced else np).concatenate([batching.flatten(a.astype(dtype), batch, size) for a in (base, tool)], -1)
    if start is not None:
        start = _poses("start", start, 3)
        try:
            start = batching.flatten(start.astype(dtype), batch, size)
        except ValueError:
            raise ValueError(f"start shape {start.shape} does not broadcast to the batch shape {batch}") from None
    return flat_x, pair, flat_g, start, batch, dtype


def compensate(
    target: ArrayLike,
    geometry: Geometry,
    frames: Frames,
    *,
    tool: ArrayLike | None = None,
    start: ArrayLike | None = None,
    max_steps: int = solve.DEFAULT_MAX_STEPS,
) -> Compensation:
    """The leg commands that put the tool frame {T} at ``target`` in the instrument's frame {W}.

    Args:
      target: ``(..., 3)`` ``(z, psi, theta)`` of {T} in {W} (m, rad).
      geometry: the (identified) manipulator; leaves ``(3,)`` or ``(..., 3)`` broadcast with the target.
      frames: the (identified) measurement frames: ``frames.base`` places {O} in {W}.
      tool: ``(6,)`` or ``(..., 6)`` pose of {T} in {O'} (default: the measured frame ``frames.platform``).
      start: optional ``(..., 3)`` ``(x, y, phi)`` of {T} in {W} to start from (e.g. the previous
        solution's ``tool[..., [0, 1, 5]]`` along a path, see :func:`compensate_path`); default
        the ideal model's solution.
      max_steps: Levenberg-Marquardt steps allowed per problem.
    """
    args = _flat_arguments(target, geometry, frames, tool, start)
    batch, dtype = args[4:]
    if dtype != jnp.float64:
        solve.warn_low_precision(str(dtype))
    shapes = [batch + ((w,) if w else ()) for w in (3, 6, 6, 3, 0, 0, 0, 0)]
    if args[0].shape[0] == 0:
        return Compensation(*(jnp.zeros(s, jnp.int32 if i in (4, 6) else dtype) for i, s in enumerate(shapes)))
    one = batching.one_problem(args[:4], batch)
    if one is not None:
        return Compensation(*batching.reshaped(_compensate_one(*one, max_steps), batch))
    return Compensation(
        *batching.run_batched(lambda x, f, g, s: _compensate_batch(x, f, g, s, max_steps), args[0].shape[0], args[:4], shapes)
    )


@kept(static_argnames=("max_steps",))
def _path_batch(target, frames, geometry, start, max_steps):
    """A path's targets ``(N, 3)`` in order on one manipulator (leaves ``(3,)``, frames ``(12,)``),
    each started from the previous converged solution, the first from ``start (3,)``: a scan."""

    def step(prev, x):
        out = _compensate_batch(x[None], frames, geometry, prev[None], max_steps)
        nxt = jnp.where(out[4][0] == Status.CONVERGED, out[1][0, jnp.array([0, 1, 5])], prev)
        return nxt, jax.tree_util.tree_map(lambda a: a[0], out)

    return jax.lax.scan(step, start, target)[1]


def compensate_path(
    targets: ArrayLike,
    geometry: Geometry,
    frames: Frames,
    *,
    tool: ArrayLike | None = None,
    start: ArrayLike | None = None,
    max_steps: int = solve.DEFAULT_MAX_STEPS,
) -> Compensation:
    """:func:`compensate` along a path: ``targets (N, 3)`` in order, each started from the previous
    converged solution (the first from ``start (3,)`` or the ideal model), so that the commands
    stay in one working mode as long as the path does. One manipulator and one pair of frames
    (no batch axes). :func:`path_problems` names the rows that need attention."""
    targets = _poses("targets", targets, 3)
    if targets.ndim != 2:
        raise ValueError(f"targets must have shape (N, 3), got {targets.shape}")
    tool = frames.platform if tool is None else tool
    if np.shape(frames.base) != (6,) or np.shape(tool) != (6,) or getattr(geometry, "batch_shape", ()) != ():
        raise ValueError("compensate_path takes one manipulator: geometry leaves (3,), frames.base and tool (6,)")
    n = targets.shape[0]
    if n == 0:
        return compensate(targets, geometry, frames, tool=tool, max_steps=max_steps)
    if start is None:  # the first target on its own
        start = compensate(targets[:1], geometry, frames, tool=tool, max_steps=max_steps).tool[0, jnp.array([0, 1, 5])]
    flat_x, flat_g, _, _, dtype = batching.prepare("targets", targets, geometry, None)
    size = batching.bucket_size(n)  # padded with the last target: one program per bucket
    flat_x = np.concatenate([flat_x, np.broadcast_to(flat_x[-1:], (size - n, 3))]) if n else flat_x
    packed = np.concatenate([np.asarray(frames.base, dtype), np.asarray(tool, dtype)])
    out = _path_batch(flat_x, packed, flat_g, jnp.asarray(start, dtype), max_steps)
    return Compensation._make(np.asarray(a)[:n] for a in out)


def path_problems(c: Compensation, near_singular: float = NEAR_SINGULAR) -> list:
    """The rows of a compensated path (or batch) that need attention, as ``(row, reason)`` (0-based):
    the target not reached (its status), or reached near a singularity (``cond`` above
    ``near_singular``)."""
    status, cond = np.asarray(c.status).ravel(), np.asarray(c.cond).ravel()
    out = []
    for i, (s, c) in enumerate(zip(status, cond)):
        if s != Status.CONVERGED:
            out.append((i, MESSAGES[Status(int(s))]))
        elif not c <= near_singular:
            out.append((i, f"near a singularity: the reduced Jacobian's condition number is {c:.3g}"))
    return out
