"""The paper's parametric study (§3): Fig. 3 accuracy tests and the Case 1 / Case 2 sweeps.

Every sweep point of both cases is one problem of a single batched FDS, solved once with a
forward-mode tangent (implicit differentiation) that gives the slope of each curve.
"""

from __future__ import annotations

import dataclasses
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from . import kinematics as kin
from .geometry import FIELDS, LENGTH_FIELDS, Geometry, paper_case2
from .files import write_text
from .solve import fds, ids, ids_ideal

#: The swept parameters in the paper's order, with the label used in figures and CSV.
SWEPT = (("zeta", "zeta"), ("kappa", "kappa"), ("gamma", "gamma"), ("alpha", "d_alpha"),
         ("beta", "d_beta"), ("r_p", "d_r_p"), ("r_b", "d_r_b"))
ANGLE_RANGE = math.radians(2.5)  # +-2.5 deg
LENGTH_RANGE = 1.3e-3  # +-1.3 mm
CASE1_Q = (1.956, 1.956, 1.956)
CASE2_Q = (1.778, 2.159, 1.956)
#: Sampling box of the Fig. 3 tests (the paper does not state its own).
BOX = {"z": (1.6, 2.1), "psi_deg": (-15.0, 15.0), "theta_deg": (-15.0, 15.0)}
PAPER_FIG3 = {
    "a": {"mean": 2.21e-9, "min": 1.65e-10, "max": 1.32e-8, "range": 1.31e-8},
    "b": {"mean": 6.06e-9, "min": None, "max": None, "range": 1.22e-7},
}


@dataclasses.dataclass(frozen=True)
class Sweep:
    """One curve: parameter ``field`` of branch ``branch`` (0-based) swept in ``case``."""

    case: int
    branch: int
    field: str
    label: str

    @property
    def is_length(self) -> bool:
        return self.field in LENGTH_FIELDS

    @property
    def name(self) -> str:
        return f"{self.label}_{self.branch + 1}"


def sweeps(case: int) -> list[Sweep]:
    """The curves of a case: every parameter of every branch; branch 1's frame-fixing
    ``d alpha, d beta`` and its ``d r_p, d r_b`` are N/A in Case 2, as in the paper."""
    out = []
    for b in range(3):
        for field, label in SWEPT:
            if case == 2 and b == 0 and field in ("alpha", "beta", "r_p", "r_b"):
                continue
            out.append(Sweep(case, b, field, label))
    return out


def sweep_values(sweep: Sweep, points: int) -> np.ndarray:
    """Swept error values (rad or m), symmetric about zero."""
    span = LENGTH_RANGE if sweep.is_length else ANGLE_RANGE
    return np.linspace(-span, span, points)


def _case_geometry(case: int) -> Geometry:
    return Geometry.nominal() if case == 1 else paper_case2()


def _rows(all_sweeps, points):
    """Problem rows: each sweep's points, then each sweep's current (nominal) value."""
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
    return (np.asarray(q), {f: np.asarray(v) for f, v in base.items()}, np.asarray(mask), np.asarray(s))


@jax.jit
def _solve_rows(q, base, mask, s):
    """Joints A (M, 3, 3), their derivative dA/ds (M, 3, 3), and the solve status (M,)."""
    nominal = Geometry.nominal()

    def joints(s):
        fields = {
            f: jnp.where(mask[:, i], getattr(nominal, f) + s[:, None], base[f]) for i, f in enumerate(FIELDS)
        }
        g = Geometry(**fields)
        sol = fds(q, g)
        return kin.spherical_joints(sol.pose, g), sol.status

    (a, status), (da, _) = jax.jvp(joints, (s,), (jnp.ones_like(s),))
    return a, da, status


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
    all_sweeps = sweeps(1) + sweeps(2)
    q, base, mask, s = _rows(all_sweeps, points)
    a, da, status = (np.asarray(x) for x in _solve_rows(q, base, mask, s))
    nominal = Geometry.nominal()
    refs = {c: np.asarray(kin.spherical_joints(fds(jnp.asarray(qc), nominal).pose, nominal))
            for c, qc in ((1, CASE1_Q), (2, CASE2_Q))}
    n = len(all_sweeps) * points
    out = {}
    for k, sw in enumerate(all_sweeps):
        sl = slice(k * points, (k + 1) * points)
        ref = refs[sw.case]
        metric, slope = _metric_and_slope(a[sl], da[sl], ref)
        s0, a0, da0 = s[n + k], a[n + k], da[n + k]
        pred = np.linalg.norm(a0 + da0 * (s[sl] - s0)[:, None, None] - ref, axis=-1).sum(-1)
        out[sw] = dict(values=s[sl], metric=metric, slope=slope, prediction=pred, current=s0,
                       converged=bool(np.all(status[sl] == 0) and status[n + k] == 0))
    return out


