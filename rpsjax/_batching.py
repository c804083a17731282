"""Batch execution shared by every solve: inputs checked and flattened in NumPy, batches cut into
chunks of a few compiled sizes (padded, aligned), results put back in the batch's shape.

Between the callers' arrays of any batch shape and the jitted programs of fixed sizes: a new
batch size compiles nothing (:data:`BUCKETS`), concrete inputs reach the device in one transfer,
and traced inputs pass through untouched (the caller's program is compiled for its shape).
"""

from __future__ import annotations

import bisect
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from ._geometry import FIELDS, Geometry
from ._programs import jit


def flatten(v, batch_shape, size):
    """``v (..., k)`` broadcast to ``batch_shape + (k,)`` and flattened to ``(size, k)``: a
    contiguous NumPy array for concrete input (a jnp broadcast, even a jnp.asarray, of each new
    shape compiles a small program; the jitted solve takes NumPy arguments in one transfer);
    flat JAX arrays and traced values stay as they are."""
    if isinstance(v, jax.core.Tracer):
        return jnp.broadcast_to(v, batch_shape + v.shape[-1:]).reshape(size, v.shape[-1])
    if isinstance(v, jax.Array) and v.shape == (size, v.shape[-1]) and batch_shape == (size,):
        return v  # already flat on the device: no copy
    if isinstance(v, np.ndarray) and v.shape[:-1] == batch_shape:
        return np.ascontiguousarray(v).reshape(size, v.shape[-1])  # (a view when it is contiguous)
    return np.ascontiguousarray(np.broadcast_to(np.asarray(v), batch_shape + v.shape[-1:]).reshape(size, v.shape[-1]))


def device_array(a):
    """A NumPy result as a JAX array (``jax.device_put``: no compile); traced values pass through."""
    return a if isinstance(a, jax.core.Tracer) else jax.device_put(np.asarray(a, order="C"))


def as_batch(arrays, shapes):
    """Flat results (JAX or NumPy arrays) as JAX arrays of ``shapes``: a JAX array of its shape
    (or a traced one) as it is, the others reshaped in NumPy (an eager reshape of each new
    shape would compile) and put on the device in one call."""
    out, put = list(arrays), {}
    for i, (a, shape) in enumerate(zip(arrays, shapes)):
        if isinstance(a, jax.core.Tracer):
            out[i] = a.reshape(shape)
        elif not (isinstance(a, jax.Array) and a.shape == shape):
            put[i] = np.asarray(a, order="C").reshape(shape)
    for i, a in zip(put, jax.device_put(list(put.values()))):
        out[i] = a
    return tuple(out)


def prepare(name, x, geometry, start, start_name="start"):
    """Validate and broadcast inputs (``x (..., 3)``, a Geometry, a start pose ``(..., 6)`` or
    None); returns flat arrays and the batch shape."""
    if not isinstance(geometry, Geometry):
        raise ValueError(f"geometry must be an rpsjax.Geometry, got {type(geometry).__name__}")
    given = type(x).__name__
    try:  # concrete input stays in NumPy until it is flattened (see flatten)
        x = x if isinstance(x, jax.core.Tracer) else np.asarray(x)
        if x.dtype.kind not in "biufc":
            raise TypeError
        x = x.astype(jax.dtypes.canonicalize_dtype(x.dtype), copy=False)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a real array of shape (..., 3), got {given}") from None
    kind = np.dtype(x.dtype).kind  # (the dtype checks of NumPy: jnp.issubdtype costs microseconds each)
    if kind in "cb":
        raise ValueError(f"{name} must be a real array of shape (..., 3), got dtype {x.dtype}")
    if kind != "f":
        x = x.astype(jnp.result_type(float))
    if x.ndim < 1 or x.shape[-1] != 3:
        raise ValueError(f"{name} must have shape (..., 3), got {x.shape}")
    dtype = x.dtype
    leaves, shapes = {}, [x.shape[:-1]]
    for f in FIELDS:  # checked in NumPy (a jnp.asarray of each leaf costs a dispatch per call)
        v = getattr(geometry, f)
        v = v if isinstance(v, jax.Array) else np.asarray(v)
        shape = v.shape
        if not shape or shape[-1] != 3:
            raise ValueError(f"geometry.{f} must have shape (..., 3), got {shape}")
        leaves[f] = v if v.dtype == dtype else v.astype(dtype)
        if len(shape) > 1:
            shapes.append(shape[:-1])
    try:
        batch_shape = shapes[0] if len(shapes) == 1 else np.broadcast_shapes(*shapes)
    except ValueError:
        detail = ", ".join(f"geometry.{f}: {v.shape}" for f, v in leaves.items())
        raise ValueError(f"batch shapes do not broadcast: {name}: {x.shape}, {detail}") from None
    size = math.prod(batch_shape)
    flat_x = flatten(x, batch_shape, size)
    flat_g = Geometry(**{f: (v if len(v.shape) == 1 else flatten(v, batch_shape, size)) for f, v in leaves.items()})
    flat_start = None
    if start is not None:
        start = jnp.asarray(start, dtype)
        if start.ndim < 1 or start.shape[-1] != 6:
            raise ValueError(f"{start_name} must be a pose of shape (..., 6) or a Solution, got {start.shape}")
        try:
            flat_start = flatten(start, batch_shape, size)
        except ValueError:
            raise ValueError(f"{start_name} shape {start.shape} does not broadcast to the batch shape {batch_shape}") from None
    return flat_x, flat_g, flat_start, batch_shape, dtype


