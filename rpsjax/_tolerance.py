"""Gradient-based tolerance analysis: sensitivities, linearised covariance, worst cases.

The error parameters are the 24 per-branch Geometry entries less branch 1's ``alpha`` and
``beta``, which fix the frames (22 in all), named ``field_branch`` with 1-based branches
(``zeta_3``, ``r_b_1``). Derivatives come from implicit differentiation of the solves.
"""

from __future__ import annotations

import concurrent.futures
import functools
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.typing import ArrayLike

from . import _batching as batching
from . import _kinematics as kin
from . import _solve as solve
from . import _tangents as tangents
from ._geometry import (
    ERROR_ANGLE,
    ERROR_LENGTH,
    FIELDS,
    LENGTH_FIELDS,
    NAMES,
    PARAMETER_ENTRIES,
    PARAMETERS,
    Geometry,
    add_errors,
    read_json_object,
)
from ._lm import Status
from ._programs import Kept, kept
from ._solve import Solution


class Sensitivity(NamedTuple):
    """Jacobians with respect to the 22 error parameters (SI units: m or rad per m or rad)."""

    names: tuple  # the 22 parameter names
    pose: jax.Array  # (..., 6, 22)
    joints: jax.Array | None  # (..., 3, 3, 22)  d A_i / d p; None when not asked for
    solution: Solution  # the solve at the nominal parameters


def sensitivity(
    kind: str, x: ArrayLike, geometry: Geometry, *, joints: bool = True, solution: Solution | None = None
) -> Sensitivity:
    """Jacobian of the pose and of the spherical joint centres with respect to every error parameter.

    Args:
      kind: ``"fds"`` (``x`` is ``q``) or ``"ids"`` (``x`` is ``(z, psi, theta)``).
      x: ``(..., 3)`` configurations, one geometry for all (or broadcasting against them).
      geometry: the manipulator, with its current error set.
      joints: also the joints' Jacobian (``False``: the pose's only, faster).
      solution: the solve's result at ``x`` and ``geometry``, when the caller has it (then no solve).

    One solve, then the implicit derivative for all 22 parameters with one 3x3 inverse per
    configuration (:func:`rpsjax._tangents.parameter_tangents`).
    """
    problem = solve.problem(kind)
    sol = problem.solve(x, geometry) if solution is None else solution
    flat_x, flat_g, _, batch_shape, _ = batching.prepare(problem.known, x, geometry, None)
    flat = [_reshaped(a, (-1,) + a.shape[len(batch_shape) :]) for a in (sol.pose, sol.q, sol.lam)]
    converged = _reshaped(sol.converged, (-1, 1))  # 2-D: bucketed cuts the batch of leaves with two or more axes

    def blocks(pose, q, lam, converged, known, geometry):
        return _sensitivity_flat(problem, pose, q, lam, converged[:, 0], known, geometry, joints)

    if flat_x.shape[0] == 0:  # nothing to compile
        z = lambda *s: np.zeros((0,) + s, np.asarray(sol.pose).dtype)  # noqa: E731
        dpose, djoints = z(6, len(NAMES)), (z(9, len(NAMES)) if joints else None)
    else:
        dpose, djoints = batching.bucketed(
            blocks,
            flat_x.shape[0],
            *flat,
            converged,
            flat_x,
            flat_g,
            largest=SENSITIVITY_BLOCK if jax.default_backend() == "cpu" else None,
        )
    return Sensitivity(
        NAMES,
        _reshaped(dpose, batch_shape + (6, len(NAMES))),
        None if djoints is None else _reshaped(djoints, batch_shape + (3, 3, len(NAMES))),
        sol,
    )


#: Problems per sensitivity program on the CPU: its buffers then stay small enough (about 12 MB
#: at 4,096) to be reused from call to call instead of mapped afresh, and in cache, which makes
#: a large batch faster in such blocks than in one program.
SENSITIVITY_BLOCK = 4096


