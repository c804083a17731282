"""Monte Carlo tolerance studies: sampled error sets, streamed in chunks, sharded over devices.

Sample ``i`` is one manufactured manipulator: its 22 parameter errors are drawn from
random words that depend on ``i`` and ``PRNGKey(seed)`` alone (a Threefry hash of ``i``
expanded by SplitMix64, :func:`sample_words`; normal with ``sigma`` or uniform within
``+-bound``, per the tolerance spec, :func:`sample_errors`), so the samples do not depend on
the chunk size or the device count. Each sample is solved at every configuration; its errors
are the pose and spherical-joint centres minus those of the geometry as given (the nominal).

A run goes chunk by chunk. A chunk's samples are split over the devices of a
:class:`jax.sharding.Mesh` (``shard_map``: each device runs the batched LM on its own share) and
each device returns small per-configuration statistics: counts, means and centred second
moments, maxima and log-binned histograms of error magnitudes (for percentiles). The host
combines them in a fixed order (Chan's formula for the moments), so memory does not grow with
the sample count, and it checkpoints the running totals atomically: a resumed run gives
exactly the numbers of an uninterrupted one.
"""

from __future__ import annotations

import csv
import functools
import io
import math
import os
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.extend.random import threefry_2x32
from jax.scipy.special import ndtri
from jax.sharding import Mesh, PartitionSpec
from jax.typing import ArrayLike

from . import _kinematics as kin
from . import _solve as solve
from . import _tolerance as tol
from ._files import json_text, save_npz, write_text
from ._geometry import Geometry, add_errors
from ._lm import Status
from ._programs import jit
from ._runs import RESULTS_FILE, ChunkedRun, RunSettings, chunk_size, gather_function, run_settings, version

#: The 15 signed error components whose mean and covariance are accumulated.
COMPONENTS = ("x", "y", "z", "psi", "theta", "phi") + tuple(f"A{i}{c}" for i in (1, 2, 3) for c in "xyz")
#: The 8 error magnitudes with percentiles and maxima: ``|d x|`` ... ``|d phi|``, the platform
#: centre's displacement ``|d (x, y, z)|`` and the joint metric ``sum_i |d A_i|`` (m or rad).
QUANTITIES = ("x", "y", "z", "psi", "theta", "phi", "position", "joints")
PERCENTILES = (50.0, 90.0, 95.0, 99.0)
#: Histogram of magnitudes: 100 bins per decade from 1e-16 (everything smaller in the first
#: bin) to 10 (everything larger in the last); a percentile is exact to half a bin, +-1.2 %.
BINS_PER_DECADE = 100
LOG_LO, LOG_HI = -16, 1
NBINS = (LOG_HI - LOG_LO) * BINS_PER_DECADE
N_STATUS = len(Status)


def bin_edges() -> np.ndarray:
    """``(NBINS + 1,)`` histogram bin edges (m or rad)."""
    return 10.0 ** (LOG_LO + np.arange(NBINS + 1) / BINS_PER_DECADE)


def sample_words(key, index, words: int):
    """``(n, words)`` random 32-bit words of samples ``index (n,)``, each sample's depending only
    on its index (not on the chunk or device that draws it).

    Sample ``i``'s 64-bit seed is the Threefry-2x32 hash, under ``key``, of the counter pair
    ``(i, 0)`` (high word first); its words are the outputs of SplitMix64 (Steele et al.,
    OOPSLA 2014) from that seed, high word then low word of each: ``z_j = seed + j * gamma``
    (``j = 1, 2, ...``, ``gamma = 0x9E3779B97F4A7C15``), mixed by SplitMix64's finaliser. One
    Threefry hash per sample (instead of one per pair of words) and a few 64-bit multiplies per
    pair of words.
    """
    if not jax.config.read("jax_enable_x64"):
        raise ValueError("sample_words needs JAX's 64-bit types (jax_enable_x64, which importing rpsjax turns on)")
    n, pairs = index.shape[0], -(-words // 2)
    i = index.astype(jnp.uint32)
    h = threefry_2x32(jax.random.key_data(key), jnp.concatenate([i, jnp.zeros_like(i)]))
    seed = (h[:n].astype(jnp.uint64) << 32) | h[n:].astype(jnp.uint64)
    z = seed[:, None] + jnp.arange(1, pairs + 1, dtype=jnp.uint64) * jnp.uint64(SPLITMIX_GAMMA)
    z = (z ^ (z >> 30)) * jnp.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> 27)) * jnp.uint64(0x94D049BB133111EB)
    z = z ^ (z >> 31)
    return jnp.stack([(z >> 32).astype(jnp.uint32), z.astype(jnp.uint32)], -1).reshape(n, 2 * pairs)[:, :words]


