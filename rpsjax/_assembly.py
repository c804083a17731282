"""Every assembly mode of the forward displacement problem: all real solutions of the FDS.

Method (ideal and extended model alike). Leg ``i`` turns about its revolute axis, so its
spherical joint moves on a circle, ``A_i(lam_i) = c_i + U_i cos lam_i + V_i sin lam_i`` with
``U_i``, ``V_i`` orthogonal and of length ``(q_i + dq_i) cos gamma_i``. The loop closes exactly
when the three joints form the platform's triangle, ``|A_i - A_j| = |a'_i - a'_j|``: three
equations, each bilinear in ``(1, cos, sin)`` of two angles. In ``z_i = exp(i lam_i)`` each is
a biquadratic ``E_ij(z_i, z_j)``. Eliminating ``z_3`` (the resultant of two quadratics) and then
``z_2`` (the resultant of a quadratic and a quartic, evaluated through the quadratic's roots in
homogeneous form) leaves one polynomial of degree 16 in ``z_1`` whose real solutions lie on the
unit circle; its coefficients come from 17 values on that circle (a discrete Fourier
transform), its 16 complex roots from the Aberth-Ehrlich iteration (plain arithmetic: any JAX
backend). Each root near the unit circle gives ``lam_1``, then ``lam_2`` and ``lam_3`` from the
intersection of a circle with a sphere; every candidate is polished by the FDS solver on the
reduced system and kept only if the 9 loop equations then hold (status CONVERGED). Roots that
share ``lam_1`` with another solution retry the other three angle pairs. The working mode, the
solution :func:`rpsjax.fds` returns, is solved in the same batch from the default start and
joins the candidates. Candidates that polish to the same solution are merged.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from . import _kinematics as kin
from . import _vec as vec
from ._batching import as_batch, bucketed, prepare
from ._geometry import Geometry
from ._lm import Status
from ._programs import kept
from ._solve import FDS, fds_start_angles, solve_batch

MODES = 16  #: the most real solutions there can be (the degree of the eliminated polynomial)
_SAMPLES = MODES + 1
_ROOT_STEPS = 60  # Aberth iterations at most (median 16, 97th percentile 20 on random leg lengths)
_ROOT_TOL = 1e-12  # correction at which a root stops moving (the roots that matter have |z| = 1)
_REAL_TOL = 1e-2  # ||z| - 1| below which a root is tried as a real solution (clusters of
# nearly equal roots come out of the polynomial only to about the cube root of its rounding)
_CLUSTER = 1e-2  # roots closer than this are a cluster: their candidates are all tried
_SAME = 1e-7  # rad: two polished solutions closer than this in every lam are one
_NEAR = 1e-3  # rad: solutions closer than this in every angle are about to merge
_NEAR_COND = 1e6  # or the reduced Jacobian's condition number above which a mode is about to merge
_POLISH_STEPS = 30
_TIE = 1e-9  # m or rad: heights or angles equal to this are ties in the order
_PASSES = 4  # candidate pairs tried per root, closest first
_MISS = 1e-3  # relative: a circle further than this from its sphere gives no candidate


class Assemblies(NamedTuple):
    """Every real FDS solution, batch shape ``...``, ``M = 16`` slots per problem.

    Valid solutions fill the first ``count`` slots, ordered by the platform's height ``z``,
    highest first (so the modes above the base come before their mirror images below it;
    heights within 1 nm tie and are ordered by ``lam_1``, then ``lam_2``, ``lam_3``, to 1e-9 rad); the
    remaining slots hold NaN and ``valid = False``.

    Attributes:
      pose: ``(..., M, 6)`` ``(x, y, z, psi, theta, phi)``, metres and radians.
      lam: ``(..., M, 3)`` revolute joint variables (rad), in ``(-pi, pi]``.
      valid: ``(..., M)`` bool, a solution of the 9 loop equations (status CONVERGED).
      count: ``(...)`` int32 number of valid slots (0: the legs cannot be assembled).
      residual: ``(..., M)`` max abs of the 9 loop equations (m).
      cond: ``(..., M)`` 1-norm condition number of the reduced 3x3 Jacobian.
      iterations: ``(..., M)`` int32 LM steps the polish of this solution took.
      near_double: ``(..., M)`` bool, two modes about to merge at a singularity: another
        solution lies within 1e-3 rad in every angle, or ``cond`` exceeds 1e6. (Solutions
        closer than 1e-7 rad are one solution and reported once.)
      working: ``(...)`` int32 slot of the solution :func:`rpsjax.fds` returns, -1 where that
        solve did not converge.
    """

    pose: jax.Array
    lam: jax.Array
    valid: jax.Array
    count: jax.Array  # type: ignore[assignment]  # (a field named as tuple.count)
    residual: jax.Array
    cond: jax.Array
    iterations: jax.Array
    near_double: jax.Array
    working: jax.Array


# ---------------------------------------------------------------------------- the polynomial


def _circles(branch_factors, q):
    """Per leg ``(c, U, V)``: its joint's circle ``c + U cos lam + V sin lam`` (3-tuples)."""
    out = []
    for i, br in enumerate(branch_factors):
        length = q[i] + br.dq
        col = [tuple(br.frame[r][j] for r in range(3)) for j in range(3)]
        radius = length * br.cos_gamma
        c = (
            br.b[0] - length * br.sin_gamma * col[2][0],
            br.b[1] - length * br.sin_gamma * col[2][1],
            -length * br.sin_gamma * col[2][2],
        )
        out.append((c, tuple(radius * x for x in col[0]), tuple(radius * x for x in col[1])))
    return out