def _reshaped(a, shape):
    """``a.reshape(shape)``, in NumPy for a concrete array (an eager reshape of each new shape compiles)."""
    return a.reshape(shape) if isinstance(a, jax.core.Tracer) else batching.device_array(np.asarray(a).reshape(shape))


@kept(static_argnames=("problem", "joints"))
def _sensitivity_flat(problem, pose, q, lam, converged, known, geometry, joints=True):
    """(B, 6, 22) and (B, 3, 3, 22) (or None) Jacobians (:func:`rpsjax._tangents.parameter_tangents`)."""
    slots = problem.pose_unknowns  # the pose's entries in u (None: a known variable, held)
    kept = tuple(k for k in slots if k is not None)
    du, da = tangents.parameter_tangents(
        problem,
        problem.pack(pose, q, lam),
        converged,
        known,
        geometry,
        entries=tuple(PARAMETER_ENTRIES.tolist()),
        unknowns=kept,
        joints=joints,
    )  # (22, ., B)
    zero = jnp.zeros_like(du[:, 0])
    dpose = jnp.stack([zero if k is None else du[:, kept.index(k)] for k in slots], 1)  # (22, 6, B)
    return jnp.transpose(dpose, (2, 1, 0)), jnp.transpose(da, (2, 1, 0)).reshape(-1, 3, 3, len(NAMES)) if joints else None


# ---------------------------------------------------------------------------- tolerance specs


#: How a spec becomes the box of the worst cases and the ranking (recorded in reports).
BOX_RULE = (
    "worst cases and ranking use the box +-bound, or +-3 sigma where the spec gives a sigma; "
    "covariances use the std: sigma, or bound / sqrt(3)"
)


class ToleranceSpec(NamedTuple):
    """Per-parameter tolerances: ``bound`` (uniform within +-bound) or ``sigma`` (normal).

    Both are ``(22,)`` arrays in SI units; a parameter has one or the other (the other is 0),
    or neither (held at its value).
    """

    bound: np.ndarray
    sigma: np.ndarray

    @property
    def std(self) -> np.ndarray:
        """Standard deviation of each parameter's error: ``sigma``, or ``bound / sqrt(3)``."""
        return np.where(self.sigma > 0, self.sigma, self.bound / math.sqrt(3.0))

    @property
    def box(self) -> np.ndarray:
        """Half-width of the worst-case box: ``bound``, or 3 ``sigma`` for normal errors."""
        return np.where(self.bound > 0, self.bound, 3.0 * self.sigma)

    def scaled(self, factor: float) -> ToleranceSpec:
        """Every bound and sigma times ``factor``."""
        return ToleranceSpec(self.bound * factor, self.sigma * factor)

    def to_dict(self) -> dict:
        """The spec per parameter, as :func:`tolerance_spec` reads it (held parameters left out)."""
        out = {}
        for name, b, s in zip(NAMES, self.bound.tolist(), self.sigma.tolist()):
            if b > 0:
                out[name] = {"bound": b}
            elif s > 0:
                out[name] = {"sigma": s}
        return out


def tolerance_spec(data: dict) -> ToleranceSpec:
    """Parse ``{name: {"bound": b} | {"sigma": s}}``; a name is a parameter (``zeta_3``) or a
    field (``zeta``: every branch's parameter). SI units. Unknown names are a ValueError."""
    if not data:
        raise ValueError('the tolerance spec names no parameter; give at least one, e.g. {"zeta": {"bound": 1e-3}}')
    bound, sigma = np.zeros(len(NAMES)), np.zeros(len(NAMES))
    for key, entry in data.items():
        if key in NAMES:
            idx = [NAMES.index(key)]
        elif key in FIELDS:
            idx = [i for i, (f, _) in enumerate(PARAMETERS) if f == key]
        else:
            raise ValueError(f"unknown tolerance parameter {key!r}; expected a field {list(FIELDS)} or one of {list(NAMES)}")
        if not isinstance(entry, dict) or set(entry) - {"bound", "sigma"} or len(entry) != 1:
            raise ValueError(f'tolerance {key!r} must be {{"bound": number}} or {{"sigma": number}}, got {entry!r}')
        ((kind, value),) = entry.items()
        if not isinstance(value, (int, float)) or not value >= 0 or not math.isfinite(value):
            raise ValueError(f"tolerance {key!r}: {kind} must be a finite number >= 0, got {value!r}")
        for i in idx:
            (bound if kind == "bound" else sigma)[i] = value
            (sigma if kind == "bound" else bound)[i] = 0.0
    return ToleranceSpec(bound, sigma)