#: SplitMix64's increment, the odd integer nearest 2**64 / golden ratio.
SPLITMIX_GAMMA = 0x9E3779B97F4A7C15


def sample_errors(key, index, bound, sigma, normal=None):
    """Parameter errors ``(n, 22)`` of samples ``index`` ``(n,)`` (:func:`sample_words`).

    One uniform draw ``u = (k + 1/2) / 2**32`` per parameter (``k`` 32 random bits: ``u`` in
    (0, 1), resolution 2.3e-10): ``bound (2u - 1)`` for a uniform tolerance, ``sigma ndtri(u)``
    (the inverse normal CDF, so normal draws stop at 6.3 sigma) for a normal one. ``normal``:
    the indices of the parameters with ``sigma > 0``, if known (a static tuple): the inverse
    CDF, the costliest part, is then evaluated for those only; the values are the same.
    """
    u = (sample_words(key, index, bound.shape[-1]).astype(bound.dtype) + 0.5) * 2.0**-32
    if normal is None:
        return sigma * ndtri(u) + bound * (2.0 * u - 1.0)
    uniform = bound * (2.0 * u - 1.0)
    if not normal:
        return uniform
    cols = np.asarray(normal)
    return uniform.at[:, cols].set(sigma[cols] * ndtri(u[:, cols]) + uniform[:, cols])


# ---------------------------------------------------------------------------- one chunk


def _errors(kind, index, key, bound, sigma, x, geometry, reference, max_steps, normal=None):
    """Per-sample errors place-major ``(C, 15, n)``, status ``(C, n)`` and the error sets ``(n, 22)``."""
    n, c = index.shape[0], x.shape[0]
    delta = sample_errors(key, index, bound, sigma, normal)
    g = add_errors(geometry, delta)  # leaves (n, 3)
    g = jax.tree_util.tree_map(lambda a: jnp.tile(a, (c, 1)), g)  # place-major (c * n, 3)
    pj, status = solve.solve_batch_joints(solve.problem(kind), jnp.repeat(x, n, axis=0), g, max_steps)
    # A barrier keeps XLA from fusing what follows into the solver's loop (several times slower).
    pj, status = jax.lax.optimization_barrier((pj, status))
    e = jnp.swapaxes(pj.reshape(15, c, n), 0, 1) - reference[:, :, None]
    return e, status.reshape(c, n), delta


def _counted(status, valid, usable):
    """Which samples count, ``(C, n)``: valid ``(n,)``, converged, at a usable configuration ``(C,)``."""
    return valid & (status == Status.CONVERGED) & usable[:, None]


def magnitudes(e, axis=-1):
    """The :data:`QUANTITIES` of errors, their 15 components along ``axis`` (-> 8 there): the six
    components' absolute values, the norm of the first three, the sum of the norms of the three
    joints' (each 3). Component by component: one elementwise loop whichever the axis."""
    x = [jax.lax.index_in_dim(e, k, axis, keepdims=False) for k in range(15)]

    def norm(k):  # as kin.safe_norm of components k, k + 1, k + 2
        sq = x[k] * x[k] + x[k + 1] * x[k + 1] + x[k + 2] * x[k + 2]
        return jnp.where(sq > 0, jnp.sqrt(jnp.where(sq > 0, sq, 1.0)), 0.0)

    return jnp.stack([jnp.abs(v) for v in x[:6]] + [norm(0), norm(6) + norm(9) + norm(12)], axis)