def accuracy_tests(samples: int = 1000, seed: int = 0) -> dict:
    """Fig. 3: (a) extended IDS (errors zero, LM from a crude start) vs the closed form;
    (b) extended IDS -> extended FDS round trip. Errors per sample in metres."""
    rng = np.random.default_rng(seed)
    task = np.stack([
        rng.uniform(*BOX["z"], samples),
        np.deg2rad(rng.uniform(*BOX["psi_deg"], samples)),
        np.deg2rad(rng.uniform(*BOX["theta_deg"], samples)),
    ], -1)
    g = Geometry.nominal()
    exact = ids_ideal(task, g)
    # A crude start (x = y = phi = 0) so that the LM has work to do, as it has with errors.
    crude = np.concatenate([np.zeros((samples, 2)), task, np.zeros((samples, 1))], -1)
    ext = ids(task, g, start=crude)
    back = fds(ext.q, g)
    joints = lambda sol: kin.spherical_joints(sol.pose, g)  # noqa: E731
    err_a = np.asarray(kin.joint_displacement(joints(ext), joints(exact)))
    err_b = np.asarray(kin.joint_displacement(joints(back), joints(ext)))
    return dict(task=task, a=err_a, b=err_b,
                converged_a=int(np.sum(ext.converged)), converged_b=int(np.sum(back.converged)),
                iterations_a=np.asarray(ext.iterations), iterations_b=np.asarray(back.iterations))


def stats(err) -> dict:
    return dict(mean=float(np.mean(err)), min=float(np.min(err)), max=float(np.max(err)),
                range=float(np.max(err) - np.min(err)))


def conclusions(curves: dict) -> dict:
    """The numbers that decide the paper's conclusions."""
    c1 = {sw: v for sw, v in curves.items() if sw.case == 1}
    peak = {sw.name: float(np.max(v["metric"])) for sw, v in c1.items() if sw.branch == 2}
    ranked = sorted(peak, key=peak.get, reverse=True)

    def curve(label, branch=2, case=1):
        return next(v["metric"] for sw, v in curves.items() if (sw.case, sw.branch, sw.label) == (case, branch, label))

    def alike(a, b):
        ca, cb = curve(a), curve(b)
        return float(np.max(np.abs(ca - cb)) / np.max(np.abs(ca)))

    symmetry = max(float(np.max(np.abs(curve(lbl, b) - curve(lbl, 2)))) for _, lbl in SWEPT for b in (0, 1))
    case2 = {}
    for sw, v in curves.items():
        if sw.case != 2:
            continue
        zero = int(np.argmin(np.abs(v["values"])))
        at_zero = float(v["metric"][zero])
        at_current = float(np.interp(v["current"], v["values"], v["metric"]))
        best = int(np.argmin(v["metric"]))
        case2[sw.name] = dict(current=v["current"], at_current=at_current, at_zero=at_zero,
                              argmin=float(v["values"][best]), minimum=float(v["metric"][best]))
    return dict(peak=peak, ranked=ranked, gamma_vs_zeta=alike("gamma", "zeta"),
                kappa_vs_d_beta=alike("kappa", "d_beta"), symmetry=symmetry, case2=case2)


def run_study(out: str = "figures", quick: bool = False) -> dict:
    """Run the whole study and write figures, CSVs and ``summary.md`` into ``out``."""
    from . import plots

    import os

    os.makedirs(out, exist_ok=True)
    t0 = time.perf_counter()
    samples, points = (200, 41) if quick else (1000, 201)
    acc = accuracy_tests(samples)
    t_acc = time.perf_counter() - t0
    curves = parametric_sweeps(points)
    t_sweep = time.perf_counter() - t0 - t_acc
    concl = conclusions(curves)
    plots.write_study(out, acc, curves)
    elapsed = time.perf_counter() - t0
    write_summary(os.path.join(out, "summary.md"), acc, curves, concl, elapsed, t_acc, t_sweep)
    print(f"rpsjax study: wrote {out}/ in {elapsed:.1f} s (compile included)")
    return dict(accuracy=acc, curves=curves, conclusions=concl, seconds=elapsed)


def _fmt(x):
    return "n/a" if x is None else f"{x:.3g}"


def _display(sw: Sweep, x):
    return x * 1e3 if sw.is_length else math.degrees(x)