#: The paper's error box as a spec: every error parameter uniform within +-2.5 deg or +-1.3 mm.
PAPER_SPEC = ToleranceSpec(
    np.array([ERROR_LENGTH if f in LENGTH_FIELDS else ERROR_ANGLE for f, _ in PARAMETERS]), np.zeros(len(PARAMETERS))
)


def load_tolerance_spec(path: str) -> ToleranceSpec:
    """Read a tolerance spec (see :func:`tolerance_spec`) from a JSON file."""
    return read_json_object(path, tolerance_spec, "a JSON object of tolerances")


# ---------------------------------------------------------------------------- analyses


def first_order_covariance(jac, spec: ToleranceSpec):
    """``J diag(std^2) J^T`` for a Jacobian ``jac (..., k, 22)`` by the 22 parameters: ``(..., k, k)``
    (a NumPy array for a concrete ``jac``)."""
    xp = jnp if isinstance(jac, jax.core.Tracer) else np
    jac = xp.asarray(jac)
    return (jac * xp.asarray(spec.std, jac.dtype) ** 2) @ xp.swapaxes(jac, -1, -2)


def linear_covariance(sens: Sensitivity, spec: ToleranceSpec) -> tuple[jax.Array, jax.Array | None]:
    """First-order covariance of the pose ``(..., 6, 6)`` and of the joints ``(..., 9, 9)``
    (None when ``sens`` was computed with ``joints=False``)."""
    if sens.joints is None:
        return first_order_covariance(sens.pose, spec), None
    joints_flat = _reshaped(sens.joints, sens.joints.shape[:-3] + (9, len(NAMES)))
    return first_order_covariance(sens.pose, spec), first_order_covariance(joints_flat, spec)


def ranking(sens: Sensitivity, spec: ToleranceSpec) -> list[tuple[str, float, float]]:
    """Each parameter's first-order contribution to the joint metric at its tolerance box.

    ``sum_i |dA_i/dp_k| * box_k`` (m), one configuration (``sens`` unbatched). Returns
    ``[(name, contribution_m, sensitivity_per_unit)]`` sorted, largest first. Needs the
    joints' Jacobian (``sensitivity(..., joints=True)``, the default).
    """
    if sens.joints is None:
        raise ValueError("ranking needs the joints' Jacobian: compute the sensitivity with joints=True")
    per_unit = np.sum(np.linalg.norm(np.asarray(sens.joints), axis=-2), axis=-2)  # (22,)
    contrib = per_unit * spec.box
    order = np.argsort(-contrib)
    return [(NAMES[k], float(contrib[k]), float(per_unit[k])) for k in order]


def _displacement(pose, geometry, a0, delta):
    """The metric at poses ``(K, 6)`` of the geometry with errors ``delta (K, 22)``:
    ``sum_i |A_i - A_i0|`` (m) from the joints ``a0 (3, 3)``, ``(K,)``."""
    return kin.joint_displacement(kin.spherical_joints(pose, add_errors(geometry, delta)), a0)


def _metric(problem, x, geometry, a0, delta):
    """:func:`_displacement` at the solves with errors ``delta (K, 22)``, and their convergence."""
    sol = problem.solve(x, add_errors(geometry, delta))
    return _displacement(sol.pose, geometry, a0, delta), sol.converged


_metric_jit = Kept(_metric, static_argnames=("problem",))