def moment_stats(e, mags, w, status, valid) -> dict:
    """Statistics of ``n`` samples at ``C`` places, each entry with a leading axis of 1.

    ``e (n, C, K)`` signed errors and ``mags (n, C, Q)`` magnitudes, counted where ``w (n, C)``;
    ``status (n, C)`` codes counted where ``valid (n,)``. Returns ``count (C,)``, ``mean (C, K)``,
    centred second moments ``m2 (C, K, K)``, ``max (C, Q)``, log-binned ``hist (C, Q, NBINS)``
    and ``status (C, N_STATUS)``, to fold with :func:`combine`. :func:`place_stats` of the
    arrays place-major.
    """
    d, shift = centred(jnp.moveaxis(e, 0, -1), w.T)
    return place_stats(d, shift, jnp.moveaxis(mags, 0, -1), w.T, status.T, valid)


def centred(e, w):
    """``(d, s)``: errors ``e (C, K, n)`` less a shift ``s (C, K)`` (each place's first sample
    where it counts, else 0), and zero where ``w (C, n)`` is False."""
    shift = jnp.where(w[:, :1], e[..., 0], 0.0)
    return jnp.where(w[:, None, :], e - shift[..., None], 0.0), shift


def place_stats(d, shift, mags, w, status, valid, bins=None) -> dict:
    """:func:`moment_stats` of place-major arrays, the samples last: ``d, shift = centred(e, w)``
    of errors ``e (C, K, n)``; ``mags (C, Q, n)``, ``w (C, n)``, ``status (C, n)``, ``valid (n,)``;
    ``bins``: ``log_bins(mags)`` if computed already.

    The moments are sums about the shift, one pass over ``d``: ``mean = s + S1 / count``,
    ``m2 = S2 - S1 S1^T / count`` with ``S1`` and ``S2`` the sums of ``d`` and ``d d^T``. Their
    rounding grows with ``|mean - s|^2 / variance``, of order 1 with a sample as the shift.
    """
    c, q = d.shape[0], mags.shape[1]
    count = jnp.sum(w, -1)
    n = jnp.maximum(count, 1).astype(d.dtype)[:, None]
    s1 = jnp.sum(d, -1)
    m2 = jnp.einsum("cin,cjn->cij", d, d) - s1[:, :, None] * (s1 / n)[:, None, :]
    mags = jnp.where(w[:, None, :], mags, 0.0)
    top = jnp.max(mags, -1)
    bins = log_bins(mags) if bins is None else bins
    hist = _counts(bins.reshape(c * q, -1), jnp.broadcast_to(w[:, None, :], bins.shape).reshape(c * q, -1), NBINS)
    codes = jnp.clip(status, 0, N_STATUS - 1)
    status_counts = _counts(codes, jnp.broadcast_to(valid, codes.shape), N_STATUS)
    out = dict(
        count=count.astype(jnp.int32), mean=shift + s1 / n, m2=m2, max=top, hist=hist.reshape(c, q, NBINS), status=status_counts
    )
    return {k: v[None] for k, v in out.items()}


def log_bins(m):
    """The histogram bin of each magnitude ``m`` (int32, in ``[0, NBINS)``): ``floor((log10 m -
    LOG_LO) * BINS_PER_DECADE)``, clipped. The logarithm is ``frexp`` and a series of atanh
    (``ln f = 2 atanh((f - 1) / (f + 1))`` for ``f`` in ``[1/sqrt 2, sqrt 2)``, to 1e-13): about
    twice as fast on the CPU as ``jnp.log10``; a magnitude within 1e-12 of a bin edge may fall
    on either side of it."""
    f, k = jnp.frexp(jnp.clip(m, 10.0**LOG_LO, 10.0**LOG_HI))  # m = f 2**k, f in [1/2, 1)
    low = f < math.sqrt(0.5)
    f, k = jnp.where(low, 2.0 * f, f), jnp.where(low, k - 1, k)
    s = (f - 1.0) / (f + 1.0)
    s2 = s * s
    series = functools.reduce(lambda acc, c: acc * s2 + c, [1.0 / (2 * j + 1) for j in range(7, -1, -1)])
    log10 = (k.astype(m.dtype) * math.log(2.0) + 2.0 * s * series) / math.log(10.0)
    return jnp.clip(jnp.floor((log10 - LOG_LO) * BINS_PER_DECADE), 0, NBINS - 1).astype(jnp.int32)