def _side2(branch_factors, i, j):
    """``|a'_i - a'_j|^2``: the squared side of the platform triangle."""
    return (branch_factors[i].a[0] - branch_factors[j].a[0]) ** 2 + (branch_factors[i].a[1] - branch_factors[j].a[1]) ** 2


# z (1, cos, sin) in powers (1, z, z^2) of z = exp(i lam).
_W = np.array([[0.0, 1.0, 0.0], [0.5, 0.0, 0.5], [0.5j, 0.0, -0.5j]])


def _biquadratic(ci, cj, side2):
    """Coefficients ``C[a][b]`` of ``z_i z_j (|A_i - A_j|^2 - side2) = sum C z_i^a z_j^b`` (complex)."""
    (c1, u1, v1), (c2, u2, v2) = ci, cj
    e = vec.sub(c1, c2)
    k = [
        [vec.dot(e, e) + vec.dot(u1, u1) + vec.dot(u2, u2) - side2, -2 * vec.dot(e, u2), -2 * vec.dot(e, v2)],
        [2 * vec.dot(e, u1), -2 * vec.dot(u1, u2), -2 * vec.dot(u1, v2)],
        [2 * vec.dot(e, v1), -2 * vec.dot(v1, u2), -2 * vec.dot(v1, v2)],
    ]

    def entry(a, b):  # real and imaginary parts summed apart: no implicit float-to-complex promotion
        w = [(complex(_W[r, a] * _W[s, b]), k[r][s]) for r in range(3) for s in range(3) if _W[r, a] and _W[s, b]]
        parts = [sum(getattr(c, part) * x for c, x in w if getattr(c, part)) for part in ("real", "imag")]
        like = next(p for p in parts if not isinstance(p, int))
        return jax.lax.complex(*jnp.broadcast_arrays(*(jnp.zeros_like(like) if isinstance(p, int) else p for p in parts)))

    return [[entry(a, b) for b in range(3)] for a in range(3)]


def _poly_mul(a, b):
    """Product of two polynomials given as coefficient lists (lowest power first)."""
    out = [0.0] * (len(a) + len(b) - 1)
    for i, x in enumerate(a):
        for j, y in enumerate(b):
            out[i + j] = out[i + j] + x * y
    return out


def _poly_sub(a, b):
    return [x - y for x, y in zip(a, b)]


def _homogeneous(g, u, v):
    """``sum_k g_k u^k v^(n-k)`` for a coefficient list ``g`` of degree ``n``."""
    n = len(g) - 1
    return sum(g[k] * u**k * v ** (n - k) for k in range(n + 1))