def _metric_and_gradient(problem, x, geometry, a0, delta, pose, q, lam, converged):
    """The metric of :func:`_metric` and its gradient by ``delta`` ``(K, 22)``, given the solves
    (``pose, q, lam, converged`` of ``(K,)`` problems), from the adjoint of the reduced system.

    With ``v`` the reduced unknowns and ``r(v, delta) = 0`` the reduced equations, the metric's
    derivative is ``dm/ddelta - w^T dr/ddelta`` with ``(dr/dv)^T w = dm/dv`` (the implicit derivative,
    as the solve's JVP gives it): forward derivatives of closed forms at the solution, so no
    derivative passes through the solver's iterations. Where a solve did not converge, only the
    metric's explicit dependence on the geometry at the returned pose counts (as the solve's
    tangent is zero there).
    """
    vals = _displacement(pose, geometry, a0, delta)
    k = tuple(x[i] for i in range(3))

    def parts(w):  # one problem, w = (v, delta) (25,) -> (metric, the 3 reduced residuals)
        branch_factors = kin.branches(add_errors(geometry, w[3:]))
        v = tuple(w[i] for i in range(3))
        joints = jnp.stack([jnp.stack(jnp.broadcast_arrays(*a)) for a in problem.joint_centres(v, k, branch_factors)])
        m = kin.joint_displacement(joints, a0)
        return jnp.stack([m, *problem.reduced_residual(v, problem.residual_args(k, branch_factors))])

    v = problem.reduced_unknowns(problem.pack(pose, q, lam))
    jac = jax.vmap(jax.jacfwd(parts))(jnp.concatenate([v, delta], -1))  # (K, 4, 25)
    # w = (dr/dv)^-T dm/dv
    w = jnp.linalg.solve(jnp.swapaxes(jac[:, 1:, :3], -1, -2), jac[:, 0, :3, None])[..., 0]
    implicit = jac[:, 0, 3:] - jnp.einsum("kr,krd->kd", w, jac[:, 1:, 3:])
    explicit = jax.vmap(jax.jacfwd(lambda p, d: _displacement(p, geometry, a0, d), 1))(pose, delta)
    ok = converged & jnp.all(jnp.isfinite(implicit), -1)
    return vals, jnp.where(ok[:, None], implicit, explicit)


def _reference(problem, x, geometry):
    """The spherical joint centres of the geometry's own solution at ``x``."""
    return kin.spherical_joints(problem.solve(x, geometry).pose, geometry)


def displacement_metric(kind: str, x, geometry: Geometry):
    """The worst-case search's metric at one configuration ``x (3,)``, as a jitted function:
    parameter deltas ``(K, 22)`` -> (the summed joint displacement ``sum_i |A_i - A_i0|`` (m)
    from the geometry's own solution ``(K,)``, FDS/IDS convergence ``(K,)``)."""
    problem = solve.problem(kind)
    x = jnp.asarray(x)
    return functools.partial(_metric_jit, problem, x, geometry, _reference(problem, x, geometry))


_metric_and_gradient_jit = Kept(_metric_and_gradient, static_argnames=("problem",))


def displacement_gradient(kind: str, x, geometry: Geometry):
    """The worst-case search's metric with the gradient it ascends, as a function: parameter
    deltas ``(K, 22)`` -> (the metric of :func:`displacement_metric` ``(K,)``, its gradient by the
    deltas ``(K, 22)`` (m per m or rad), convergence ``(K,)``)."""
    problem = solve.problem(kind)
    x = np.asarray(x, jax.dtypes.canonicalize_dtype(np.float64))
    a0 = _reference(problem, x, geometry)

    def fn(delta):
        delta = batching.device_array(np.asarray(delta, x.dtype))
        sol = problem.solve(x, add_errors(geometry, delta))
        vals, grad = _metric_and_gradient_jit(problem, x, geometry, a0, delta, sol.pose, sol.q, sol.lam, sol.converged)
        return vals, grad, sol.converged

    return fn


class WorstCase(NamedTuple):
    first_order: float  # max of the linearised metric over the box (m)
    first_order_delta: np.ndarray  # (22,) the error set (deltas) attaining it
    nonlinear: float  # max of the true metric found by projected gradient ascent (m)
    nonlinear_delta: np.ndarray  # (22,)
    converged: bool  # every solve along the way converged