def _counts(bins, weight, nbins):
    """Counts of ``bins (P, n)`` (in ``[0, nbins)``) where ``weight``, one histogram per row:
    ``(P, nbins)`` int32. One scatter-add on flat indices (about twice as fast on the CPU as one
    indexed by a tuple of arrays)."""
    places = bins.shape[0]
    flat = (jnp.arange(places, dtype=jnp.int32)[:, None] * nbins + bins).ravel()
    return jnp.zeros(places * nbins, jnp.int32).at[flat].add(weight.astype(jnp.int32).ravel()).reshape(places, nbins)


@functools.cache
def _chunk_fn(kind, chunk, max_steps, keep, devices, normal):
    """The chunk: global sample indices split over a 1-D mesh of ``devices``.

    Two jitted steps, errors then statistics, dispatched back to back: compiled as one
    program, XLA's CPU backend schedules the statistics several times slower.
    """
    mesh = Mesh(np.array(devices), ("samples",))
    shard, rep = PartitionSpec("samples"), PartitionSpec()
    last, last2 = PartitionSpec(None, None, "samples"), PartitionSpec(None, "samples")  # place-major e, status

    def errors(index, key, bound, sigma, x, geometry, reference):
        # The magnitudes and their bins in the solve's last pass, beside the errors (there they
        # cost next to nothing; in the statistics' program, a pass each).
        e, status, delta = _errors(kind, index, key, bound, sigma, x, geometry, reference, max_steps, normal)
        mags = magnitudes(e, axis=1)
        return e, mags, log_bins(mags), status, (delta if keep else None)  # an unused output is still written

    def stats(index, n_valid, e, mags, bins, status, usable):
        valid = index < n_valid
        w = _counted(status, valid, usable)
        return place_stats(*centred(e, w), mags, w, status, valid, bins)

    errors_sharded = jit(
        jax.shard_map(
            errors,
            mesh=mesh,
            in_specs=(shard,) + (rep,) * 6,
            out_specs=(last, last, last, last2, shard if keep else None),
            check_vma=False,
        )
    )
    stats_sharded = jit(
        jax.shard_map(
            stats,
            mesh=mesh,
            in_specs=(shard, rep, last, last, last, last2, rep),
            out_specs={k: shard for k in ("count", "mean", "m2", "max", "hist", "status")},
            check_vma=False,
        )
    )
    indices = jit(lambda start: start + jnp.arange(chunk, dtype=jnp.int32), out_shardings=jax.sharding.NamedSharding(mesh, shard))

    def run(start, n_valid, key, bound, sigma, x, geometry, reference, usable):
        index = indices(start)
        e, mags, bins, status, delta = errors_sharded(index, key, bound, sigma, x, geometry, reference)
        return stats_sharded(index, n_valid, e, mags, bins, status, usable), ((delta, e, status) if keep else None)

    return run


# ---------------------------------------------------------------------------- running totals


def empty_totals(c: int, k: int = len(COMPONENTS), q: int = len(QUANTITIES)) -> dict:
    """Running totals for :func:`moment_stats` at ``c`` places, ``k`` components, ``q`` magnitudes."""
    return dict(
        count=np.zeros(c, np.int64),
        mean=np.zeros((c, k)),
        m2=np.zeros((c, k, k)),
        max=np.zeros((c, q)),
        hist=np.zeros((c, q, NBINS), np.int64),
        status=np.zeros((c, N_STATUS), np.int64),
    )


def combine(t, p) -> None:
    """Fold one share's :func:`moment_stats` ``p`` (leading axis dropped) into the running totals
    ``t`` in place (Chan et al. for the moments)."""
    na, nb = t["count"].astype(np.float64), p["count"].astype(np.float64)
    n = na + nb
    frac = np.divide(nb, n, out=np.zeros_like(n), where=n > 0)
    delta = p["mean"] - t["mean"]
    t["mean"] = t["mean"] + delta * frac[:, None]
    t["m2"] = t["m2"] + p["m2"] + delta[:, :, None] * delta[:, None, :] * (na * frac)[:, None, None]
    t["count"] = t["count"] + p["count"]
    t["max"] = np.maximum(t["max"], p["max"])
    t["hist"] = t["hist"] + p["hist"]
    t["status"] = t["status"] + p["status"]