def _eliminated_values(c12, c23, c31, w):
    """The degree-16 polynomial in ``z_1`` at the points ``w (S,)`` (complex), ``(B, S)``."""
    pw = [w**a for a in range(3)]
    col = lambda c, b: [x[..., None] for x in (c[0][b], c[1][b], c[2][b])]  # noqa: E731  (poly in t_i)
    at = lambda coefs: sum(x[..., None] * p for x, p in zip(coefs, pw))  # noqa: E731  (value at z_1 = w)
    # E_23 as a quadratic in z_3: coefficients A_b(z_2) = C23[:, b]; E_31 in z_3: B_a(z_1) = C31[a, :].
    a = [col(c23, b) for b in range(3)]
    b = [at(c31[k]) for k in range(3)]
    scale = lambda p, s: [x * s for x in p]  # noqa: E731
    x = _poly_sub(scale(a[2], b[0]), scale(a[0], b[2]))
    y = _poly_sub(scale(a[2], b[1]), scale(a[1], b[2]))
    z = _poly_sub(scale(a[1], b[0]), scale(a[0], b[1]))
    r = _poly_sub(_poly_mul(x, x), _poly_mul(y, z))  # Res_z3: quartic in z_2, 5 coefficients
    # E_12 as a quadratic in z_2 at z_1 = w; its roots in homogeneous form (u : v).
    f0, f1, f2 = (at([c12[0][b], c12[1][b], c12[2][b]]) for b in range(3))
    root = jnp.sqrt(f1 * f1 - 4 * f2 * f0)
    root = jnp.where(jnp.real(jnp.conj(f1) * root) >= 0, root, -root)
    qq = -0.5 * (f1 + root)
    return _homogeneous(r, qq, f2) * _homogeneous(r, f0, qq) / qq**4


def _polynomial(c12, c23, c31, dtype):
    """Complex coefficients ``(B, 17)`` of the eliminated polynomial, lowest power first, max |.| = 1."""
    ctype = jnp.complex128 if dtype == jnp.float64 else jnp.complex64
    k = np.arange(_SAMPLES)
    w = jnp.asarray(np.exp(2j * np.pi * k / _SAMPLES), ctype)
    values = _eliminated_values(c12, c23, c31, w)
    dft = jnp.asarray(np.exp(-2j * np.pi * np.outer(k, k) / _SAMPLES) / _SAMPLES, ctype)
    coefs = values @ dft
    big = jnp.max(jnp.abs(coefs), -1, keepdims=True)
    return coefs / jnp.where(big > 0, big, 1.0).astype(ctype)


# ---------------------------------------------------------------------------- the roots


class _Roots(NamedTuple):
    """The Aberth-Ehrlich iteration's state: the roots ``x + i y`` ``(n, B)``, which have
    stopped moving, each one's last correction and the iterations taken."""

    x: jax.Array
    y: jax.Array
    done: jax.Array
    last: jax.Array
    iterations: jax.Array


