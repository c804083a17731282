"""The paper's parametric study (§3): Fig. 3 accuracy tests and the Case 1 / Case 2 sweeps.

Every sweep point of both cases is one problem of a single batched FDS, solved once with a
forward-mode tangent (implicit differentiation) that gives the slope of each curve.
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from . import _kinematics as kin
from ._geometry import ERROR_ANGLE, ERROR_LENGTH, FIELDS, LENGTH_FIELDS, WORKSPACE_TILT_DEG, WORKSPACE_Z, Geometry, paper_case2
from ._programs import jit
from ._solve import fds, ids, ids_ideal

#: The swept parameters in the paper's order. A sweep varies the *error* of the field (for the
#: absolute fields ``alpha, beta, r_p, r_b``: the offset from the nominal value), named as the
#: tolerance parameters are (``alpha_3``).
SWEPT = ("zeta", "kappa", "gamma", "alpha", "beta", "r_p", "r_b")
CASE1_Q = (1.956, 1.956, 1.956)
CASE2_Q = (1.778, 2.159, 1.956)
#: Branch 1's errors that the paper's Case 2 does not sweep (N/A in its error table).
CASE2_NOT_SWEPT = ("alpha", "beta", "r_p", "r_b")
#: A pair of curves "looks alike" when they differ by less than this fraction of the peak.
ALIKE = 0.05
#: Sampling box of the Fig. 3 tests (the paper does not state its own).
BOX = {
    "z": WORKSPACE_Z,
    "psi_deg": (-WORKSPACE_TILT_DEG, WORKSPACE_TILT_DEG),
    "theta_deg": (-WORKSPACE_TILT_DEG, WORKSPACE_TILT_DEG),
}
PAPER_FIG3: dict[str, dict[str, float | None]] = {
    "a": {"mean": 2.21e-9, "min": 1.65e-10, "max": 1.32e-8, "range": 1.31e-8},
    "b": {"mean": 6.06e-9, "min": None, "max": None, "range": 1.22e-7},
}


@dataclasses.dataclass(frozen=True)
class Sweep:
    """One curve: the error of ``field`` of branch ``branch`` (0-based) swept in ``case``."""

    case: int
    branch: int
    field: str

    @property
    def is_length(self) -> bool:
        return self.field in LENGTH_FIELDS

    @property
    def name(self) -> str:
        return f"{self.field}_{self.branch + 1}"


def sweeps(case: int) -> list[Sweep]:
    """The curves of a case: every parameter of every branch; branch 1's frame-fixing
    ``alpha, beta`` and its ``r_p, r_b`` errors are N/A in Case 2, as in the paper."""
    out = []
    for b in range(3):
        for field in SWEPT:
            if case == 2 and b == 0 and field in CASE2_NOT_SWEPT:
                continue
            out.append(Sweep(case, b, field))
    return out


def sweep_values(sweep: Sweep, points: int) -> np.ndarray:
    """Swept error values (rad or m), symmetric about zero."""
    span = ERROR_LENGTH if sweep.is_length else ERROR_ANGLE
    return np.linspace(-span, span, points)


def _case_geometry(case: int) -> Geometry:
    return Geometry.nominal() if case == 1 else paper_case2()


def sweep_rows(all_sweeps, points):
    """Problem rows: each sweep's points, then each sweep's current value, then the references
    of Case 1 and Case 2 (the nominal manipulator at their ``q``) and Case 2 itself (the paper's
    error set, for Fig. 5a), nothing swept in these three: ``q (M, 3)``, the geometries' fields
    ``(M, 3)``, the swept entry's mask ``(M, 8, 3)`` and its value ``s (M,)`` (m or rad from nominal)."""
    nominal = Geometry.nominal()
    q, base, mask, s = [], {f: [] for f in FIELDS}, [], []
    for with_points in (True, False):
        for sw in all_sweeps:
            g = _case_geometry(sw.case)
            current = float(getattr(g, sw.field)[sw.branch] - getattr(nominal, sw.field)[sw.branch])
            vals = sweep_values(sw, points) if with_points else np.array([current])
            for v in vals:
                q.append(CASE1_Q if sw.case == 1 else CASE2_Q)
                for f in FIELDS:
                    base[f].append(np.asarray(getattr(g, f)))
                m = np.zeros((len(FIELDS), 3), bool)
                m[FIELDS.index(sw.field), sw.branch] = True
                mask.append(m)
                s.append(v)
    for qc, g in ((CASE1_Q, nominal), (CASE2_Q, nominal), (CASE2_Q, paper_case2())):  # solved with the sweeps:
        q.append(qc)  # one compiled solve fewer
        for f in FIELDS:
            base[f].append(np.asarray(getattr(g, f)))
        mask.append(np.zeros((len(FIELDS), 3), bool))
        s.append(0.0)
    return (np.asarray(q), {f: np.asarray(v) for f, v in base.items()}, np.asarray(mask), np.asarray(s))