def place_json(result, i: int, components=COMPONENTS, quantities=QUANTITIES) -> dict:
    """The statistics of place ``i`` (a configuration) of a result with ``mean``, ``std``,
    ``linear_std`` (its first entries named by ``components``), ``max`` and ``percentiles``, JSON-ready."""
    q = lambda a: dict(zip(quantities, a[i].tolist()))  # noqa: E731
    return {
        "mean": dict(zip(components, result.mean[i].tolist())),
        "std": dict(zip(components, result.std[i].tolist())),
        "linear_std": dict(zip(components, result.linear_std[i].tolist())),
        "max": q(result.max),
        "percentiles": {f"{p:g}": q(result.percentiles[k]) for k, p in enumerate(PERCENTILES)},
    }


def standard_deviations(cov) -> np.ndarray:
    """The square roots of the diagonals of covariances ``(..., K, K) -> (..., K)``."""
    return np.sqrt(np.diagonal(cov, axis1=-2, axis2=-1))


def covariance(t) -> tuple:
    """Mean ``(C, K)`` and sample covariance ``(C, K, K)`` of running totals (NaN below 1 and 2 samples)."""
    cov = t["m2"] / np.maximum(t["count"] - 1, 1)[:, None, None]
    cov[t["count"] < 2] = np.nan
    return np.where(t["count"][:, None] > 0, t["mean"], np.nan), cov


def percentiles(hist, count, top):
    """Percentiles ``(len(PERCENTILES), C, Q)`` from the histograms, geometric within a bin."""
    cum = np.cumsum(hist, -1)
    out = np.full((len(PERCENTILES),) + hist.shape[:2], np.nan)
    for (c, q), n in np.ndenumerate(np.broadcast_to(count[:, None], hist.shape[:2])):
        if n == 0:
            continue
        for k, p in enumerate(PERCENTILES):
            target = p / 100.0 * n
            b = int(np.searchsorted(cum[c, q], target))
            below = cum[c, q, b - 1] if b else 0
            frac = (target - below) / hist[c, q, b]
            out[k, c, q] = min(10.0 ** (LOG_LO + (b + frac) / BINS_PER_DECADE), top[c, q])
    return out


# ---------------------------------------------------------------------------- results


class MonteCarloResult(NamedTuple):
    """Statistics per configuration ``C``; errors are sample minus nominal (m, rad).

    ``mean (C, 15)`` and ``cov (C, 15, 15)`` are over :data:`COMPONENTS` (pose, then the three
    joint centres); ``percentiles (4, C, 8)``, ``max (C, 8)`` and ``hist (C, 8, NBINS)`` over
    :data:`QUANTITIES`. Only converged samples count; ``status (C, len(Status))`` counts every
    sample by status code. ``linear_cov (C, 15, 15)`` is the first-order prediction.
    """

    kind: str
    x: np.ndarray  # (C, 3) the solver input: q (fds) or (z, psi, theta) (ids)
    task: np.ndarray | None  # (C, 3) the commanded task, when the configurations came as tasks
    samples: int
    seed: int
    reference_pose: np.ndarray  # (C, 6) nominal solution
    reference_status: np.ndarray  # (C,)
    count: np.ndarray  # type: ignore[assignment]  # (C,) converged samples
    status: np.ndarray
    mean: np.ndarray
    cov: np.ndarray
    linear_cov: np.ndarray
    max: np.ndarray
    percentiles: np.ndarray
    hist: np.ndarray
    #: What produced it: ``spec`` (per parameter ``bound`` / ``sigma`` before scaling),
    #: ``scale``, ``geometry``, ``max_steps``, ``chunk``, ``rpsjax_version``.
    settings: dict | None = None

    @property
    def convergence_rate(self) -> np.ndarray:
        """``(C,)`` the share of the samples whose solve converged, per configuration."""
        return self.count / self.samples

    @property
    def std(self) -> np.ndarray:
        """``(C, 15)`` the sampled standard deviations (the roots of ``cov``'s diagonal; m, rad)."""
        return standard_deviations(self.cov)

    @property
    def linear_std(self) -> np.ndarray:
        """``(C, 15)`` the first-order standard deviations (the roots of ``linear_cov``'s diagonal)."""
        return standard_deviations(self.linear_cov)

    def to_json(self) -> dict:
        """JSON-ready summary, one entry per configuration (floats round-trip exactly)."""
        rows = []
        for c in range(len(self.x)):
            rows.append(
                {
                    "input": self.x[c].tolist(),
                    **({"task": self.task[c].tolist()} if self.task is not None else {}),
                    "reference_pose": self.reference_pose[c].tolist(),
                    "reference_status": int(self.reference_status[c]),
                    "samples": self.samples,
                    "converged": int(self.count[c]),
                    "convergence_rate": float(self.convergence_rate[c]),
                    "status_counts": {Status(s).name: int(self.status[c, s]) for s in range(N_STATUS)},
                    **place_json(self, c),
                    "covariance": self.cov[c].tolist(),
                    "linear_covariance": self.linear_cov[c].tolist(),
                }
            )
        units = {
            "input": solve.problem(self.kind).known_units,
            "task": "z in m, psi, theta in rad",
            "errors": "x, y, z, A_i and position, joints in m; psi, theta, phi in rad",
        }
        return {
            "kind": self.kind,
            "samples": self.samples,
            "seed": self.seed,
            **(self.settings or {}),
            "units": units,
            "components": list(COMPONENTS),
            "quantities": list(QUANTITIES),
            "configurations": rows,
        }