def _aberth(cr, ci):
    """All ``n`` roots of the polynomials with coefficients ``cr + i ci``, each ``(n+1, B)``.

    The Aberth-Ehrlich iteration in real arithmetic, batch last: ``(re, im)``, each ``(n, B)``.
    Each root stops moving once its correction is below ``_ROOT_TOL``; the polish that follows
    makes the solutions exact. Starts on the unit circle, where the real solutions lie.
    """
    n = cr.shape[0] - 1
    dtype = cr.dtype
    angle = 2 * np.pi * (np.arange(n) + 0.25) / n + 0.4
    x0 = jnp.broadcast_to(jnp.asarray(1.02 * np.cos(angle), dtype)[:, None], (n, cr.shape[1]))
    y0 = jnp.broadcast_to(jnp.asarray(1.02 * np.sin(angle), dtype)[:, None], (n, cr.shape[1]))
    eye = np.eye(n, dtype=bool)[:, :, None]

    def step(coefs, state: _Roots) -> _Roots:
        cr, ci = coefs
        x, y, done, last, it = state
        pr, pi, dr, di = (jnp.zeros_like(x) for _ in range(4))
        for k in range(n, -1, -1):  # Horner for p and p'
            dr, di = dr * x - di * y + pr, dr * y + di * x + pi
            pr, pi = pr * x - pi * y + cr[k][None], pr * y + pi * x + ci[k][None]
        den = dr * dr + di * di
        wr, wi = (pr * dr + pi * di) / den, (pi * dr - pr * di) / den  # w = p / p'
        ddx, ddy = x[:, None] - x[None, :], y[:, None] - y[None, :]
        m = jnp.where(eye, 1.0, ddx * ddx + ddy * ddy)
        sr = jnp.sum(jnp.where(eye, 0.0, ddx / m), 1)  # s = sum_j 1 / (z_k - z_j)
        si = jnp.sum(jnp.where(eye, 0.0, -ddy / m), 1)
        er, ei = 1.0 - (wr * sr - wi * si), -(wr * si + wi * sr)
        e2 = er * er + ei * ei
        dx, dy = (wr * er + wi * ei) / e2, (wi * er - wr * ei) / e2  # dz = w / (1 - w s)
        frozen = done | ~(jnp.isfinite(dx) & jnp.isfinite(dy))
        dx, dy = jnp.where(frozen, 0.0, dx), jnp.where(frozen, 0.0, dy)
        # Done: the correction is tiny, or small and no longer shrinking (rounding-limited).
        size = jnp.sqrt(dx * dx + dy * dy)
        done = done | (size <= _ROOT_TOL) | ((size >= last) & (size <= 1e-6))
        return _Roots(x - dx, y - dy, done, jnp.where(done, last, size), it + 1)

    def run(coefs, state: _Roots, left) -> _Roots:
        def cond(state):
            return (state.iterations < _ROOT_STEPS) & (jnp.sum(~jnp.all(state.done, 0)) > left)

        return jax.lax.while_loop(cond, functools.partial(step, coefs), state)

    batch = cr.shape[1]
    coefs = (cr, ci)
    state = _Roots(x0, y0, jnp.zeros(x0.shape, bool), jnp.full(x0.shape, jnp.inf, dtype), jnp.asarray(0, jnp.int32))
    small = batch // 32
    if small == 0:
        return run(coefs, state, 0)[:2]
    # Once at most 1/32 of the problems are still moving, finish those in a batch that small.
    state = run(coefs, state, small)
    x, y, done, last, it = state
    (idx,) = jnp.nonzero(~jnp.all(done, 0), size=small, fill_value=batch)
    take = lambda a: a[:, jnp.minimum(idx, batch - 1)]  # noqa: E731
    x_part, y_part = run((take(cr), take(ci)), _Roots(take(x), take(y), take(done) | (idx >= batch)[None], take(last), it), 0)[:2]
    return x.at[:, idx].set(x_part, mode="drop"), y.at[:, idx].set(y_part, mode="drop")


# ---------------------------------------------------------------------------- the candidates


def _on_circle(circle, centre, side2):
    """Where ``circle`` meets the sphere of squared radius ``side2`` about ``centre``.

    ``|c + U cos + V sin - centre|^2 = side2`` is ``al cos + be sin = ga`` (``U``, ``V`` orthogonal
    and of equal length). Returns the ``(cos, sin)`` of the two angles, and by how much
    ``|ga| / hypot(al, be)`` exceeds 1 (> 0: the circle misses the sphere).
    """
    c, u, v = circle
    e = vec.sub(c, centre)
    al, be = 2 * vec.dot(e, u), 2 * vec.dot(e, v)
    ga = side2 - vec.dot(e, e) - vec.dot(u, u)
    h = jnp.sqrt(al * al + be * be)
    h = jnp.where(h > 0, h, 1.0)
    cb, sb, ratio = al / h, be / h, ga / h
    r = jnp.clip(ratio, -1.0, 1.0)
    s = jnp.sqrt(1.0 - r * r)
    return ((cb * r - sb * s, sb * r + cb * s), (cb * r + sb * s, sb * r - cb * s)), jnp.abs(ratio) - 1.0


