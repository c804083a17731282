"""Keeping XLA's CPU backend from recomputing values that many outputs share, and a fast
cosine and sine.

XLA's CPU backend copies an elementwise producer, trigonometry and divisions included, into
every fusion that reads it, so a value read by many outputs (a cosine read by each entry of a
Jacobian) is recomputed for each of them, per element; an optimization barrier does not stop
this. The outputs of a conditional are stored, so :func:`stored` computes a value inside one.
Small arrays (where a conditional's overhead would dominate) and other backends get the plain
computation. XLA's CPU cosine and sine of float64 are not vectorised: :func:`cos_sin` is.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ._programs import jit

MIN_SIZE = 256  # elements of ``like`` below which nothing is stored


def _skip(like):
    return jnp.size(like) < MIN_SIZE or jax.default_backend() != "cpu"


def stored(like, fn, *args):
    """``fn(*args)``, computed once and stored; ``like`` is any array of the batch.

    ``fn`` is the branch a conditional always takes: its other branch gives zeros, and the
    predicate, a constant True behind an optimization barrier, hides the choice from the
    compiler, which therefore keeps the conditional (a constant predicate alone would be folded
    away, and the values recomputed in each consumer). The program holds ``fn`` once.
    """
    if _skip(like):
        return fn(*args)
    shapes = []

    def compute(*a):
        out = fn(*a)
        shapes.append(jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(jnp.shape(x), jnp.result_type(x)), out))
        return out

    def zeros(*a):  # (the shapes of fn's trace: the branches are traced in order, fn's first)
        return jax.tree_util.tree_map(lambda x: jnp.zeros(x.shape, x.dtype), shapes[0] if shapes else jax.eval_shape(fn, *a))

    return jax.lax.cond(jax.lax.optimization_barrier(jnp.bool_(True)), compute, zeros, *args)


def cos_sin(x):
    """``(cos x, sin x)``, stored; the derivative reuses them instead of recomputing.

    On the CPU in float64 both come from one vectorised polynomial evaluation (within 1 ulp,
    several times faster than XLA's separate cosine and sine) for ``|x| < POLY_LIMIT``, from
    ``jnp.cos`` and ``jnp.sin`` beyond: the rule is per element, so a problem's result does not
    depend on the batch it is solved in. Elsewhere, ``jnp.cos`` and ``jnp.sin``.
    """
    x = jnp.asarray(x)
    if jax.default_backend() != "cpu" or x.dtype != jnp.float64:
        return jnp.cos(x), jnp.sin(x)
    return _cos_sin(x)


def cos_sin_each(*xs):
    """``[(cos x, sin x) for x in xs]``, from one :func:`cos_sin` of the arrays of one shape
    stacked (the same values: the evaluation is per element), so that a program holds one
    evaluation for them instead of one per angle."""
    xs = [jnp.asarray(x) for x in xs]
    groups: dict = {}
    for i, x in enumerate(xs):
        groups.setdefault((x.shape, x.dtype), []).append(i)
    out: list = [None] * len(xs)
    for idx in groups.values():
        if len(idx) == 1:
            out[idx[0]] = cos_sin(xs[idx[0]])
            continue
        c, s = cos_sin(jnp.stack([xs[i] for i in idx]))
        for k, i in enumerate(idx):
            out[i] = (c[k], s[k])
    return out


@jax.custom_jvp
@jit  # one dispatch when called eagerly
def _cos_sin(x):
    c, s = _poly_cos_sin(x)
    # A conditional's outputs are stored (see :func:`stored`), and the patch rarely runs.
    return jax.lax.cond(jnp.any(_far(x)), _patch, _keep, x, c, s)


def _far(x):
    return ~(jnp.abs(x) < POLY_LIMIT)  # and NaN


def _patch(x, c, s):
    far = _far(x)
    return jnp.where(far, jnp.cos(x), c), jnp.where(far, jnp.sin(x), s)


def _keep(x, c, s):
    return c, s


@_cos_sin.defjvp
def _cos_sin_jvp(primals, tangents):
    c, s = _cos_sin(primals[0])
    return (c, s), (-s * tangents[0], c * tangents[0])


# Cody-Waite reduction by pi/2 in parts of 33 bits (k * part exact for |k| < 2^20; the fourth
# keeps the zeros of cosine and sine accurate) and the minimax kernels of fdlibm's __kernel_sin
# and __kernel_cos on [-pi/4, pi/4]. Measured within 1 ulp of numpy's on [-64, 64].
#: Below this |x| (rad) cos_sin uses the polynomial, beyond it jnp.cos and jnp.sin.
POLY_LIMIT = 64.0
_PIO2 = (1.57079632673412561417e00, 6.07710050630396597660e-11, 2.02226624871116645580e-21, 8.47842766036889956997e-32)
_SIN = (
    -1.66666666666666324348e-01,
    8.33333333332248946124e-03,
    -1.98412698298579493134e-04,
    2.75573137070700676789e-06,
    -2.50507602534068634195e-08,
    1.58969099521155010221e-10,
)
_COS = (
    4.16666666666666019037e-02,
    -1.38888888888741095749e-03,
    2.48015872894767294178e-05,
    -2.75573143513906633035e-07,
    2.08757232129817482790e-09,
    -1.13596475577881948265e-11,
)


def _poly_cos_sin(x):
    """``(cos x, sin x)`` for float64 ``|x| < POLY_LIMIT``, within 1 ulp, by range reduction."""
    k = jnp.round(x * (2.0 / jnp.pi))
    r = (((x - k * _PIO2[0]) - k * _PIO2[1]) - k * _PIO2[2]) - k * _PIO2[3]  # x - k pi/2, |r| <= pi/4
    z = r * r
    s = _SIN[1] + z * (_SIN[2] + z * (_SIN[3] + z * (_SIN[4] + z * _SIN[5])))
    s = r + (z * r) * (_SIN[0] + z * s)
    c = z * (_COS[0] + z * (_COS[1] + z * (_COS[2] + z * (_COS[3] + z * (_COS[4] + z * _COS[5])))))
    w = 1.0 - 0.5 * z
    c = w + (((1.0 - w) - 0.5 * z) + z * c)
    quadrant = k - 4.0 * jnp.floor(0.25 * k)  # 0, 1, 2, 3
    swap = (quadrant == 1.0) | (quadrant == 3.0)
    cos, sin = jnp.where(swap, s, c), jnp.where(swap, c, s)
    return jnp.where((quadrant == 1.0) | (quadrant == 2.0), -cos, cos), jnp.where(quadrant >= 2.0, -sin, sin)


def arctan2(y, x):
    """``arctan2(y, x)`` (rad), as :func:`cos_sin` does its pair: on the CPU in float64 from one
    vectorised polynomial evaluation (within 2 ulp of numpy's; XLA's CPU arctan2 is a scalar
    call per element) for finite input, from ``jnp.arctan2`` where an input is infinite or NaN;
    elsewhere ``jnp.arctan2``. The derivative is the exact ``(x dy - y dx) / (x^2 + y^2)``."""
    y, x = jnp.broadcast_arrays(jnp.asarray(y), jnp.asarray(x))
    if jax.default_backend() != "cpu" or x.dtype != jnp.float64:
        return jnp.arctan2(y, x)
    return _arctan2(y, x)


@jax.custom_jvp
@jit
def _arctan2(y, x):
    a = _poly_arctan2(y, x)
    return jax.lax.cond(jnp.any(~(jnp.isfinite(x) & jnp.isfinite(y))), _patch_arctan2, lambda y, x, a: a, y, x, a)


def _patch_arctan2(y, x, a):
    return jnp.where(jnp.isfinite(x) & jnp.isfinite(y), a, jnp.arctan2(y, x))


@_arctan2.defjvp
def _arctan2_jvp(primals, tangents):
    (y, x), (dy, dx) = primals, tangents
    r2 = x * x + y * y
    return _arctan2(y, x), (x * dy - y * dx) / jnp.where(r2 > 0, r2, 1.0)


# fdlibm's s_atan.c: arctan on [0, 1] reduced to |t| < 7/16 by arctan(t) = arctan(c) +
# arctan((t - c) / (1 + c t)) with c = 1/2 or 1 (the numerators exact by Sterbenz's lemma), and
# its minimax polynomial in t^2; the octant from |y| > |x| and the signs.
_ATAN = (
    3.33333333333329318027e-01,
    -1.99999999998764832476e-01,
    1.42857142725034663711e-01,
    -1.11111104054623557880e-01,
    9.09088713343650656196e-02,
    -7.69187620504482999495e-02,
    6.66107313738753120669e-02,
    -5.83357013379057348645e-02,
    4.97687799461593236017e-02,
    -3.65315727442169155270e-02,
    1.62858201153657823623e-02,
)
_ATAN_HI = (4.63647609000806093515e-01, 7.85398163397448278999e-01)  # arctan(1/2), arctan(1)
_ATAN_LO = (2.26987774529616870924e-17, 3.06161699786838301793e-17)
_PIO2_HI, _PIO2_LO = 1.57079632679489655800e00, 6.12323399573676603587e-17
_PI_HI, _PI_LO = 3.14159265358979311600e00, 1.22464679914735317720e-16


def _poly_arctan2(y, x):
    """``arctan2(y, x)`` for finite float64 input, within 2 ulp."""
    ax, ay = jnp.abs(x), jnp.abs(y)
    swap = ay > ax
    num, den = jnp.where(swap, ax, ay), jnp.where(swap, ay, ax)  # num / den in [0, 1]
    small, middle = 16.0 * num < 7.0 * den, 16.0 * num < 11.0 * den
    t = jnp.where(small, num, jnp.where(middle, 2.0 * num - den, num - den)) / jnp.where(
        small, den, jnp.where(middle, 2.0 * den + num, num + den)
    )
    z = t * t
    w = z * z
    s1 = z * (_ATAN[0] + w * (_ATAN[2] + w * (_ATAN[4] + w * (_ATAN[6] + w * (_ATAN[8] + w * _ATAN[10])))))
    s2 = w * (_ATAN[1] + w * (_ATAN[3] + w * (_ATAN[5] + w * (_ATAN[7] + w * _ATAN[9]))))
    tail = t * (s1 + s2)
    hi = jnp.where(middle, _ATAN_HI[0], _ATAN_HI[1])
    lo = jnp.where(middle, _ATAN_LO[0], _ATAN_LO[1])
    a = jnp.where(small, t - tail, hi - ((tail - lo) - t))  # arctan(num / den), in [0, pi/4]
    a = jnp.where(den > 0, a, 0.0)  # x = y = 0 (subnormal input counts as zero, as XLA flushes it)
    a = jnp.where(swap, (_PIO2_HI - a) + _PIO2_LO, a)
    a = jnp.where(jnp.signbit(x), (_PI_HI - a) + _PI_LO, a)
    return jnp.where(jnp.signbit(y), -a, a)
