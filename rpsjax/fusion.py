"""Keeping XLA's CPU backend from recomputing values that many outputs share.

XLA's CPU backend copies an elementwise producer, trigonometry and divisions included, into
every fusion that reads it, so a value read by many outputs (a cosine read by each entry of a
Jacobian) is recomputed for each of them, per element; an optimization barrier does not stop
this. The outputs of a conditional are stored, so :func:`stored` computes a value inside one.
Small arrays (where a conditional's overhead would dominate) and other backends get the plain
computation.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

MIN_SIZE = 256  # elements of ``like`` below which nothing is stored


def _skip(like):
    return jnp.size(like) < MIN_SIZE or jax.default_backend() != "cpu"


def stored(like, fn, *args):
    """``fn(*args)``, computed once and stored; ``like`` is any array of the batch.

    Both branches of the conditional are ``fn``; the data-dependent predicate only hides the
    choice from the compiler. Under ``vmap`` with a batched predicate the conditional becomes
    a select of two equal values: still correct, merely not stored.
    """
    if _skip(like):
        return fn(*args)
    pred = jnp.isnan(jnp.ravel(like)[:1]).any()
    return jax.lax.cond(pred, fn, fn, *args)


def cos_sin(x):
    """``(cos x, sin x)``, stored; the derivative reuses them instead of recomputing."""
    if _skip(x):
        return jnp.cos(x), jnp.sin(x)
    return _cos_sin(x)


@jax.custom_jvp
def _cos_sin(x):
    return stored(x, lambda x: (jnp.cos(x), jnp.sin(x)), x)


@_cos_sin.defjvp
def _cos_sin_jvp(primals, tangents):
    c, s = _cos_sin(primals[0])
    return (c, s), (-s * tangents[0], c * tangents[0])