def _point(circle, cs):
    """The circle's point at the angle of cosine and sine ``cs``."""
    (c, u, v), (cl, sl) = circle, cs
    return tuple(c[r] + u[r] * cl + v[r] * sl for r in range(3))


def _candidates(re, im, circles, branch_factors):
    """Start angles from the roots ``re + i im (B, n)`` in ``z_1 = exp(i lam_1)``.

    ``lam_1`` is the root's argument; leg 2's joint meets the sphere of radius ``|a'_1 - a'_2|``
    about ``A_1`` at two angles, leg 3's at two more, and of the four pairs the one closest to
    ``|A_2 - A_3| = |a'_2 - a'_3|`` is the candidate. Two solutions can share ``lam_1`` (two
    nearly equal roots), so all four pairs are returned, closest first. Returns ``(B, n, 4, 3)``
    and ``real (B, n)``: the root is nearly real and both circles reach their spheres.
    """
    size = jnp.hypot(re, im)
    real = jnp.abs(size - 1.0) <= _REAL_TOL
    cs1 = (re / size, im / size)
    expand = lambda circle: tuple(tuple(x[..., None] for x in part) for part in circle)  # noqa: E731
    c1, c2, c3 = (expand(c) for c in circles)
    a1 = _point(c1, cs1)
    s12, s23, s31 = (_side2(branch_factors, i, j)[..., None] for i, j in ((0, 1), (1, 2), (2, 0)))
    cs2, miss2 = _on_circle(c2, a1, s12)
    cs3, miss3 = _on_circle(c3, a1, s31)
    pairs = [(x2, x3) for x2 in cs2 for x3 in cs3]
    err = []
    for x2, x3 in pairs:
        d = vec.sub(_point(c2, x2), _point(c3, x3))
        err.append(jnp.abs(vec.dot(d, d) - s23))
    # Rank the four pairs by their error (ties by order): ranked[r] is the r-th closest.
    rank = [
        sum(((err[j] < err[k]) | ((err[j] == err[k]) & (j < k))).astype(jnp.int32) for j in range(4) if j != k) for k in range(4)
    ]
    lam1 = jnp.arctan2(im, re)
    ranked = []
    for r in range(4):
        part = lambda leg, c: functools.reduce(  # noqa: E731
            lambda acc, k: jnp.where(rank[k] == r, pairs[k][leg][c], acc), range(4), pairs[0][leg][c]
        )
        ranked.append(jnp.stack([lam1, jnp.arctan2(part(0, 1), part(0, 0)), jnp.arctan2(part(1, 1), part(1, 0))], -1))
    reach = (miss2 <= _MISS) & (miss3 <= _MISS)
    return jnp.stack(ranked, -2), real & reach


# ---------------------------------------------------------------------------- the batch


def _clustered(re, im):
    """``(B, n)`` True where another root lies within ``_CLUSTER`` of this one (roots near the unit circle)."""
    diff = jnp.hypot(re[..., :, None] - re[..., None, :], im[..., :, None] - im[..., None, :])
    diff = jnp.where(jnp.eye(re.shape[-1], dtype=bool), jnp.inf, diff)
    return jnp.min(diff, -1) <= _CLUSTER


def _solve_lanes(q, geometry, prob, start, max_steps):
    """The FDS solver on lanes of problems ``prob (L,)`` from start angles ``start (L, 3)``:
    ``(pose, lam in (-pi, pi], converged, residual, cond, steps)``, each ``(L, ...)``."""
    pick = lambda x: x[prob] if x.ndim == 2 else x  # noqa: E731
    pose, _, lam, status, _, resid, steps, cond = solve_batch(
        FDS, q[prob], jax.tree_util.tree_map(pick, geometry), start, max_steps
    )
    return pose, jnp.arctan2(jnp.sin(lam), jnp.cos(lam)), status == Status.CONVERGED, resid, cond, steps