def workspace_grid(z: ArrayLike, psi: ArrayLike, theta: ArrayLike) -> np.ndarray:
    """Tasks on the grid of axis values ``z``, ``psi``, ``theta`` (1-D, m and rad):
    ``(nz * npsi * ntheta, 3)``, z slowest, theta fastest."""
    axes = [np.atleast_1d(np.asarray(a, np.float64)) for a in (z, psi, theta)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)


ANGLES = ("psi", "theta", "phi")


def results_csv(result: MonteCarloResult, degrees: bool = False, ids=None) -> str:
    """One row per configuration: its ``ids`` (the input's id column, if given), inputs,
    convergence, mean / std / linear std of every component, percentiles and maximum of every
    magnitude. Lengths in m; angles in rad, or in deg with ``degrees``; every header names its unit."""
    angle = ("deg", 180.0 / math.pi) if degrees else ("rad", 1.0)

    def unit(name):
        return angle if name in ANGLES else ("m", 1.0)

    cols = {}

    def add(prefix, name, values):
        u, f = unit(name)
        cols[f"{prefix}{name}_{u}"] = values * f

    for i, n in enumerate(solve.problem(result.kind).known_names):
        add("", n, result.x[:, i])
    if result.task is not None:  # (for the IDS, the same columns again)
        for i, n in enumerate(solve.IDS.known_names):
            add("", n, result.task[:, i])
    cols["reference_status"] = result.reference_status
    cols["convergence_rate"] = result.convergence_rate
    for label, a in (("mean", result.mean), ("std", result.std), ("linear_std", result.linear_std)):
        for i, n in enumerate(COMPONENTS):
            add(f"{label}_", n, a[:, i])
    for k, p in enumerate(PERCENTILES):
        for i, n in enumerate(QUANTITIES):
            add(f"p{p:g}_", n, result.percentiles[k, :, i])
    for i, n in enumerate(QUANTITIES):
        add("max_", n, result.max[:, i])
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow((["id"] if ids is not None else []) + list(cols))
    for r in range(len(result.x)):
        w.writerow(
            ([ids[r]] if ids is not None else [])
            + [str(int(v[r])) if k == "reference_status" else repr(float(v[r])) for k, v in cols.items()]
        )
    return buf.getvalue()


# ---------------------------------------------------------------------------- the run


def _as_configurations(name, x):
    x = np.asarray(x, dtype=np.float64)
    if x.ndim == 1:
        x = x[None]
    if x.ndim != 2 or x.shape[-1] != 3 or len(x) == 0:
        raise ValueError(f"{name} must have shape (C, 3) or (3,) with C >= 1, got {np.shape(x)}")
    bad = np.flatnonzero(~np.isfinite(x).all(-1))
    if len(bad):
        raise ValueError(f"{name} must be finite: NaN or inf at index {', '.join(str(i) for i in bad[:5])}")
    return x