#: Batch sizes are served by compiled programs of the sizes in BUCKETS (17 per problem kind): a
#: batch is split into chunks of those sizes, the last padded up by at most a quarter or
#: BUCKET_MIN problems (see :func:`chunks`). The powers of two up to 256; then one size per
#: octave to 4,160 and four per octave (1, 1.25, 1.5, 1.75 times a power of two) to 32,832, so
#: that every batch up to 32,832 is one chunk (each chunk has a fixed cost, and a small chunk
#: solves at a lower rate; above about 33,000 problems a chunk with an error set per problem
#: solves at a lower rate again, its arrays outgrowing the caches). From 512 up a size is 64
#: problems over those: at a power of two the solver's many arrays of one batch start at the
#: same offset within a page and their accesses compete for the same cache sets
#: (``benchmarks/bench_buckets.py`` measures both).
BUCKET_MIN = 32
BUCKETS = (
    (32, 64, 128, 256)
    + tuple((1 << k) + 64 for k in range(9, 13))
    + tuple(((1 << k) * (4 + j) >> 2) + 64 for k in (13, 14) for j in range(4))
    + ((1 << 15) + 64,)
)
BUCKET_MAX = BUCKETS[-1]


def bucket_size(n: int) -> int:
    """The compiled batch size that serves ``n`` problems in one chunk: the smallest of BUCKETS
    that holds them (beyond them, the next power of two and 64)."""
    i = bisect.bisect_left(BUCKETS, n)
    return BUCKETS[i] if i < len(BUCKETS) else (1 << (n - 65).bit_length()) + 64


def chunks(n: int, largest: int | None = None) -> list:
    """``(start, problems, compiled size)`` of each chunk of a batch of ``n``: while the rest would
    need more than a quarter of padding and more than BUCKET_MIN padded problems (or a size over
    ``largest``, default BUCKET_MAX), the largest of BUCKETS that fits in it (and in ``largest``)
    is solved exactly; the rest is padded to :func:`bucket_size`. (A chunk of BUCKET_MIN problems
    costs more than padding by as many.)"""
    largest = BUCKET_MAX if largest is None else largest
    out, lo = [], 0
    while lo < n:
        rest = n - lo
        size = bucket_size(rest)
        if size <= largest and (size - rest <= BUCKET_MIN or 4 * size <= 5 * rest):
            out.append((lo, rest, size))
            break
        m = BUCKETS[bisect.bisect_right(BUCKETS, min(rest, largest)) - 1]
        out.append((lo, m, m))
        lo += m
    return out


def two_sizes(n: int, small: int, large: int) -> list:
    """``(start, problems, compiled size)`` of each chunk of a batch of ``n`` (as :func:`chunks`)
    for a program compiled in two sizes only: ``small`` for a batch that fits in it, else chunks
    of ``large``, the last padded up to ``small`` or ``large``. For programs that are slow to
    compile and whose callers pass many batch shapes (the calibration Jacobians)."""
    if n <= small:
        return [(0, n, small)]
    out = [(lo, min(large, n - lo)) for lo in range(0, n, large)]
    return [(lo, m, small if m <= small else large) for lo, m in out]


def _aligned_empty(shape, dtype) -> np.ndarray:
    """``np.empty`` on a 64-byte boundary: ``jax.device_put`` of such an array on the CPU uses its
    memory instead of copying it."""
    dtype = np.dtype(dtype)
    size = math.prod(shape) * dtype.itemsize
    raw = np.empty(size + 64, np.uint8)
    start = -raw.ctypes.data % 64
    return raw[start : start + size].view(dtype).reshape(shape)


def _cut(args, lo, m, size):
    """Problems ``lo .. lo + m`` of the batch leaves of ``args`` (two or more axes), padded to
    ``size`` with copies of the first; cut and padded in NumPy (a jnp slice of each new size
    would compile) into aligned buffers, which the solve then reads without a second copy."""

    def piece(x):
        if x is None or len(x.shape) < 2:
            return x
        if size == m == len(x):
            return x
        x, out = np.asarray(x), _aligned_empty((size,) + x.shape[1:], x.dtype)
        out[:m] = x[lo : lo + m]
        out[m:] = x[lo]
        return out

    return jax.tree_util.tree_map(piece, args, is_leaf=lambda x: x is None)