#: Random vertices the first-order search starts from, and its sign iterations.
FIRST_ORDER_STARTS, FIRST_ORDER_ITERATIONS = 256, 50


def worst_case(
    kind: str, x: ArrayLike, geometry: Geometry, spec: ToleranceSpec, *, starts: int = 16, steps: int = 100, seed: int = 0
) -> WorstCase:
    """Worst joint displacement within the tolerance box at one configuration ``x`` ``(3,)``.

    First order: the linearised metric ``sum_i |J_i delta|`` is convex, so its maximum over the
    box is at a vertex; sign iterations ``delta <- box * sign(grad)`` from many random vertices
    find it. Nonlinear: projected gradient ascent (optax Adam, then clipped to the box) on the
    true metric, from the first-order vertex and ``starts - 1`` random points, all as one batch.
    Each of the ``steps + 1`` steps solves the batch with the solver's own compiled program (the
    one that solved the nominal configuration) and runs one compiled ascent step.
    """
    problem, x, geometry = _one_configuration(kind, x, geometry, starts, steps)
    return _search(problem, x, geometry, spec, starts, steps, seed, _search_programs(problem, x, geometry, starts))


def _one_configuration(kind, x, geometry, starts, steps):
    """The problem, ``x (3,)`` and the geometry (float64 NumPy leaves) of a worst-case search,
    after a one-line ValueError for what it cannot search."""
    if not (isinstance(starts, (int, np.integer)) and starts >= 1 and isinstance(steps, (int, np.integer)) and steps >= 0):
        raise ValueError(f"starts must be an integer >= 1 and steps one >= 0, got starts={starts!r}, steps={steps!r}")
    problem = solve.problem(kind)
    x = np.asarray(x, jax.dtypes.canonicalize_dtype(np.float64))
    if x.shape != (3,) or not isinstance(geometry, Geometry) or geometry.batch_shape != ():
        raise ValueError(
            f"one configuration (3,) and one Geometry (batch shape ()) expected, got {problem.known} of shape "
            f"{x.shape} and {type(geometry).__name__} {getattr(geometry, 'batch_shape', '')}"
        )
    return problem, x, Geometry(**{f: np.asarray(getattr(geometry, f), x.dtype) for f in FIELDS})


def _search(problem, x, geometry, spec, starts, steps, seed, programs) -> WorstCase:
    """:func:`worst_case` with its two compiled programs (a future of them, :func:`_search_programs`)."""
    sens = _own_sensitivity(problem, x, geometry)
    lanes = batching.bucket_size(starts)
    box = batching.device_array(np.asarray(spec.box, x.dtype))
    search_start, ascent_step = programs.result()
    first, first_delta, carry, g = search_start(x, geometry, sens.solution.pose, box, sens.joints, np.uint32(seed))
    known = batching.device_array(np.broadcast_to(x, (lanes, 3)))
    for _ in range(steps + 1):
        pose, q, lam, status = solve.solve_batch(problem, known, g, None, solve.DEFAULT_MAX_STEPS)[:4]
        carry, g = ascent_step(x, geometry, carry, pose, q, lam, status)
    best_val, best_delta, ok = jax.device_get((carry.best_value, carry.best_delta, carry.all_converged))
    return WorstCase(float(first), np.asarray(first_delta), float(best_val), np.asarray(best_delta), bool(ok))


_PROGRAMS: dict = {}
_PROGRAMS_KEPT = 8  # shapes whose search programs are kept
_COMPILER = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="rpsjax-compile")


def _search_programs(problem, x, geometry: Geometry, starts: int):
    """A future of the search's compiled first-order search and ascent step for these shapes.

    They are compiled in a background thread, while the caller solves the nominal configuration
    and its sensitivities: one XLA compile does not fill a CPU's cores, two side by side fill
    more of them, and JAX's persistent cache, when on, serves the thread too. Kept for later searches of the same shapes (the last _PROGRAMS_KEPT shapes).
    """
    key = (problem, starts, x.dtype, tuple(getattr(geometry, f).shape for f in FIELDS))
    if key not in _PROGRAMS:
        if len(_PROGRAMS) >= _PROGRAMS_KEPT:
            del _PROGRAMS[next(iter(_PROGRAMS))]  # the oldest
        _PROGRAMS[key] = _COMPILER.submit(_compile_search, problem, x, geometry, starts, batching.bucket_size(starts))
    return _PROGRAMS[key]