def _checked_kind(spec, geometry, q, task, kind, samples, scale) -> str:
    """The problem kind solved per sample, after a one-line ValueError for any bad argument."""
    if not isinstance(spec, tol.ToleranceSpec):
        raise ValueError(f"spec must be a ToleranceSpec, got {type(spec).__name__}")
    if not isinstance(geometry, Geometry) or geometry.batch_shape != ():
        raise ValueError("geometry must be one rpsjax.Geometry (batch shape ()), the nominal manipulator")
    if (q is None) == (task is None):
        raise ValueError("give exactly one of q (forward) or task (inverse / commanded)")
    if not isinstance(samples, (int, np.integer)) or samples < 1 or samples >= 2**31:
        raise ValueError(f"samples must be an integer in [1, 2**31), got {samples!r}")
    kind = kind or ("fds" if q is not None else "ids")
    if kind not in solve.PROBLEMS or (q is not None and solve.problem(kind).known != "q"):
        raise ValueError(f"kind must be 'fds' or 'ids' ('ids' needs task), got {kind!r}")
    if not (isinstance(scale, (int, float, np.floating)) and math.isfinite(scale) and scale >= 0):
        raise ValueError(f"scale must be a finite number >= 0, got {scale!r}")
    return kind


def _configurations(kind, q, task, geometry):
    """The solver's input ``x (C, 3)`` per configuration, and the tasks given (or None)."""
    task_arr = _as_configurations("task", task) if task is not None else None
    if q is not None:
        return _as_configurations("q", q), task_arr
    return solve.problem(kind).commanding(task_arr, geometry), task_arr  # (the FDS: through the nominal IDS's legs)


#: The spherical joints as one program (called eagerly, each of their operations would dispatch alone).
_joints = jit(kin.spherical_joints)


def _nominal(kind, x, geometry, spec, max_steps):
    """The nominal solution (with the samples' step limit), its pose and joints ``(C, 15)`` and
    the first-order covariance of the errors ``(C, 15, 15)``."""
    sens = tol.sensitivity(kind, x, geometry)  # solves with the default step limit
    ref = sens.solution if max_steps == solve.DEFAULT_MAX_STEPS else solve.problem(kind).solve(x, geometry, max_steps=max_steps)
    reference = np.concatenate([np.asarray(ref.pose), np.asarray(_joints(ref.pose, geometry)).reshape(len(x), 9)], -1)
    jac = np.concatenate([np.asarray(sens.pose), np.asarray(sens.joints).reshape(len(x), 9, -1)], -2)  # (C, 15, 22)
    return ref, reference, np.asarray(tol.first_order_covariance(jac, spec))


def _collector(state: ChunkedRun, ndev: int, samples_out: str | None):
    """``collect(i, pending)`` for :meth:`ChunkedRun.run`: gather chunk ``i``'s statistics to the
    host and fold each device's into ``state.totals``; with ``samples_out``, process 0 also
    writes the chunk's raw samples there (``samples/chunk_NNNNNN.npz``)."""
    gather = gather_function()

    def collect(i, pending):
        stats, raw = gather(pending)
        for d in range(ndev):
            combine(state.totals, {k: np.asarray(v[d]) for k, v in stats.items()})
        if samples_out and state.writer:
            n_here = min(state.chunk, state.samples - i * state.chunk)
            delta, e, status = (np.asarray(a) for a in raw)  # e, status place-major
            delta, e, status = delta[:n_here], e.transpose(2, 0, 1)[:n_here], status.T[:n_here]
            path = os.path.join(samples_out, "samples", f"chunk_{i:06d}.npz")
            save_npz(path, {"errors": delta, "pose_joint_errors": e, "status": status})

    return collect


def _result(kind, x, task, samples, seed, ref, totals, linear_cov, settings) -> MonteCarloResult:
    """The :class:`MonteCarloResult` of a run's ``totals``."""
    mean, cov = covariance(totals)
    return MonteCarloResult(
        kind=kind,
        x=x,
        task=task,
        samples=samples,
        seed=seed,
        reference_pose=np.asarray(ref.pose),
        reference_status=np.asarray(ref.status),
        count=totals["count"],
        status=totals["status"],
        mean=mean,
        cov=cov,
        linear_cov=linear_cov,
        max=totals["max"],
        percentiles=percentiles(totals["hist"], totals["count"], totals["max"]),
        hist=totals["hist"],
        settings={**settings, "rpsjax_version": version()},
    )