@functools.partial(jit, static_argnames=("n", "shapes"))
def _rows(arrays, n, shapes):
    """The first ``n`` rows of each array, reshaped to ``shapes``: a small program per batch shape."""
    return tuple(a[:n].reshape(shape) for a, shape in zip(arrays, shapes))


def run_batched(fn, n: int, args: tuple, shapes, largest: int | None = None, plan: list | None = None) -> tuple:
    """:func:`bucketed` then :func:`as_batch`: ``fn(*args)`` on a flat batch of ``n`` problems, its
    results as JAX arrays of ``shapes``. A batch that is one padded chunk (every batch up to
    BUCKET_MAX) has its results cut and shaped on the device by :func:`_rows`, a small program
    compiled once per batch shape: putting the host's views of them back on the device costs
    more (``benchmarks/ab.py`` measures the public call). (One problem alone: see
    :func:`one_problem`.) ``plan``: the chunks, if not :func:`chunks`'s."""
    shapes = tuple(tuple(s) for s in shapes)
    traced = any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(args))
    plan = chunks(n, largest) if plan is None else plan
    if not traced and len(plan) == 1 and plan[0][2] != n:
        return _rows(tuple(fn(*_cut(args, 0, n, plan[0][2]))), n, shapes)
    return as_batch(bucketed(fn, n, *args, largest=largest, plan=plan), shapes)


def one_problem(args, batch_shape):
    """The flat arguments of a batch of one problem for a program that solves it alone (as a
    controller asks, one at a time): the batch axis dropped; None where the batch is not one
    concrete problem. The program's results have no batch axis; :func:`reshaped` gives them
    the batch shape."""
    if math.prod(batch_shape) != 1:
        return None

    def drop(x):
        if isinstance(x, Geometry):
            return Geometry(**{f: drop(getattr(x, f)) for f in FIELDS})
        if isinstance(x, jax.core.Tracer):
            raise TypeError
        return x if x is None or x.ndim < 2 else np.asarray(x)[0]

    try:
        return tuple(drop(x) for x in args)
    except TypeError:  # traced: the caller's program is compiled for its shape anyway
        return None


def reshaped(arrays, batch_shape):
    """One problem's results (no batch axis, concrete: :func:`one_problem` takes no traced input)
    with the batch shape of the call (``()`` as they are), reshaped in one small program (an
    eager reshape of each would be a dispatch each)."""
    if batch_shape == ():
        return tuple(arrays)
    return _reshape_all(tuple(arrays), tuple(tuple(batch_shape) + a.shape for a in arrays))


@functools.partial(jit, static_argnames=("shapes",))
def _reshape_all(arrays, shapes):
    return tuple(a.reshape(shape) for a, shape in zip(arrays, shapes))


def bucketed(fn, n: int, *args, largest: int | None = None, plan: list | None = None):
    """``fn(*args)`` on a flat batch of ``n`` problems, run in compiled sizes of :func:`bucket_size`
    up to ``largest`` (default BUCKET_MAX).

    Leaves of ``args`` with two or more dimensions have the batch as their leading axis (a
    geometry's shared ``(3,)`` leaves and None pass unchanged); the :func:`chunks` are solved in
    turn, the last padded with copies of its first problem, whose results are dropped.
    Every leaf ``fn`` returns has the batch as its leading axis. A batch that is one exact chunk
    returns ``fn``'s results as they are; otherwise the results are NumPy arrays (reshaping
    them then compiles nothing), each chunk's copied in as the next one runs, so that its
    buffers are freed and reused (:func:`as_batch` takes either). Traced inputs are not cut.
    ``plan``: the chunks, if not :func:`chunks`'s (e.g. :func:`two_sizes`).
    """
    if any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(args)):
        return fn(*args)  # inside a trace the caller's program is compiled for its shape anyway
    plan = chunks(n, largest) if plan is None else plan

    def launch(lo, m, size):
        return fn(*_cut(args, lo, m, size))

    if plan == [(0, n, n)]:  # one exact chunk: its results as they are
        return launch(*plan[0])
    if len(plan) == 1:
        return jax.tree_util.tree_map(lambda y: np.asarray(y)[:n], launch(*plan[0]))
    result, pending = None, launch(*plan[0])
    for i, (lo, m, _) in enumerate(plan):
        out, pending = pending, (launch(*plan[i + 1]) if i + 1 < len(plan) else None)
        if result is None:
            result = jax.tree_util.tree_map(lambda y: _aligned_empty((n,) + y.shape[1:], y.dtype), out)
        for r, y in zip(jax.tree_util.tree_leaves(result), jax.tree_util.tree_leaves(out)):
            r[lo : lo + m] = np.asarray(y)[:m]
        del out, y  # the chunk's buffers, free for the next
    return result
