"""Component-wise 3-vector algebra: vectors are 3-tuples and matrices 3-tuples of rows of arrays
(or floats) over a batch, so that every operation is one contiguous elementwise loop over it."""

from __future__ import annotations

import jax.numpy as jnp


def mv(m, v):
    """``m v`` for a matrix given by rows."""
    return tuple(m[i][0] * v[0] + m[i][1] * v[1] + m[i][2] * v[2] for i in range(3))


def mtv(m, v):
    """``m^T v`` for a matrix given by rows."""
    return tuple(m[0][j] * v[0] + m[1][j] * v[1] + m[2][j] * v[2] for j in range(3))


def mm(a, b):
    """``a b`` for matrices given by rows."""
    return tuple(tuple(sum(a[i][k] * b[k][j] for k in range(3)) for j in range(3)) for i in range(3))


def transpose(a):
    return tuple(tuple(a[j][i] for j in range(3)) for i in range(3))


def sub(u, v):
    return tuple(x - y for x, y in zip(u, v))


def add(u, v):
    return tuple(x + y for x, y in zip(u, v))


def scale(s, v):
    """``s v`` for a scalar (or batch of scalars) ``s``."""
    return tuple(s * x for x in v)


def dot(u, v):
    return u[0] * v[0] + u[1] * v[1] + u[2] * v[2]


def cross(u, v):
    return (u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0])


def norm(u):
    return jnp.sqrt(u[0] * u[0] + u[1] * u[1] + u[2] * u[2])


def unit(u):
    n = norm(u)
    return tuple(x / n for x in u)


def inverse3(a):
    """Inverse and determinant of a 3x3 matrix given by rows, by cofactors."""
    c = [
        [
            a[(i + 1) % 3][(j + 1) % 3] * a[(i + 2) % 3][(j + 2) % 3] - a[(i + 1) % 3][(j + 2) % 3] * a[(i + 2) % 3][(j + 1) % 3]
            for j in range(3)
        ]
        for i in range(3)
    ]
    det = a[0][0] * c[0][0] + a[0][1] * c[0][1] + a[0][2] * c[0][2]
    return [[c[j][i] / det for j in range(3)] for i in range(3)], det