def _compile_search(problem, x, geometry, starts, lanes):
    sd, f = jax.ShapeDtypeStruct, x.dtype
    lowered = _search_start.lower(
        problem, x, geometry, sd((6,), f), sd((len(NAMES),), f), sd((3, 3, len(NAMES)), f), sd((), np.uint32), starts, lanes
    )
    carry = lowered.out_info[2]
    step = _ascent_step.lower(
        problem, x, geometry, carry, sd((lanes, 6), f), sd((lanes, 3), f), sd((lanes, 3), f), sd((lanes,), np.int32)
    )
    return lowered.compile(), step.compile()


def _own_sensitivity(problem, x, geometry: Geometry) -> Sensitivity:
    """:func:`sensitivity` at one configuration ``x (3,)``, the geometry given per problem: its
    solve is then the compiled program of the worst-case search's solves."""
    one = Geometry(**{f: np.broadcast_to(np.asarray(getattr(geometry, f), x.dtype), (1, 3)) for f in FIELDS})
    sens = sensitivity(problem, x[None], one)
    first = lambda a: batching.device_array(np.asarray(a)[0])  # noqa: E731
    return Sensitivity(sens.names, first(sens.pose), first(sens.joints), Solution(*map(first, sens.solution)))


_ADAM = optax.adam(0.05)


class _Ascent(NamedTuple):
    """The worst-case ascent's state between its steps (``K`` starts, 22 parameters)."""

    box: jax.Array  # (22,) the tolerance box
    scale: jax.Array  # (22,) the units the ascent moves in: the box (1 where it is 0)
    a0: jax.Array  # (3, 3) the nominal spherical joints
    step: jax.Array  # () int32, steps taken
    z: jax.Array  # (K, 22) the starts' errors in units of the box
    adam: Any  # optax's state
    best_value: jax.Array  # () the largest metric so far
    best_delta: jax.Array  # (22,) its errors
    all_converged: jax.Array  # () bool, every solve since the first step converged


def _lanes(geometry: Geometry, delta, lanes: int) -> Geometry:
    """The geometry with errors ``delta (K, 22)`` added, leaves ``(lanes, 3)`` (padded with lane 0)."""
    delta = jnp.concatenate([delta, jnp.broadcast_to(delta[:1], (lanes - delta.shape[0],) + delta.shape[1:])])
    g = add_errors(geometry, delta)
    return Geometry(**{f: jnp.broadcast_to(getattr(g, f), (lanes, 3)) for f in FIELDS})


@kept(static_argnames=("problem", "starts", "lanes"))
def _search_start(problem, x, geometry, pose, box, jac, seed, starts, lanes):
    """The first-order search and the ascent's start: ``pose (6,)`` the geometry's own solution,
    ``jac (3, 3, 22)`` its joints' sensitivity. Returns the first-order maximum and its vertex,
    the ascent's state and the geometries of its first solves."""
    key = jax.random.PRNGKey(seed)

    def lin(delta):  # (K, 22) -> (K,)
        return jnp.sum(kin.safe_norm(jnp.einsum("irk,nk->nir", jac, delta)), -1)

    k1, k2 = jax.random.split(key)
    delta = box * jnp.sign(jax.random.normal(k1, (FIRST_ORDER_STARTS, box.size)))
    sign_step = lambda _, d: box * jnp.where(jax.grad(lambda d: jnp.sum(lin(d)))(d) >= 0, 1.0, -1.0)  # noqa: E731
    delta = jax.lax.fori_loop(0, FIRST_ORDER_ITERATIONS, sign_step, delta)
    values = lin(delta)
    first_delta = delta[jnp.argmax(values)]

    d = jnp.concatenate([first_delta[None], box * jax.random.uniform(k2, (starts - 1, box.size), minval=-1, maxval=1)])
    scale = jnp.where(box > 0, box, 1.0)  # optimise in units of the box, so every parameter moves alike
    z = d / scale
    a0 = kin.spherical_joints(pose, geometry)
    carry = _Ascent(
        box,
        scale,
        a0,
        jnp.asarray(0, jnp.int32),
        z,
        _ADAM.init(z),
        jnp.asarray(-jnp.inf, x.dtype),
        z[0] * scale,
        jnp.asarray(True),
    )
    return jnp.max(values), first_delta, carry, _lanes(geometry, d, lanes)


