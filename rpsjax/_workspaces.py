"""The workspace of a manipulator over a grid of tasks ``(z, psi, theta)``: what it reaches
within its joint limits, and how far each point is from the two kinds of singularity.

Per grid point: the extended IDS, its margins to the limits (:func:`rpsjax.check_limits`), and
two inverse condition numbers (1-norm, lengths in m and angles in rad):
- ``inverse``: of the IDS's reduced Jacobian, the 3 constraint equations by the platform's
  parasitic ``(x, y, phi)``: near 0 the task no longer fixes the platform (the IDS's solution
  stops being locally unique);
- ``direct``: of the task-to-legs Jacobian ``dq / d(z, psi, theta)``: near 0 a motion of the
  platform leaves the legs unchanged to first order, the motion the locked legs cannot stop
  (where the FDS's Jacobian degenerates).
A point is reachable when the IDS converged and every margin is positive, singularity-free
when both measures also exceed ``threshold``; the singularity-free points connected to the home
point (6-neighbours on the grid) are the region a machine can be moved through from there.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from jax.typing import ArrayLike

from . import _batching as batching
from . import _monte_carlo as mc
from . import _runs as runs
from . import _solve as solve
from . import _tangents as tangents
from ._geometry import FIELDS, Geometry, add_errors
from ._limits import LimitCheck, Limits, check_limits, limit_margins
from ._lm import Status
from ._programs import jit, kept
from ._tolerance import ToleranceSpec

#: The inverse condition number below which a point counts as near a singularity.
NEAR_SINGULAR = 1e-3


class Workspace(NamedTuple):
    """Result of :func:`workspace`, ``N = nz * npsi * ntheta`` grid points, z slowest.

    Attributes:
      axes: the grid's ``(z, psi, theta)`` values (m, rad); ``tasks``: ``(N, 3)``.
      solution: the IDS at every point; ``limits``: its :class:`rpsjax.LimitCheck`.
      reachable, singularity_free, connected: ``(N,)`` bool.
      inverse, direct: ``(N,)`` the inverse condition numbers (see the module).
      volume, free_volume: reachable and connected singularity-free volume (m rad^2).
      threshold: the inverse condition number that counts as near a singularity.
    """

    axes: tuple
    tasks: np.ndarray
    solution: solve.Solution
    limits: LimitCheck
    reachable: np.ndarray
    inverse: np.ndarray
    direct: np.ndarray
    singularity_free: np.ndarray
    connected: np.ndarray
    volume: float
    free_volume: float
    threshold: float

    @property
    def shape(self) -> tuple:
        """The grid's shape ``(len(z), len(psi), len(theta))``."""
        return tuple(len(a) for a in self.axes)


@kept()
def _direct_measure(u, converged, task, geometry):
    """``1 / cond_1`` of ``dq / d(z, psi, theta)`` ``(B,)`` at IDS solutions ``u (B, 9)`` (implicit
    derivatives; 0 where singular, not finite or not converged)."""
    zero = Geometry(**{f: jnp.zeros((3, 3), u.dtype) for f in FIELDS})
    du = tangents.tangent_solve(solve.IDS, u, converged, task, geometry, jnp.eye(3, dtype=u.dtype), zero)  # (3 directions, B, 9)
    j = [[du[c, :, 3 + r] for c in range(3)] for r in range(3)]  # rows: legs, columns: task components
    return jnp.where(converged, 1.0 / solve.cond1(j), 0.0)


def _singularity_measures(sol, tasks, geometry):
    """The inverse and direct measures ``(N,)`` at the IDS solutions ``sol`` of ``tasks (N, 3)``."""
    converged = np.asarray(sol.converged)
    flat_g = batching.prepare("task", tasks, geometry, None)[1]
    direct = np.asarray(
        batching.bucketed(
            lambda u, c, t, g: _direct_measure(u, c[:, 0], t, g),
            len(tasks),
            solve.IDS.pack(sol.pose, sol.q, sol.lam),
            converged[:, None],
            tasks,
            flat_g,
        )
    )
    return np.where(converged, 1.0 / np.asarray(sol.cond), 0.0), direct


