"""Implicit derivatives of the displacement problems (any :class:`rpsjax._solve.Problem`).

The derivative of the solution ``u`` of ``F(u, p) = 0`` is ``du = -(dF/du)^-1 dF/dp dp``, with
``F`` the 9 loop equations; it is solved by block elimination down to one 3x3 system per
problem (:func:`linearised`), whose matrix is the LM's reduced Jacobian up to row scaling. The
solves' JVP (:func:`tangent_solve`), the sensitivities (:func:`parameter_tangents`) and the
compensation's derivative use it.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, NamedTuple

import jax
import jax.numpy as jnp

from . import _kinematics as kin
from . import _vec as vec
from ._fusion import cos_sin_each, stored
from ._geometry import FIELDS, Geometry

if TYPE_CHECKING:
    from ._solve import Problem


class Elimination(NamedTuple):
    """Per-branch quantities of the linearised loop equations (lists of 3, components ``(B,)``):
    the unit leg direction ``m``, ``n`` orthogonal to it in the leg's plane of motion, ``g``
    orthogonal to both, ``r = T a'_i``, ``r_rate`` its derivatives by ``(psi, theta, phi)``,
    ``tl = (q + dq) cos gamma`` and the cosines and sines of ``psi, theta``."""

    m: list
    n: list
    g: list
    r: list
    r_rate: list
    tl: list
    angles: tuple


def batch_last(geometry, columns=False):
    """Leaves ``(B, 3)`` -> ``(3, B)``; shared ``(3,)`` leaves stay, or become ``(3, 1)`` with ``columns``."""
    col = lambda a: a[:, None] if columns and a.ndim == 1 else a.T  # noqa: E731
    return Geometry(**{f: col(getattr(geometry, f)) for f in FIELDS})


def sanitized(problem: Problem, converged, geometry_last, u, known):
    """``(geometry_last, u, known)`` with unconverged problems replaced by a regular one (finite, non-degenerate):
    ``geometry_last`` batch-last with ``(3, 1)`` shared leaves, ``u (B, n)``, ``known (B, k)``; an unconverged
    problem gets the nominal manipulator, ``problem.regular_known`` and ``u = 0``."""
    keep = converged & jnp.all(jnp.isfinite(u), -1) & jnp.all(jnp.isfinite(known), -1)
    for f in FIELDS:
        a = getattr(geometry_last, f)
        if a.shape[-1] != 1:  # per problem
            keep = keep & jnp.all(jnp.isfinite(a), 0)
    nominal = Geometry.nominal()
    fields = {}
    for f in FIELDS:
        a, n = getattr(geometry_last, f), jnp.asarray(getattr(nominal, f), u.dtype)[:, None]
        # A leaf shared by the batch is replaced only when no problem can use it.
        use = (jnp.all(jnp.isfinite(a)) & jnp.any(keep)) if a.shape[-1] == 1 else keep
        fields[f] = jnp.where(use, a, n)
    safe_known = jnp.array(problem.regular_known, u.dtype)
    return Geometry(**fields), jnp.where(keep[:, None], u, 0.0), jnp.where(keep[:, None], known, safe_known)


def _direction_last(a):
    """A stacked tangent ``(D, B, 3)`` or ``(D, 3)`` in batch-last form ``(D, 3, B)`` or ``(D, 3, 1)``."""
    return jnp.swapaxes(a, -1, -2) if a.ndim == 3 else a[..., None]


def linearised(problem: Problem, u, converged, known, geometry, dknown, dgeometry):
    """Tangents of the solution and of the joints for ``D`` directions: two tuples of 9 ``(D, B)``.

    Differentiates the 9 loop equations ``L_i(q_i, lam_i) = p + T a'_i`` (leg side = platform
    side). Per branch, the leg side moves by ``m_i dq_i + t_i dlam_i`` plus its explicit part,
    with ``m_i`` the unit leg direction and ``t_i = l_i cos(gamma_i) n_i`` (``n_i`` unit,
    orthogonal to ``m_i``); the platform side by ``dp + omega x r_i`` (``r_i = T a'_i``,
    ``omega`` the angular velocity) plus its explicit part. The 9x9 system is solved by
    eliminating down to 3x3:
      FDS: the dot of branch differences with ``r_i - r_j`` removes ``dp`` and ``omega`` and
        leaves 3 equations in ``dlam``; then ``omega`` and ``dp`` follow from the rigid motion
        of the three joints, and the angle rates from ``omega``.
      IDS: the dot with ``g_i``, orthogonal to ``m_i`` and ``n_i``, removes ``dq_i, dlam_i`` and
        leaves 3 equations in ``(dx, dy, dphi)``; then ``dq_i, dlam_i`` by projection.
    The 3x3 matrices are the rows of the LM's reduced Jacobian, each scaled by a constant.
    Returns zero tangents for unconverged problems and for a singular 3x3 matrix.
    """
    dks, dgs = _direction_last(dknown), jax.tree_util.tree_map(_direction_last, dgeometry)

    def branch_tangents(geometry_last):  # the Branch tangents of every direction (leaves (D, B or 1))
        # A direction shared by the batch against a per-problem leaf is broadcast to the leaf.
        def like(d):
            return jax.tree_util.tree_map(
                lambda t, g: jnp.broadcast_to(t, jnp.broadcast_shapes(t.shape, g.shape)), d, geometry_last
            )

        return jax.vmap(lambda d: jax.jvp(lambda x: kin.branches(x, axis=0), (geometry_last,), (like(d),))[1])(dgs)

    lin = _linearisation(problem, u, converged, known, geometry, branch_tangents)

    def one(dk, dbr):  # one direction: dk (3, B or 1), dbr the Branch tangents
        dl, ex = zip(*(lin.explicit(i, dk, dbr[i]) for i in range(3)))
        du, z = problem.unknowns_tangent(ex, lin.e, lin.solve3, lin.store)
        da = [x for i in range(3) for x in vec.add(z[i], dl[i])]
        return lin.masked(du), lin.masked(da)

    return jax.vmap(one)(dks, lin.dbrs)


def parameter_tangents(problem: Problem, u, converged, known, geometry, *, entries=None, unknowns=None, joints: bool = True):
    """Tangents of the solution and of the joints for a unit change of each of the 24 geometry
    entries: ``(24, 9, B)`` each (entry ``3 * FIELDS.index(field) + branch``; the batch last, as
    computed). ``entries`` and ``unknowns`` (static tuples of indices) keep only those entries
    and components of ``u``, in that order: ``(len(entries), len(unknowns), B)``; the joints'
    ``(len(entries), 9, B)``, or None without ``joints``.

    The same as :func:`linearised` with those unit directions, using that each moves one
    branch: only that branch's factors and explicit parts are differentiated, and the unknowns'
    response is computed once per problem for each of the 9 explicit components (3 per
    branch), then combined (the response is linear in them). What is not kept is not computed:
    the outputs, written once, are most of the cost.
    """
    dtype = u.dtype
    entries = tuple(range(3 * len(FIELDS))) if entries is None else tuple(entries)
    unknowns = tuple(range(9)) if unknowns is None else tuple(unknowns)

    def branch_tangents(geometry_last):  # per branch, its factors' tangents by each of its 8 fields (leaves (8, B or 1))
        eye = jnp.eye(len(FIELDS), dtype=dtype)
        out = []
        for b in range(3):
            prim = tuple(getattr(geometry_last, f)[b] for f in FIELDS)
            out.append(
                jax.vmap(
                    lambda row, prim=prim: jax.jvp(
                        kin.branch, prim, tuple(row[j] * jnp.ones_like(p) for j, p in enumerate(prim))
                    )[1]
                )(eye)
            )
        return out

    lin = _linearisation(problem, u, converged, known, geometry, branch_tangents)
    shape = lin.e.tl[0].shape

    def response(x):  # the kept unknowns' (and the joints') tangents for explicit parts x (9,)
        du, z = problem.unknowns_tangent([tuple(x[3 * i + r] for r in range(3)) for i in range(3)], lin.e, lin.solve3, lin.store)
        stack = lambda xs: jnp.stack(jnp.broadcast_arrays(*xs, jnp.zeros(shape, dtype))[:-1])  # noqa: E731
        return stack([du[k] for k in unknowns]), (stack([c for v in z for c in v]) if joints else None)

    r_du, r_da = lin.store(lambda: jax.vmap(response)(jnp.eye(9, dtype=dtype)))  # (9 components, ., B)
    zero = (0.0, 0.0, 0.0)
    parts = [
        lin.store(
            lambda db, b=b: jax.vmap(
                lambda d: jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, shape), lin.explicit(b, zero, d))
            )(db),
            lin.dbrs[b],
        )
        for b in range(3)
    ]
    du, da = [], []
    for b in range(3):  # each output as a linear combination of the branch's explicit parts (8 fields, ., B)
        dl, ex = parts[b]  # 3-tuples of (8 fields, B)
        du.append(sum(r_du[3 * b + r][None] * ex[r][:, None] for r in range(3)))
        if joints:  # the joints of branch b also move with its leg side's explicit part
            legs = jnp.stack([dl[k - 3 * b] if 3 * b <= k < 3 * b + 3 else jnp.zeros_like(dl[0]) for k in range(9)], 1)
            da.append(sum(r_da[3 * b + r][None] * ex[r][:, None] for r in range(3)) + legs)

    def order(xs):  # (24 entries, ., B) -> the kept entries, by runs of consecutive ones (slices, not a gather)
        xs = jnp.stack(xs, 1).reshape((3 * len(FIELDS),) + xs[0].shape[1:])
        runs, start = [], 0
        for i in range(1, len(entries) + 1):
            if i == len(entries) or entries[i] != entries[i - 1] + 1:
                runs.append(xs[entries[start] : entries[i - 1] + 1])
                start = i
        return jnp.where(lin.ok, jnp.concatenate(runs), 0.0)

    return order(du), (order(da) if joints else None)


class _Linearisation(NamedTuple):
    """What every direction of :func:`linearised` shares (see :func:`_linearisation`)."""

    dbrs: Any  # the Branch tangents, as ``branch_tangents`` made them
    e: Elimination
    ok: jax.Array  # (B,) converged and the 3x3 matrix invertible
    solve3: Callable  # b (3 arrays) -> the 3x3 inverse times b
    store: Callable  # fusion.stored for this batch
    explicit: Callable  # (i, dk, db) -> branch i's explicit parts (leg side, loop equation)

    def masked(self, xs):
        """Tangents ``xs`` (arrays), zero where not :attr:`ok`."""
        return tuple(jnp.where(self.ok, x, 0.0) for x in jnp.broadcast_arrays(*xs, self.ok)[:-1])


def _linearisation(problem: Problem, u, converged, known, geometry, branch_tangents) -> _Linearisation:
    """The factors of the linearised loop equations at the solutions (see :func:`linearised`);
    ``branch_tangents(geometry_last)`` gives the Branch tangents of the directions from the geometry
    batch-last (computed and stored with the Branch factors)."""
    geometry_last, u, known = sanitized(problem, converged, batch_last(geometry, columns=True), u, known)
    pose, q, lam = (tuple(x.T) for x in problem.unpack(u, known))
    store = functools.partial(stored, u)  # (u is not batched over the directions)

    def stage1(geometry_last, pose, lam):  # the Branch factors and their tangents
        branch_factors = kin.branches(geometry_last, axis=0)
        rot = lambda a: kin.rotation_entries(*a)  # noqa: E731
        units = [tuple(jnp.ones_like(x) if j == i else jnp.zeros_like(x) for j, x in enumerate(pose[3:])) for i in range(3)]
        t_rate = [jax.jvp(rot, (pose[3:],), (e,))[1] for e in units]  # d T / d psi, d theta, d phi
        return (
            branch_factors,
            branch_tangents(geometry_last),
            rot(pose[3:]),
            t_rate,
            cos_sin_each(*lam, pose[3], pose[4]),
        )

    branch_factors, dbrs, t, t_rate, trig = store(stage1, geometry_last, pose, lam)
    cl, sl = zip(*trig[:3])
    angles = (*trig[3], *trig[4])  # cos, sin psi; cos, sin theta

    def stage2(branch_factors, t, t_rate, cl, sl, q):  # per branch: m, n, g, r, d r / d (psi, theta, phi), |t|
        m, n, g, r, r_rate, tl = [], [], [], [], [], []
        for i, br in enumerate(branch_factors):
            m.append(vec.mv(br.frame, (cl[i] * br.cos_gamma, sl[i] * br.cos_gamma, -br.sin_gamma)))
            n.append(vec.mv(br.frame, (-sl[i], cl[i], 0.0)))
            g.append(vec.mv(br.frame, (-cl[i] * br.sin_gamma, -sl[i] * br.sin_gamma, -br.cos_gamma)))
            a = (br.a[0], br.a[1], 0.0)
            r.append(vec.mv(t, a))
            r_rate.append([vec.mv(tr, a) for tr in t_rate])
            tl.append((q[i] + br.dq) * br.cos_gamma)
        return jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, q[0].shape), (m, n, g, r, r_rate, tl))

    m, n, g, r, r_rate, tl = store(stage2, branch_factors, t, t_rate, cl, sl, q)
    e = Elimination(m, n, g, r, r_rate, tl, angles)

    def inverse(a, converged):  # its inverse (identity where singular) and the mask
        _, det = vec.inverse3(a)
        ok = converged & (det != 0) & jnp.isfinite(det)
        return vec.inverse3([[jnp.where(ok, a[i][j], float(i == j)) for j in range(3)] for i in range(3)])[0], ok

    inv, ok = store(inverse, store(lambda e: problem.eliminated_matrix(e), e), converged)
    solve3 = lambda b: tuple(inv[i][0] * b[0] + inv[i][1] * b[1] + inv[i][2] * b[2] for i in range(3))  # noqa: E731

    def explicit(i, dk, db):  # branch i's explicit parts: of the leg side, of the loop equation
        br = branch_factors[i]
        dlength_known, dplat_known = problem.known_tangent(i, dk, e)
        length, dlength = q[i] + br.dq, db.dq + dlength_known
        c = (cl[i] * br.cos_gamma, sl[i] * br.cos_gamma, -br.sin_gamma)
        dc = (cl[i] * db.cos_gamma, sl[i] * db.cos_gamma, -db.sin_gamma)
        dd = vec.add(vec.mv(db.frame, c), vec.mv(br.frame, dc))
        dl = vec.add((db.b[0], db.b[1], 0.0), vec.add(vec.scale(dlength, e.m[i]), vec.scale(length, dd)))
        dplat = vec.add(vec.mv(t, (db.a[0], db.a[1], 0.0)), dplat_known)
        return jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, q[0].shape), (dl, vec.sub(dl, dplat)))

    return _Linearisation(dbrs, e, ok, solve3, store, explicit)


def tangent_solve(problem: Problem, u, converged, known, geometry, dknown, dgeometry):
    """Solution tangents ``du = -(dF/du)^-1 dF/dp dp`` for ``D`` directions at once.

    The implicit derivative of the solves (their JVP uses it with one direction), from the 9
    loop equations by the block elimination of :func:`linearised`: one 3x3 inverse per
    problem for all directions. The directions are a vmapped axis: one trace for any D.

    Args:
      u: ``(B, 9)`` full unknowns at the solution; ``converged``: ``(B,)``.
      known, geometry: the flat batch as given to the solve (``(B, 3)``; leaves ``(B, 3)`` or ``(3,)``).
      dknown: ``(D, B, 3)`` or ``(D, 3)`` (one tangent for the whole batch);
      dgeometry: a Geometry of such stacked tangents.
    Returns ``(D, B, 9)``, zero for unconverged problems (and for a singular reduced Jacobian).
    Their values are first replaced by a regular problem (the nominal manipulator), so that no
    NaN or inf enters the linear map, whose transpose (reverse mode) would otherwise spread it.
    """
    return jnp.stack(linearised(problem, u, converged, known, geometry, dknown, dgeometry)[0], -1)