@kept(static_argnames=("problem",))
def _ascent_step(problem, x, geometry, carry, pose, q, lam, status):
    """One step of the ascent: the metric and its gradient at ``z`` from the solves there
    (``(lanes,)`` problems), the best point so far (the start points, step 0, do not count), then
    the projected Adam step. Returns the state and the geometries of the next solves."""
    s: _Ascent = carry
    lanes, k = pose.shape[0], s.z.shape[0]
    pose, q, lam, converged = (a[:k] for a in (pose, q, lam, status == Status.CONVERGED))
    delta = s.z * s.scale
    vals, grad = _metric_and_gradient(problem, x, geometry, s.a0, delta, pose, q, lam, converged)
    counts = s.step > 0
    best = jnp.argmax(jnp.where(converged, vals, -jnp.inf))
    better = counts & converged[best] & (vals[best] > s.best_value)
    with jax.numpy_dtype_promotion("standard"):  # optax raises a float to its int32 step count
        updates, adam = _ADAM.update(-grad * s.scale, s.adam)  # minus the summed metric's gradient, by z
    z = jnp.where(s.box > 0, jnp.clip(optax.apply_updates(s.z, updates), -1.0, 1.0), 0.0)
    s = s._replace(
        step=s.step + 1,
        z=z,
        adam=adam,
        best_value=jnp.where(better, vals[best], s.best_value),
        best_delta=jnp.where(better, delta[best], s.best_delta),
        all_converged=s.all_converged & (~counts | jnp.all(converged)),
    )
    return s, _lanes(geometry, z * s.scale, lanes)


def report(kind: str, x, geometry: Geometry, spec: ToleranceSpec, *, starts: int = 16, steps: int = 100) -> dict:
    """Everything the tolerance analysis says at one configuration, JSON-ready."""
    problem, x, geometry = _one_configuration(kind, x, geometry, starts, steps)
    programs = _search_programs(problem, x, geometry, starts)  # compiled while the sensitivities are
    sens = _own_sensitivity(problem, x, geometry)
    cov_pose, cov_joints = linear_covariance(sens, spec)
    worst = _search(problem, x, geometry, spec, starts, steps, 0, programs)
    return {
        "kind": kind,
        "input": np.asarray(x).tolist(),
        "converged": bool(sens.solution.converged),
        "pose": np.asarray(sens.solution.pose).tolist(),
        "pose_std": np.sqrt(np.diag(np.asarray(cov_pose))).tolist(),
        "pose_covariance": np.asarray(cov_pose).tolist(),
        "joint_std": np.sqrt(np.diag(np.asarray(cov_joints))).reshape(3, 3).tolist(),
        "box_rule": BOX_RULE,
        "box_half_width": {n: float(b) for n, b in zip(NAMES, spec.box) if b > 0},
        "ranking": [{"parameter": n, "contribution_m": c, "per_unit": u} for n, c, u in ranking(sens, spec)],
        "worst_case": {
            "first_order_m": worst.first_order,
            "first_order_errors": dict(zip(NAMES, worst.first_order_delta.tolist())),
            "nonlinear_m": worst.nonlinear,
            "nonlinear_errors": dict(zip(NAMES, worst.nonlinear_delta.tolist())),
            "all_solves_converged": worst.converged,
        },
    }
