"""Compensation: the leg commands that put a (calibrated) manipulator's tool where it is asked.

A target is ``(z, psi, theta)`` of the tool frame {T} in the instrument's frame {W} (the angles
of its rotation in the pose convention): the three components a 3-RPS commands. The unknowns are
the other three, ``v = (x, y, phi)`` of {T} in {W}: with the target they give ``T_W``, hence the
platform pose in {O}, ``T(base)^-1 T_W T(tool)^-1``, and the residual is the IDS's three
constraint equations at that pose (each leg vector in its revolute plane). The legs then follow
in closed form, as in the IDS. The start solves the same problem for the ideal model (Newton);
the solve is :func:`rpsjax.lm.least_squares`; derivatives are implicit (forward and reverse
mode, with respect to the target, the geometry and both frames).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import kinematics as kin
from .frames import Frames, matrix_pose, pose_matrix
from .geometry import FIELDS, Geometry
from .lm import Status, least_squares
from .solve import DEFAULT_MAX_STEPS, IDS

_START_PASSES, _START_STEP = 12, 0.1  # Newton steps of the ideal model for the start, their largest size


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


def _compose(rot_a, t_a, rot_b, t_b):
    return rot_a @ rot_b, t_a + rot_a @ t_b


def _invert(rot, t):
    return rot.T, -rot.T @ t


def platform_pose(v, target, base, tool):
    """The pose of {O'} in {O} ``(6,)`` where {T} is at ``(v0, v1, target..., v2)`` in {W}: one problem."""
    rw, tw = pose_matrix(jnp.stack([v[0], v[1], target[0], target[1], target[2], v[2]]))
    rot, t = _compose(*_invert(*pose_matrix(base)), *_compose(rw, tw, *_invert(*pose_matrix(tool))))
    return matrix_pose(rot, t)


def _tool_pose(pose, base, tool):
    """The pose of {T} in {W} ``(6,)`` for a platform pose ``(6,)``: ``T(base) T(pose) T(tool)``."""
    rot, t = _compose(*pose_matrix(base), *_compose(*pose_matrix(pose), *pose_matrix(tool)))
    return matrix_pose(rot, t)


def _branches(g: dict):
    return kin.branches(Geometry(**g))


def _residual(v, target, g, base, tool):
    """The IDS's three constraint equations (m) of one problem at ``v`` (3,)."""
    pose = platform_pose(v, target, base, tool)
    t = kin.rotation_entries(pose[3], pose[4], pose[5])
    out = []
    for br in _branches(g):
        w = [pi - bi for pi, bi in zip(kin.platform_point(br, pose[:3], t), (br.b[0], br.b[1], 0.0))]
        axis = tuple(row[2] for row in br.frame)
        out.append(sum(a * x for a, x in zip(axis, w)) + jnp.sqrt(sum(x * x for x in w)) * br.sin_gamma)
    return jnp.stack(out)


def _start(target, g, base, tool):
    """``v (3,)`` from the ideal IDS: Newton's method on the platform's ``(z, psi, theta)`` in {O},
    the platform on the ideal IDS's solution, until its tool meets the target; from the level
    platform at a height of twice the base radius, so that the start is in the working mode
    however the instrument is placed."""
    geometry = Geometry(**g)

    def tool_of(s):  # the tool's pose in {W} with the platform at the ideal IDS of task s
        return _tool_pose(kin.ideal_pose(s, geometry), base, tool)

    def newton(_, s):  # a step of at most _START_STEP (m and rad): the angles' map is far from linear
        f = lambda s: tool_of(s)[2:5]  # noqa: E731
        step = jnp.linalg.solve(jax.jacfwd(f)(s), f(s) - target)
        return s - step * jnp.minimum(1.0, _START_STEP / jnp.max(jnp.abs(step)))

    s0 = jnp.stack([2.0 * jnp.mean(jnp.asarray(g["r_b"])), 0.0, 0.0]).astype(target.dtype)
    t = tool_of(jax.lax.fori_loop(0, _START_PASSES, newton, s0))
    return jnp.stack([t[0], t[1], t[5]])


def _batched(fn):
    """``fn`` of one problem over problems stacked on the last axis of every argument."""
    return jax.vmap(fn, in_axes=-1, out_axes=-1)


def _solve_v(target, g, base, tool, start, max_steps):
    """``v (3, B)``, status, steps and the reduced Jacobian of a batch (arguments batch-last)."""
    fun = lambda u, a: tuple(_batched(_residual)(jnp.stack(u), *a))  # noqa: E731
    v0 = _batched(_start)(target, g, base, tool) if start is None else start
    atol = 16 * jnp.finfo(target.dtype).eps * jnp.maximum(jnp.abs(target[0]), 1.0)
    args = (target, g, base, tool)
    res = least_squares(fun, v0, args, jax.tree_util.tree_map(lambda _: -1, args), atol=atol, max_steps=max_steps)
    return res.u, res.status, res.steps, res.jac


@functools.partial(jax.custom_jvp, nondiff_argnums=(5,))
def _solution(target, g, base, tool, start, max_steps):
    return _solve_v(target, g, base, tool, start, max_steps)[:3]


@_solution.defjvp
def _solution_jvp(max_steps, primals, tangents):
    target, g, base, tool, start = primals
    dtarget, dg, dbase, dtool, _ = tangents
    v, status, steps = _solution(target, g, base, tool, start, max_steps)

    def one(v, a, da):  # the implicit function theorem for one problem: J_v dv = -J_a da
        jv = jax.jacfwd(_residual)(v, *a)
        _, rhs = jax.jvp(lambda *b: _residual(v, *b), a, da)
        return -jnp.linalg.solve(jv, rhs)

    a, da = (target, g, base, tool), (dtarget, dg, dbase, dtool)
    dv = jax.vmap(one, in_axes=-1, out_axes=-1)(v, a, da)
    dv = jnp.where(status == Status.CONVERGED, dv, 0.0)
    zeros = lambda x: np.zeros(x.shape, jax.dtypes.float0)  # noqa: E731
    return (v, status, steps), (dv, zeros(status), zeros(steps))


def _recover(v, target, g, base, tool):
    """Platform pose, legs, revolute angles, tool pose and the 9 equations' residual of one problem."""
    pose = platform_pose(v, target, base, tool)
    brs = _branches(g)
    p, q, lam = IDS.recover((pose[0], pose[1], pose[5]), (pose[2], pose[3], pose[4]), brs)
    resid = jnp.max(jnp.abs(jnp.stack(kin.loop_equations(p, q, lam, brs))))
    return jnp.stack(p), jnp.stack(q), jnp.stack(lam), _tool_pose(pose, base, tool), resid


@functools.partial(jax.jit, static_argnames=("max_steps",))
def _compensate_flat(target, g, base, tool, start, max_steps):
    v, status, steps = _solution(target, g, base, tool, start, max_steps)
    pose, q, lam, tool_w, resid = _batched(_recover)(v, target, g, base, tool)
    jac = _batched(lambda *a: jax.jacfwd(_residual)(*a))(jax.lax.stop_gradient(v), target, g, base, tool)
    cond = jnp.linalg.cond(jnp.moveaxis(jax.lax.stop_gradient(jac), -1, 0), p=1)
    atol = 16 * jnp.finfo(target.dtype).eps * jnp.maximum(jnp.abs(target[0]), 1.0)
    status = jnp.where((status == Status.CONVERGED) & ~(resid <= 4 * atol), Status.MAX_STEPS, status)
    return q.T, tool_w.T, pose.T, lam.T, status, resid, steps, cond


def compensate(target, geometry: Geometry, frames: Frames, *, tool=None, start=None,
               max_steps: int = DEFAULT_MAX_STEPS) -> Compensation:
    """The leg commands that put the tool frame {T} at ``target`` in the instrument's frame {W}.

    Args:
      target: ``(..., 3)`` ``(z, psi, theta)`` of {T} in {W} (m, rad).
      geometry: the (identified) manipulator; leaves ``(3,)`` or ``(..., 3)`` broadcast with the target.
      frames: the (identified) measurement frames: ``frames.base`` places {O} in {W}.
      tool: ``(6,)`` or ``(..., 6)`` pose of {T} in {O'} (default: the measured frame ``frames.platform``).
      start: optional ``(..., 3)`` ``(x, y, phi)`` of {T} in {W} to start from (e.g. the previous
        solution's ``tool[..., [0, 1, 5]]`` along a path), default from the ideal IDS.
      max_steps: Levenberg-Marquardt steps allowed per problem.
    """
    target = jnp.asarray(target, float)
    if target.shape[-1:] != (3,) or not jnp.issubdtype(target.dtype, jnp.floating):
        raise ValueError(f"target must be real with shape (..., 3): z, psi, theta of the tool in {{W}}, got {target.shape}")
    tool = frames.platform if tool is None else tool
    batch = target.shape[:-1]
    b = int(np.prod(batch, dtype=int))
    flat = lambda a, k: jnp.broadcast_to(jnp.asarray(a, target.dtype), batch + (k,)).reshape(b, k).T  # noqa: E731
    g = {f: flat(getattr(geometry, f), 3) for f in FIELDS}
    s = None if start is None else flat(start, 3)
    out = _compensate_flat(flat(target, 3), g, flat(frames.base, 6), flat(tool, 6), s, max_steps)
    shape = lambda a, tail: a.reshape(batch + tail)  # noqa: E731
    q, tool_w, pose, lam, status, resid, steps, cond = out
    return Compensation(shape(q, (3,)), shape(tool_w, (6,)), shape(pose, (6,)), shape(lam, (3,)),
                        shape(status, ()), shape(resid, ()), shape(steps, ()), shape(cond, ()))