def _polish(q, geometry, starts, max_steps):
    """:func:`_solve_lanes` from start angles ``starts (B, S, 3)`` (NaN: skip), shaped ``(B, S, ...)``."""
    batch, slots = starts.shape[:2]
    out = _solve_lanes(q, geometry, jnp.repeat(jnp.arange(batch), slots), starts.reshape(-1, 3), max_steps)
    return tuple(a.reshape((batch, slots) + a.shape[1:]) for a in out)


def _polish_few(q, geometry, starts, mask, max_steps):
    """:func:`_polish` of the slots where ``mask (B, S)``, gathered into batches of ``B // 4``
    (at least 16) lanes, as many as it takes; other slots come back not converged. Retries are
    few: a full-size solve would cost as much as the first polish."""
    batch, slots = mask.shape
    total = batch * slots
    cap = min(max(batch // 4, 16), total)
    flat_starts = starts.reshape(-1, 3)

    def chunk(state):
        remaining, out = state
        (idx,) = jnp.nonzero(remaining, size=cap, fill_value=total)
        lane = jnp.minimum(idx, total - 1)
        start = jnp.where((idx < total)[:, None], flat_starts[lane], jnp.nan)
        new = _solve_lanes(q, geometry, lane // slots, start, max_steps)
        out = tuple(o.at[idx].set(n, mode="drop") for o, n in zip(out, new))
        return remaining.at[idx].set(False, mode="drop"), out

    dtype = q.dtype
    out = (
        jnp.full((total, 6), jnp.nan, dtype),
        jnp.full((total, 3), jnp.nan, dtype),
        jnp.zeros(total, bool),
        jnp.full(total, jnp.nan, dtype),
        jnp.full(total, jnp.nan, dtype),
        jnp.zeros(total, jnp.int32),
    )
    _, out = jax.lax.while_loop(lambda s: jnp.any(s[0]), chunk, (mask.reshape(-1), out))
    return tuple(o.reshape((batch, slots) + o.shape[1:]) for o in out)


def _same(lam, ok, within=_SAME):
    """``(B, S, S)``: slots ``a`` and ``b`` hold valid solutions within ``within`` rad in every angle
    (``cos(lam_a - lam_b) >= 1 - within^2 / 2``, from each slot's cosines and sines)."""
    cl, sl = jnp.cos(lam), jnp.sin(lam)
    close = cl[:, :, None, :] * cl[:, None, :, :] + sl[:, :, None, :] * sl[:, None, :, :] >= 1.0 - 0.5 * within**2
    return jnp.all(close, -1) & ok[:, :, None] & ok[:, None, :]


def _copies(lam, ok):
    """``(B, S)``: the slot holds a solution an earlier slot holds too."""
    slots = lam.shape[1]
    return jnp.any(_same(lam, ok) & jnp.tril(jnp.ones((slots, slots), bool), -1)[None], -1)


@kept(static_argnames=("max_steps",))
def _all_flat(q, geometry, max_steps):
    """:func:`fds_all` on a flat batch: ``q (B, 3)``, geometry leaves ``(B, 3)`` or ``(3,)``."""
    batch, dtype = q.shape[0], q.dtype
    branch_factors = kin.branches(geometry)
    circles = _circles(branch_factors, kin.split(q, 3))
    c12, c23, c31 = (_biquadratic(circles[i], circles[j], _side2(branch_factors, i, j)) for i, j in ((0, 1), (1, 2), (2, 0)))
    c12, c23, c31 = (jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (batch,)), c) for c in (c12, c23, c31))
    coefs = _polynomial(c12, c23, c31, dtype).T
    re, im = (x.T for x in _aberth(jnp.real(coefs), jnp.imag(coefs)))
    ranked, real = _candidates(re, im, circles, branch_factors)
    # Slot 0: the working mode from fds's default start; slots 1..16: the roots.
    starts = jnp.concatenate(
        [fds_start_angles(q, geometry)[:, None, :], jnp.where(real[..., None], ranked[..., 0, :], jnp.nan)], 1
    )
    pose, lam, ok, resid, cond, steps = _polish(q, geometry, starts, max_steps)
    # A root whose candidate polished to a solution another root found, or a root of a cluster
    # that polished to nothing, may belong to a solution that shares lam_1 with another: polish
    # those from the next pair of angles (few slots: about 2 % on random leg lengths).
    cluster = _clustered(re, im)
    pad = lambda x: jnp.concatenate([jnp.zeros_like(x[:, :1]), x], 1)  # noqa: E731
    for r in range(1, _PASSES):
        retry = real & (_copies(lam[:, 1:], ok[:, 1:]) | (cluster & ~ok[:, 1:]))
        again = _polish_few(q, geometry, ranked[..., r, :], retry, max_steps)
        use = pad(retry & again[2])
        pose, lam, ok, resid, cond, steps = (
            jnp.where(use.reshape(use.shape + (1,) * (a.ndim - 2)), pad(b_), a)
            for a, b_ in zip((pose, lam, ok, resid, cond, steps), again)
        )
    keep = ok & ~_copies(lam, ok)  # slot 0 first: the working solution is never dropped for a copy
    # Near-double: another solution within _NEAR in every angle, or a nearly singular Jacobian.
    close = _same(lam, keep, _NEAR) & ~jnp.eye(lam.shape[1], dtype=bool)[None]
    near = keep & (jnp.any(close, -1) | (cond >= _NEAR_COND))
    # Order: kept solutions by z, highest first, then by lam_1, lam_2, lam_3, each to 1e-9
    # (symmetric designs have mirror modes of equal height and lam_1); then the rest.
    height = jnp.where(keep, jnp.round(-pose[..., 2] / _TIE), jnp.inf)
    angle = lambda i: jnp.round(lam[..., i] / _TIE)  # noqa: E731
    rank = jnp.lexsort((angle(2), angle(1), angle(0), height), axis=1)[:, :MODES]
    take = lambda x: jnp.take_along_axis(x, rank.reshape(rank.shape + (1,) * (x.ndim - 2)), 1)  # noqa: E731
    working = jnp.where(ok[:, 0], jnp.argmax(rank == 0, axis=1), -1).astype(jnp.int32)
    pose, lam, keep, resid, cond, steps, near = map(take, (pose, lam, keep, resid, cond, steps, near))
    nan = lambda x: jnp.where(keep.reshape(keep.shape + (1,) * (x.ndim - 2)), x, jnp.nan)  # noqa: E731
    return (
        nan(pose),
        nan(lam),
        keep,
        jnp.sum(keep, -1).astype(jnp.int32),
        nan(resid),
        nan(cond),
        jnp.where(keep, steps, 0),
        near,
        working,
    )


def fds_all(q: ArrayLike, geometry: Geometry, *, max_steps: int = _POLISH_STEPS) -> Assemblies:
    """Every real solution of the forward displacement problem (all assembly modes).

    Args:
      q: ``(..., 3)`` prismatic joint variables (m).
      geometry: a Geometry whose batch shape broadcasts against ``q``'s (ideal or extended).
      max_steps: LM steps allowed to polish each root.

    Returns an :class:`Assemblies` of batch shape ``broadcast(q.shape[:-1], geometry.batch_shape)``.
    """
    flat_q, flat_g, _, batch_shape, dtype = prepare("q", q, geometry, None)
    if flat_q.shape[0] == 0:
        z = lambda *s, t=dtype: jnp.zeros(batch_shape + s, t)  # noqa: E731
        return Assemblies(
            z(MODES, 6),
            z(MODES, 3),
            z(MODES, t=bool),
            z(t=jnp.int32),
            z(MODES),
            z(MODES),
            z(MODES, t=jnp.int32),
            z(MODES, t=bool),
            z(t=jnp.int32),
        )
    out = bucketed(lambda x, g: _all_flat(x, g, max_steps), flat_q.shape[0], flat_q, flat_g)
    return Assemblies(*as_batch(out, [batch_shape + x.shape[1:] for x in out]))


__all__ = ["Assemblies", "MODES", "fds_all"]