def montecarlo(
    spec: tol.ToleranceSpec,
    geometry: Geometry,
    *,
    q: ArrayLike | None = None,
    task: ArrayLike | None = None,
    kind: str | None = None,
    samples: int,
    seed: int = 0,
    scale: float = 1.0,
    max_steps: int = solve.DEFAULT_MAX_STEPS,
    keep_samples: bool = False,
    run: RunSettings | None = None,
) -> MonteCarloResult:
    """Distribution of the pose and joint errors over sampled error sets, per configuration.

    Args:
      spec: the tolerances (:func:`rpsjax._tolerance.tolerance_spec`).
      geometry: the nominal manipulator (one, batch shape ``()``); samples add errors to it.
      q: ``(C, 3)`` leg variables, solved by FDS; or
      task: ``(C, 3)`` as ``(z, psi, theta)``: solved by IDS (``kind="ids"``, default), or, with
        ``kind="fds"``, commanded through the legs ``q`` of the nominal IDS (the platform error
        of a manipulator driven by its nominal model, as for :func:`workspace_grid`).
      samples: error sets to draw; seed: the random seed.
      scale: multiplies every tolerance of ``spec`` (recorded in ``results.json``).
      max_steps: LM trial steps allowed per solve.
      keep_samples: also write the raw samples to ``run.out`` (``samples/chunk_NNNNNN.npz``:
        errors ``(n, 22)``, pose and joint errors ``(n, C, 15)``, status ``(n, C)``).
      run: where the run goes and how it runs (:class:`rpsjax.RunSettings`: the folder for
        ``state.npz`` and ``results.json``, resume, overwrite, progress, checkpoints; chunk
        default about 65,536 solves; devices default ``jax.devices()``, sharded over a 1-D mesh).
    """
    kind = _checked_kind(spec, geometry, q, task, kind, samples, scale)
    run = run_settings(run)
    if keep_samples and not run.out:
        raise ValueError("keep_samples needs run.out, the folder to write the samples to")
    settings = {"spec": spec.to_dict(), "scale": float(scale), "geometry": geometry.to_dict(), "max_steps": int(max_steps)}
    spec = spec.scaled(scale)
    x, task_arr = _configurations(kind, q, task, geometry)
    c = len(x)
    devices = run.device_list()
    chunk = chunk_size(run.chunk, max(1, 65536 // c), samples, len(devices))
    ref, reference, linear_cov = _nominal(kind, x, geometry, spec, max_steps)
    config = {"kind": kind, "x": x.tolist(), "samples": int(samples), "seed": int(seed), "chunk": chunk,
              "bound": spec.bound.tolist(), "sigma": spec.sigma.tolist(), "max_steps": max_steps,
              "geometry": geometry.to_dict(), "bins": [LOG_LO, LOG_HI, BINS_PER_DECADE], "keep_samples": bool(keep_samples)}  # fmt: skip
    state = ChunkedRun(run, config, empty_totals(c), samples=samples, chunk=chunk, label="rpsjax montecarlo")
    out = run.out
    if out and keep_samples:
        os.makedirs(os.path.join(out, "samples"), exist_ok=True)
    normal = tuple(int(i) for i in np.nonzero(spec.sigma > 0)[0])  # the normally distributed parameters
    chunk_fn = _chunk_fn(kind, chunk, max_steps, bool(keep_samples), devices, normal)
    args = (jax.random.PRNGKey(seed), jnp.asarray(spec.bound), jnp.asarray(spec.sigma), jnp.asarray(x), geometry,
            jnp.asarray(reference), jnp.asarray(np.asarray(ref.converged)))  # fmt: skip
    collect = _collector(state, len(devices), out if keep_samples else None)
    totals = state.run(lambda i: chunk_fn(i * chunk, samples, *args), collect)
    result = _result(kind, x, task_arr, int(samples), int(seed), ref, totals, linear_cov, {**settings, "chunk": chunk})
    if out and state.writer:
        write_text(os.path.join(out, RESULTS_FILE), json_text(result.to_json(), indent=1))
    return result
