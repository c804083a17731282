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

import contextlib

import jax
import jax.numpy as jnp

MIN_SIZE = 256  # elements of ``like`` below which nothing is stored


def _skip(like):
    return jnp.size(like) < MIN_SIZE or jax.default_backend() != "cpu"


def stored(like, fn, *args):
    """``fn(*args)``, computed once and stored; ``like`` is any array of the batch.

    Both branches of the conditional are ``fn``; the data-dependent predicate only hides the
    choice from the compiler. The program holds ``fn`` twice, which costs a little compile time
    (a branch of zeros behind a constant predicate holds it once, but the batched solve ran
    slower with it). Under ``vmap`` with a batched predicate the conditional becomes a select
    of two equal values: still correct, merely not stored.
    """
    if _skip(like):
        return fn(*args)
    pred = jnp.isnan(jnp.ravel(like)[:1]).any()
    return jax.lax.cond(pred, fn, fn, *args)


def cos_sin(x):
    """``(cos x, sin x)``, stored; the derivative reuses them instead of recomputing.

    On the CPU in float64 both come from one vectorised polynomial evaluation (within 1 ulp,
    about 6x faster than XLA's separate cosine and sine) for ``|x| < POLY_LIMIT``, from
    ``jnp.cos`` and ``jnp.sin`` beyond: the rule is per element, so a problem's result does not
    depend on the batch it is solved in. Elsewhere, ``jnp.cos`` and ``jnp.sin``.
    """
    x = jnp.asarray(x)
    if _PLAIN[0] or jax.default_backend() != "cpu" or x.dtype != jnp.float64:
        return jnp.cos(x), jnp.sin(x)
    return _cos_sin(x)


_PLAIN = [False]


@contextlib.contextmanager
def plain_cos_sin():
    """Within this context, functions traced use ``jnp.cos`` and ``jnp.sin``.

    For reference solvers that should run the loop equations as written without rpsjax (the
    benchmarks' peers): the polynomial helps a batched loop, but under ``vmap`` its conditional
    becomes a select of both branches, and alone it adds a conditional to every call.
    """
    old, _PLAIN[0] = _PLAIN[0], True
    try:
        yield
    finally:
        _PLAIN[0] = old


@jax.custom_jvp
@jax.jit  # one dispatch when called eagerly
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
_PIO2 = (1.57079632673412561417e+00, 6.07710050630396597660e-11, 2.02226624871116645580e-21,
         8.47842766036889956997e-32)
_SIN = (-1.66666666666666324348e-01, 8.33333333332248946124e-03, -1.98412698298579493134e-04,
        2.75573137070700676789e-06, -2.50507602534068634195e-08, 1.58969099521155010221e-10)
_COS = (4.16666666666666019037e-02, -1.38888888888741095749e-03, 2.48015872894767294178e-05,
        -2.75573143513906633035e-07, 2.08757232129817482790e-09, -1.13596475577881948265e-11)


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