def connected_to(mask, start) -> np.ndarray:
    """The points of a boolean grid ``mask`` connected to ``start`` (an index tuple) through
    6-neighbours in ``mask``; all False where ``start`` is not in it."""
    out = np.zeros_like(mask)
    if not mask[start]:
        return out
    out[start] = True
    while True:
        grown = out.copy()
        for axis in range(mask.ndim):
            for shift in (1, -1):
                grown |= np.roll(out, shift, axis) & _not_wrapped(tuple(mask.shape), axis, shift)
        grown &= mask
        if (grown == out).all():
            return out
        out = grown


@functools.lru_cache(maxsize=16)
def _not_wrapped(shape, axis, shift):
    """False on the slice ``np.roll`` wraps round along ``axis``."""
    keep = np.ones(shape, bool)
    keep[(slice(None),) * axis + ((0 if shift > 0 else -1),)] = False
    return keep


def _cell(axes) -> float:
    """The volume of a grid cell (m rad^2): the product of the axes' spacings (0 for a single value)."""
    return float(np.prod([(a[-1] - a[0]) / (len(a) - 1) if len(a) > 1 else 0.0 for a in axes]))


def workspace(
    geometry: Geometry,
    limits: Limits,
    z: ArrayLike,
    psi: ArrayLike,
    theta: ArrayLike,
    *,
    threshold: float = NEAR_SINGULAR,
    home: ArrayLike | None = None,
    max_steps: int = solve.DEFAULT_MAX_STEPS,
) -> Workspace:
    """The workspace of one manipulator on the grid of axis values ``z, psi, theta`` (1-D, m, rad).

    ``home``: the task ``(z, psi, theta)`` the connected region grows from (default: the grid
    point nearest to the middle height with the platform level).
    """
    if not isinstance(geometry, Geometry) or geometry.batch_shape != ():
        raise ValueError("geometry must be one rpsjax.Geometry (batch shape ())")
    axes = tuple(np.atleast_1d(np.asarray(a, np.float64)) for a in (z, psi, theta))
    if any(a.ndim != 1 or not np.all(np.isfinite(a)) or np.any(np.diff(a) <= 0) for a in axes):
        raise ValueError("the grid's z, psi, theta must be finite and increasing 1-D values")
    tasks = mc.workspace_grid(*axes)
    sol = solve.ids(tasks, geometry, max_steps=max_steps)
    check = check_limits(sol, geometry, limits)
    reachable = np.asarray(check.inside)
    inverse, direct = _singularity_measures(sol, tasks, geometry)
    free = reachable & (inverse > threshold) & (direct > threshold)
    shape = tuple(len(a) for a in axes)
    at = (axes[0][len(axes[0]) // 2], 0.0, 0.0) if home is None else tuple(np.asarray(home, float))
    start = tuple(int(np.argmin(np.abs(a - h))) for a, h in zip(axes, at))
    connected = connected_to(free.reshape(shape), start).ravel()
    cell = _cell(axes)
    return Workspace(
        axes,
        tasks,
        sol,
        check,
        reachable,
        inverse,
        direct,
        free,
        connected,
        float(reachable.sum() * cell),
        float(connected.sum() * cell),
        float(threshold),
    )


def summary(w: Workspace, limits: Limits, study: WorkspaceStudy | None = None) -> dict:
    """``workspace.json``: the volumes, the grid and the settings, with their units (and a
    :class:`WorkspaceStudy`'s volume reached by its share of the sampled machines)."""
    extra = (
        {}
        if study is None
        else {
            "study": {
                "samples": study.samples,
                "seed": study.seed,
                "commands": study.commands,
                "p": study.p,
                "volume": study.volume,
                "points": int(study.reached.sum()),
            }
        }
    )
    return {
        **extra,
        "volume": w.volume,
        "free_volume": w.free_volume,
        "points": len(w.tasks),
        "reachable_points": int(w.reachable.sum()),
        "free_points": int(w.connected.sum()),
        "grid": {k: a.tolist() for k, a in zip(("z", "psi", "theta"), w.axes)},
        "threshold": w.threshold,
        "limits": limits.to_dict(),
        "binding_counts": {n: int((np.asarray(w.limits.binding) == i).sum()) for i, n in enumerate(w.limits.names)},
        "units": {
            "volume": "m rad^2 (z, psi, theta)",
            "grid": "z in m, psi, theta in rad",
            "inverse, direct": "inverse 1-norm condition numbers (m and rad)",
            "margins": "m or rad, positive inside",
        },
    }


def points_csv(w: Workspace, study: WorkspaceStudy | None = None) -> str:
    """``workspace.csv``: one row per grid point: the task, reachable, the binding limit and its
    margin, both inverse condition numbers, singularity-free and connected (and the share of a
    study's sampled machines that reach it)."""
    lines = [
        "z_m,psi_rad,theta_rad,status,reachable,binding_limit,binding_margin,inverse_cond_ids,inverse_cond_direct,"
        "singularity_free,connected" + ("" if study is None else ",fraction_reached")
    ]
    status = np.asarray(w.solution.status)
    for i, t in enumerate(w.tasks):
        lines.append(
            ",".join(
                [repr(float(v)) for v in t]
                + [
                    str(int(status[i])),
                    str(int(w.reachable[i])),
                    *w.limits.binding_cells(i),
                    repr(float(w.inverse[i])),
                    repr(float(w.direct[i])),
                    str(int(w.singularity_free[i])),
                    str(int(w.connected[i])),
                ]
                + ([] if study is None else [repr(float(study.fraction[i]))])
            )
        )
    return "\n".join(lines) + "\n"


#: How the sampled manipulators are commanded: at the nominal model's legs (an uncalibrated
#: machine: its FDS at those legs) or by their own IDS (a calibrated one).
COMMANDS = ("nominal", "own")


class WorkspaceStudy(NamedTuple):
    """Result of :func:`workspace_study` over ``N`` grid points.

    Attributes:
      nominal: the nominal manipulator's :class:`Workspace`.
      fraction: ``(N,)`` the share of the sampled manipulators that reach each point within the
        limits and away from singularity (their solve's inverse condition number above the threshold).
      reached: ``(N,)`` bool, ``fraction >= p``; volume: its volume (m rad^2); p: that share.
      samples, seed, commands: as given.
    """

    nominal: Workspace
    fraction: np.ndarray
    reached: np.ndarray
    volume: float
    p: float
    samples: int
    seed: int
    commands: str


def _inside(problem, known, geometry, values, threshold, max_steps):
    """Solved within the limits ``values`` and with an inverse condition number above
    ``threshold``, ``(B,)``: a flat batch's solve and margins in one program, with the joint
    centres of the solver's recovery."""
    u, status, _, _, cond, a, _ = solve.solve_core(problem, known, geometry, None, max_steps, True)
    pose, q, lam = problem.unpack(u, known)
    joints = [tuple(a[6 + 3 * i + c] for c in range(3)) for i in range(3)]
    return limit_margins(pose, q, lam, status, geometry, values, joints)[2] & (1.0 / cond > threshold)


#: The most grid points one program of :func:`workspace_study` solves for a machine: a larger
#: grid is solved in blocks of this many (the last padded with copies of the grid's last point), so
#: that a program's memory stays bounded.
POINTS_PER_PROGRAM = 65536


def _point_blocks(known, size: int) -> list:
    """``known (N, 3)`` in blocks of at most ``size`` rows, all of one size (the last padded)."""
    if len(known) <= size:
        return [known]
    n_blocks = -(-len(known) // size)
    padded = np.concatenate([known, np.broadcast_to(known[-1:], (n_blocks * size - len(known), 3))])
    return np.split(padded, n_blocks)


@functools.cache
def _chunk_fn(problem, chunk, max_steps, devices, normal):
    """A chunk of the study: ``chunk`` sample indices from ``start`` split over a 1-D mesh of
    ``devices`` (as :func:`rpsjax.montecarlo` splits its chunks); each device draws its samples'
    errors (:func:`rpsjax._monte_carlo.sample_errors`), solves them at every grid point and returns
    how many of its valid samples (index below ``n_valid``) are inside at each point: ``(devices, N)``."""
    mesh = Mesh(np.array(devices), ("samples",))
    shard, rep = PartitionSpec("samples"), PartitionSpec()

    def count(index, n_valid, key, bound, sigma, known, geometry, values, threshold):
        n, m = index.shape[0], known.shape[0]
        g = add_errors(geometry, mc.sample_errors(key, index, bound, sigma, normal))  # leaves (n, 3)
        g = jax.tree_util.tree_map(lambda a: jnp.repeat(a, m, axis=0), g)  # sample-major (n * m, 3)
        inside = _inside(problem, jnp.tile(known, (n, 1)), g, values, threshold, max_steps).reshape(n, m)
        return (inside & (index < n_valid)[:, None]).sum(0, dtype=jnp.int32)[None]

    counted = jit(jax.shard_map(count, mesh=mesh, in_specs=(shard,) + (rep,) * 8, out_specs=shard, check_vma=False))
    indices = jit(lambda start: start + jnp.arange(chunk, dtype=jnp.int32), out_shardings=NamedSharding(mesh, shard))
    return lambda start, *args: counted(indices(start), *args)


def _check_study(commands, samples, p) -> None:
    """A ValueError for a :func:`workspace_study` argument out of its range."""
    if commands not in COMMANDS:
        raise ValueError(f"commands must be one of {COMMANDS}, got {commands!r}")
    if not isinstance(samples, (int, np.integer)) or not 1 <= samples < 2**31:
        raise ValueError(f"samples must be an integer in [1, 2**31), got {samples!r}")
    if not 0 < p <= 1:
        raise ValueError(f"p must be in (0, 1], got {p!r}")


def workspace_study(
    spec: ToleranceSpec,
    geometry: Geometry,
    limits: Limits,
    z: ArrayLike,
    psi: ArrayLike,
    theta: ArrayLike,
    *,
    samples: int,
    seed: int = 0,
    commands: str = "nominal",
    p: float = 0.99,
    threshold: float = NEAR_SINGULAR,
    max_steps: int = solve.DEFAULT_MAX_STEPS,
    run: runs.RunSettings | None = None,
) -> WorkspaceStudy:
    """Which grid points ``p`` of the manufactured manipulators reach: sample ``i`` has the errors
    of sample ``i`` of :func:`rpsjax.montecarlo` with the same seed (``spec`` a
    :class:`rpsjax.ToleranceSpec`), commanded as ``commands`` says (:data:`COMMANDS`); a point
    counts for a sample when its solve converged, every margin to the limits is positive and the
    solve's inverse condition number (the FDS's for ``"nominal"``, the IDS's for ``"own"``) is above
    ``threshold``. ``run`` (:class:`rpsjax.RunSettings`) says where the study goes and how it
    runs: ``chunk`` samples are solved at once (default: about 65,536 solves), split over
    ``devices`` (default ``jax.devices()``; on several processes, every process's); the counts
    are checkpointed in ``out/state.npz`` by process 0, and a resumed run gives the uninterrupted
    numbers, as does any chunk size or device count."""
    _check_study(commands, samples, p)
    run = runs.run_settings(run)
    nominal = workspace(geometry, limits, z, psi, theta, threshold=threshold, max_steps=max_steps)
    devices = run.device_list()
    n_points = len(nominal.tasks)
    chunk = runs.chunk_size(run.chunk, max(1, 65536 // n_points), samples, len(devices))
    config = {"spec": spec.to_dict(), "geometry": geometry.to_dict(), "limits": limits.to_dict(), "samples": int(samples),
              "seed": int(seed), "commands": commands, "threshold": float(threshold), "chunk": int(chunk),
              "grid": [a.tolist() for a in nominal.axes], "max_steps": int(max_steps)}  # fmt: skip
    state = runs.ChunkedRun(run, config, {"count": np.zeros(n_points, np.int64)}, samples=samples, chunk=chunk,
                            label="rpsjax workspace-study")  # fmt: skip
    problem, known = (solve.FDS, np.asarray(nominal.solution.q)) if commands == "nominal" else (solve.IDS, nominal.tasks)
    normal = tuple(int(i) for i in np.nonzero(spec.sigma > 0)[0])
    chunk_fn = _chunk_fn(problem, chunk, max_steps, devices, normal)
    args = (samples, jax.random.PRNGKey(seed), jnp.asarray(spec.bound), jnp.asarray(spec.sigma))
    rest = (geometry, limits.values(), float(threshold))
    blocks = [jnp.asarray(b) for b in _point_blocks(known, POINTS_PER_PROGRAM)]
    gather = runs.gather_function()

    def dispatch(i):  # every block of grid points for chunk i's machines
        return [chunk_fn(i * chunk, *args, b, *rest) for b in blocks]

    def collect(i, counts):
        got = np.concatenate([np.asarray(gather(c)).sum(0) for c in counts])[:n_points]
        state.totals["count"] = state.totals["count"] + got

    fraction = state.run(dispatch, collect)["count"] / samples
    reached = fraction >= p
    return WorkspaceStudy(
        nominal, fraction, reached, float(reached.sum() * _cell(nominal.axes)), float(p), int(samples), int(seed), commands
    )


class PathCheck(NamedTuple):
    """Result of :func:`check_path` along ``N`` samples.

    Attributes:
      first: the first sample that needs attention (-1: none); reason: why (empty if none).
      problems: every such sample as ``(sample, reason)`` (0-based, in order; a sample near a
        singularity that also switches mode is named for both).
      solution: the IDS along the path; limits: its :class:`rpsjax.LimitCheck`;
      inverse, direct: ``(N,)`` the two singularity measures (see the module).
    """

    first: int
    reason: str
    problems: list
    solution: solve.Solution
    limits: LimitCheck
    inverse: np.ndarray
    direct: np.ndarray


def check_path(
    geometry: Geometry,
    limits: Limits,
    path: ArrayLike,
    *,
    threshold: float = NEAR_SINGULAR,
    max_steps: int = solve.DEFAULT_MAX_STEPS,
) -> PathCheck:
    """Along a sampled task path ``(N, 3)`` (z, psi, theta; m, rad) of one manipulator: the samples
    that leave the workspace (the IDS fails or a margin is not positive: the binding limit named),
    come near a singularity (either measure at most ``threshold``), or switch assembly mode (the
    FDS at the sample's legs, started from the previous sample's pose as the machine moves,
    lands away from the commanded pose: the commanded legs lead to another branch)."""
    if not isinstance(geometry, Geometry) or geometry.batch_shape != ():
        raise ValueError("geometry must be one rpsjax.Geometry (batch shape ())")
    path = np.asarray(path, np.float64)
    if path.ndim != 2 or path.shape[1] != 3 or len(path) < 1:
        raise ValueError(f"path must have shape (N, 3) with N >= 1, got {path.shape}")
    sol = solve.ids(path, geometry, max_steps=max_steps)
    check = check_limits(sol, geometry, limits)
    converged = np.asarray(sol.converged)
    inverse, direct = _singularity_measures(sol, path, geometry)
    pose = np.asarray(sol.pose)
    switched = np.zeros(len(path), bool)
    if len(path) > 1:
        moved = solve.fds(np.asarray(sol.q)[1:], geometry, start=pose[:-1], max_steps=max_steps)
        size = max(float(np.max(np.abs(np.asarray(geometry.r_b)))), 1.0)
        off = np.max(np.abs(np.asarray(moved.pose) - pose[1:]), -1)
        switched[1:] = converged[1:] & converged[:-1] & ~(off <= 1e-6 * size)
    problems = []
    for k in range(len(path)):
        if not converged[k]:
            problems.append((k, f"leaves the workspace: the IDS did not converge ({Status(int(sol.status[k])).name})"))
            continue
        if not check.inside[k]:
            limit, margin = check.binding_cells(k)
            problems.append((k, f"leaves the workspace: {limit} margin {float(margin):.3g}"))
            continue
        if min(inverse[k], direct[k]) <= threshold:
            which = "IDS" if inverse[k] <= direct[k] else "direct"
            problems.append((k, f"near a singularity: {which} inverse condition number {min(inverse[k], direct[k]):.3g}"))
        if switched[k]:
            problems.append((k, "switches assembly mode: the FDS from the previous pose lands on another branch"))
    first, reason = problems[0] if problems else (-1, "")
    return PathCheck(first, reason, problems, sol, check, inverse, direct)