def write_summary(path, acc, curves, concl, elapsed, t_acc, t_sweep) -> None:
    lines = ["# rpsjax study: the paper's parametric study, reproduced", ""]
    lines += [f"Run time {elapsed:.1f} s, compile included (accuracy tests {t_acc:.1f} s, sweeps {t_sweep:.1f} s).", ""]
    lines += ["## Fig. 3: solver accuracy", ""]
    lines += [f"Sampling box: z in [{BOX['z'][0]}, {BOX['z'][1]}] m, psi and theta in "
              f"[{BOX['psi_deg'][0]:g}, {BOX['psi_deg'][1]:g}] deg, uniform, {len(acc['a'])} samples, seed 0. "
              "Metric: sum over branches of |A_i - A_i_ref| (m). (a) extended IDS, errors zero, started "
              "from x = y = phi = 0, against the closed-form ideal IDS; (b) extended IDS -> extended FDS.", ""]
    lines += ["| test | | mean | min | max | range | converged |", "|---|---|---|---|---|---|---|"]
    for key, conv in (("a", acc["converged_a"]), ("b", acc["converged_b"])):
        st, paper = stats(acc[key]), PAPER_FIG3[key]
        lines.append(f"| 3({key}) | rpsjax | {_fmt(st['mean'])} | {_fmt(st['min'])} | {_fmt(st['max'])} | {_fmt(st['range'])} | {conv}/{len(acc[key])} |")
        lines.append(f"| 3({key}) | paper | {_fmt(paper['mean'])} | {_fmt(paper['min'])} | {_fmt(paper['max'])} | {_fmt(paper['range'])} | |")
    lines += ["", "## Case 1 (all q = 1.956 m, errors zero but the one swept)", ""]
    lines += ["Peak metric over the sweep (+-2.5 deg or +-1.3 mm), branch 3:", "",
              "| parameter | peak (mm) |", "|---|---|"]
    for name in concl["ranked"]:
        lines.append(f"| {name} | {concl['peak'][name] * 1e3:.3f} |")
    top2 = {n.rsplit("_", 1)[0] for n in concl["ranked"][:2]}
    lines += ["", "Paper's claims, checked:", ""]
    lines.append(f"- gamma and zeta cause the largest deviation: **{'confirmed' if top2 == {'gamma', 'zeta'} else 'not confirmed'}** "
                 f"(the two largest peaks are {', '.join(concl['ranked'][:2])}).")
    sig = [n for n in concl["ranked"] if n.rsplit("_", 1)[0] in ("kappa", "d_beta", "d_alpha")]
    lines.append("- kappa, d beta, d alpha are significant: peaks " +
                 ", ".join(f"{n} {concl['peak'][n] * 1e3:.2f} mm" for n in sig) +
                 " (against the 1.3 mm length tolerance's "
                 + ", ".join(f"{n} {concl['peak'][n] * 1e3:.2f} mm" for n in concl["ranked"] if n.startswith("d_r")) + ").")
    for pair, key in (("gamma and zeta", "gamma_vs_zeta"), ("kappa and d beta", "kappa_vs_d_beta")):
        d = concl[key]
        verdict = ("identical to plot accuracy" if d < 1e-3 else
                   "alike on a plot but not identical" if d < 0.05 else "not alike")
        lines.append(f"- {pair} look alike: the curves differ by at most {d:.2e} of their peak, "
                     f"**{verdict}** (threshold for 'alike': 5% of the peak).")
    lines.append(f"- branches 1, 2 and 3 give identical curves: largest difference {concl['symmetry']:.2e} m: "
                 f"**{'confirmed' if concl['symmetry'] <= 1e-12 else 'not confirmed'}**.")
    lines += ["", "## Case 2 (q = 1.778, 2.159, 1.956 m, the paper's error set, one parameter replaced)", ""]
    lines += ["| parameter | paper's value | metric there (mm) | metric at 0 (mm) | minimum at | minimum (mm) |",
              "|---|---|---|---|---|---|"]
    worse = []
    for sw, v in curves.items():
        if sw.case != 2:
            continue
        c = concl["case2"][sw.name]
        unit = "mm" if sw.is_length else "deg"
        lines.append(f"| {sw.name} | {_display(sw, c['current']):.2f} {unit} | {c['at_current'] * 1e3:.3f} | "
                     f"{c['at_zero'] * 1e3:.3f} | {_display(sw, c['argmin']):.2f} {unit} | {c['minimum'] * 1e3:.3f} |")
        if c["at_zero"] > c["at_current"]:
            worse.append(sw.name)
    lines += ["", "Paper's claim: reducing one error does not necessarily reduce the total error. "
              f"**{'Confirmed' if worse else 'Not confirmed'}**: setting "
              f"{', '.join(worse) if worse else 'no parameter'} to zero, the others held, *increases* the metric "
              "(metric at 0 above the metric at the paper's value).", ""]
    write_text(path, "\n".join(lines) + "\n")