@jit
def solve_sweep_rows(q, base, mask, s):
    """Joints A (M, 3, 3), their derivative dA/ds (M, 3, 3), the solve status (M,) and the pose (M, 6)."""
    nominal = Geometry.nominal()

    def joints(s):
        fields = {f: jnp.where(mask[:, i], getattr(nominal, f) + s[:, None], base[f]) for i, f in enumerate(FIELDS)}
        g = Geometry(**fields)
        sol = fds(q, g)
        return kin.spherical_joints(sol.pose, g), (sol.status, sol.pose)

    a, da, (status, pose) = jax.jvp(joints, (s,), (jnp.ones_like(s),), has_aux=True)
    return a, da, status, pose


def _metric_and_slope(a, da, a_ref):
    """The metric ``sum_i |A_i - A_ref_i|`` and its derivative along ``dA``; 0 slope where |.| = 0."""
    diff = a - a_ref
    dist = np.linalg.norm(diff, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        unit = np.where(dist[..., None] > 0, diff / dist[..., None], 0.0)
    return dist.sum(-1), np.sum(unit * da, axis=(-1, -2))


def parametric_sweeps(points: int = 201) -> dict:
    """Solve both cases' sweeps. Returns per-sweep arrays of values, metric, slope, prediction.

    The reference of each case is the ideal FDS (nominal geometry) at the same ``q``; the
    first-order prediction moves the joints linearly from the current value:
    ``A(s) ~ A(s0) + dA/ds (s - s0)``, then takes the metric.
    """
    return _sweeps_and_case2(points)[0]


def _sweeps_and_case2(points):
    """:func:`parametric_sweeps`, and Case 2's solution (``pose (6,)``, ``joints (3, 3)``), solved with them."""
    all_sweeps = sweeps(1) + sweeps(2)
    q, base, mask, s = sweep_rows(all_sweeps, points)
    a, da, status, pose = (np.asarray(x) for x in solve_sweep_rows(q, base, mask, s))
    refs = {1: a[-3], 2: a[-2]}  # the nominal manipulator's joints at each case's q
    n = len(all_sweeps) * points
    out = {}
    for k, sw in enumerate(all_sweeps):
        sl = slice(k * points, (k + 1) * points)
        ref = refs[sw.case]
        metric, slope = _metric_and_slope(a[sl], da[sl], ref)
        s0, a0, da0 = s[n + k], a[n + k], da[n + k]
        pred = np.linalg.norm(a0 + da0 * (s[sl] - s0)[:, None, None] - ref, axis=-1).sum(-1)
        out[sw] = dict(
            values=s[sl],
            metric=metric,
            slope=slope,
            prediction=pred,
            current=s0,
            converged=bool(np.all(status[sl] == 0) and status[n + k] == 0),
        )
    return out, dict(pose=pose[-1], joints=a[-1])


@jit
def _displacement(pose, pose_ref, geometry):
    """The joint metric between two poses ``(N, 6)`` of one geometry ``(N,)`` (m)."""
    return kin.joint_displacement(kin.spherical_joints(pose, geometry), kin.spherical_joints(pose_ref, geometry))


def accuracy_tests(samples: int = 1000, seed: int = 0) -> dict:
    """Fig. 3: (a) extended IDS (errors zero, LM from a crude start) vs the closed form;
    (b) extended IDS -> extended FDS round trip. Errors per sample in metres."""
    rng = np.random.default_rng(seed)
    task = np.stack(
        [
            rng.uniform(*BOX["z"], samples),
            np.deg2rad(rng.uniform(*BOX["psi_deg"], samples)),
            np.deg2rad(rng.uniform(*BOX["theta_deg"], samples)),
        ],
        -1,
    )
    g = Geometry.nominal()
    exact = ids_ideal(task, g)
    # A crude start (x = y = phi = 0) so that the LM has work to do, as it has with errors.
    crude = np.concatenate([np.zeros((samples, 2)), task, np.zeros((samples, 1))], -1)
    ext = ids(task, g, start=crude)
    back = fds(ext.q, g)
    err_a = np.asarray(_displacement(ext.pose, exact.pose, g))
    err_b = np.asarray(_displacement(back.pose, ext.pose, g))
    return dict(
        task=task,
        a=err_a,
        b=err_b,
        converged_a=int(np.sum(ext.converged)),
        converged_b=int(np.sum(back.converged)),
        iterations_a=np.asarray(ext.iterations),
        iterations_b=np.asarray(back.iterations),
    )


def stats(err) -> dict:
    return dict(mean=float(np.mean(err)), min=float(np.min(err)), max=float(np.max(err)), range=float(np.max(err) - np.min(err)))


def _alike(d: float) -> str:
    """The verdict on two curves that differ by ``d`` of their peak."""
    return "identical" if d < 1e-3 else "alike" if d < ALIKE else "not alike"


def conclusions(curves: dict) -> dict:
    """The numbers that decide the paper's conclusions, and the verdict on each claim.

    ``verdicts``: ``largest`` (gamma and zeta give the two largest Case 1 peaks), ``significant``
    (kappa, beta and alpha peak above every length error), ``gamma_zeta`` and ``kappa_beta``
    (``"identical"`` below 1e-3 of the peak, ``"alike"`` below :data:`ALIKE`, else ``"not
    alike"``), ``symmetric`` (the three branches' curves agree to 1e-12 m), ``not_monotone``
    (zeroing one Case 2 error, the others held, raises the metric for some parameter; those
    are listed in ``increases_when_zeroed``).
    """
    c1 = {sw: v for sw, v in curves.items() if sw.case == 1}
    peak = {sw.name: float(np.max(v["metric"])) for sw, v in c1.items() if sw.branch == 2}
    ranked = sorted(peak, key=lambda name: peak[name], reverse=True)

    def curve(field, branch=2):
        return next(v["metric"] for sw, v in c1.items() if (sw.branch, sw.field) == (branch, field))

    def differ(a, b):
        ca, cb = curve(a), curve(b)
        return float(np.max(np.abs(ca - cb)) / np.max(np.abs(ca)))

    symmetry = max(float(np.max(np.abs(curve(f, b) - curve(f, 2)))) for f in SWEPT for b in (0, 1))
    case2 = {}
    for sw, v in curves.items():
        if sw.case != 2:
            continue
        zero = int(np.argmin(np.abs(v["values"])))
        at_zero = float(v["metric"][zero])
        at_current = float(np.interp(v["current"], v["values"], v["metric"]))
        best = int(np.argmin(v["metric"]))
        case2[sw.name] = dict(
            current=v["current"],
            at_current=at_current,
            at_zero=at_zero,
            argmin=float(v["values"][best]),
            minimum=float(v["metric"][best]),
        )
    lengths = [peak[n] for n in peak if n.rsplit("_", 1)[0] in ("r_p", "r_b")]
    angles = [peak[n] for n in peak if n.rsplit("_", 1)[0] in ("kappa", "beta", "alpha")]
    increases = [n for n, c in case2.items() if c["at_zero"] > c["at_current"]]
    gamma_zeta, kappa_beta = differ("gamma", "zeta"), differ("kappa", "beta")
    verdicts = dict(
        largest={n.rsplit("_", 1)[0] for n in ranked[:2]} == {"gamma", "zeta"},
        significant=min(angles) > max(lengths),
        gamma_zeta=_alike(gamma_zeta),
        kappa_beta=_alike(kappa_beta),
        symmetric=symmetry <= 1e-12,
        not_monotone=bool(increases),
    )
    return dict(
        peak=peak,
        ranked=ranked,
        gamma_vs_zeta=gamma_zeta,
        kappa_vs_beta=kappa_beta,
        symmetry=symmetry,
        case2=case2,
        increases_when_zeroed=increases,
        verdicts=verdicts,
    )


def compute(quick: bool = False, verbose: bool = True) -> dict:
    """Run the whole study: the Fig. 3 accuracy tests, both cases' sweeps and the verdicts.

    ``quick``: 200 poses and 41 points per curve instead of 1000 and 201. With ``verbose``,
    one line per stage on stderr. Returns ``accuracy``, ``curves``, ``conclusions``, ``case2``
    (Case 2's solution, ``pose`` and ``joints``, for Fig. 5a) and ``seconds`` (per stage, compile
    included). Files: :func:`rpsjax.plots.run_study`.
    """
    import sys

    def say(text):
        if verbose:
            print(f"rpsjax study: {text}", file=sys.stderr, flush=True)

    samples, points = (200, 41) if quick else (1000, 201)
    seconds = {}
    t0 = time.perf_counter()
    say(f"Fig. 3 accuracy tests, {samples} poses (compiling the solvers first) ...")
    acc = accuracy_tests(samples)
    seconds["accuracy"] = time.perf_counter() - t0
    n_curves = len(sweeps(1) + sweeps(2))
    say(f"  {seconds['accuracy']:.1f} s; Case 1 and Case 2 sweeps, {n_curves} curves x {points} points ...")
    t1 = time.perf_counter()
    curves, case2 = _sweeps_and_case2(points)
    concl = conclusions(curves)
    seconds["sweeps"] = time.perf_counter() - t1
    say(f"  {seconds['sweeps']:.1f} s")
    return dict(accuracy=acc, curves=curves, conclusions=concl, case2=case2, seconds=seconds)
