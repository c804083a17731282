"""Text reports: formatting only (the numbers and verdicts come from the modules that compute them)."""

from __future__ import annotations

import math

from .study import ALIKE, BOX, PAPER_FIG3, Sweep, stats


def _fmt(x):
    return "n/a" if x is None else f"{x:.3g}"


def _display(sw: Sweep, x):
    return x * 1e3 if sw.is_length else math.degrees(x)


def _word(ok: bool) -> str:
    return "confirmed" if ok else "not confirmed"


def study_summary(acc, curves, concl) -> str:
    """``summary.md``: the Fig. 3 statistics, the Case 1 peaks, the Case 2 table and the
    verdicts of :func:`conclusions`, formatted (nothing decided here)."""
    v = concl["verdicts"]
    lines = ["# rpsjax study: the paper's parametric study, reproduced", ""]
    lines += ["## Fig. 3: solver accuracy", ""]
    lines += [
        f"Sampling box: z in [{BOX['z'][0]}, {BOX['z'][1]}] m, psi and theta in "
        f"[{BOX['psi_deg'][0]:g}, {BOX['psi_deg'][1]:g}] deg, uniform, {len(acc['a'])} samples, seed 0. "
        "Metric: sum over branches of |A_i - A_i_ref| (m). (a) extended IDS, errors zero, started "
        "from x = y = phi = 0, against the closed-form ideal IDS; (b) extended IDS -> extended FDS.",
        "",
    ]
    lines += ["| test | | mean (m) | min (m) | max (m) | range (m) | converged |", "|---|---|---|---|---|---|---|"]
    for key, conv in (("a", acc["converged_a"]), ("b", acc["converged_b"])):
        st, paper = stats(acc[key]), PAPER_FIG3[key]
        lines.append(
            f"| 3({key}) | rpsjax | {_fmt(st['mean'])} | {_fmt(st['min'])} | {_fmt(st['max'])} | {_fmt(st['range'])} | {conv}/{len(acc[key])} |"
        )
        lines.append(
            f"| 3({key}) | paper | {_fmt(paper['mean'])} | {_fmt(paper['min'])} | {_fmt(paper['max'])} | {_fmt(paper['range'])} | |"
        )
    lines += ["", "## Case 1 (all q = 1.956 m, errors zero but the one swept)", ""]
    lines += ["Peak metric over the sweep (+-2.5 deg or +-1.3 mm), branch 3:", "", "| parameter | peak (mm) |", "|---|---|"]
    for name in concl["ranked"]:
        lines.append(f"| {name} | {concl['peak'][name] * 1e3:.3f} |")
    peak = concl["peak"]

    def named(fields):
        return ", ".join(f"{n} {peak[n] * 1e3:.2f} mm" for n in concl["ranked"] if n.rsplit("_", 1)[0] in fields)

    lines += ["", "Paper's claims, checked:", ""]
    lines.append(
        f"- gamma and zeta cause the largest deviation: **{_word(v['largest'])}** "
        f"(the two largest peaks are {', '.join(concl['ranked'][:2])})."
    )
    lines.append(
        f"- the kappa, beta and alpha errors are significant: **{_word(v['significant'])}**: peaks "
        f"{named(('kappa', 'beta', 'alpha'))}, against {named(('r_p', 'r_b'))} for the 1.3 mm length errors."
    )
    for pair, key, d in (
        ("gamma and zeta", "gamma_zeta", concl["gamma_vs_zeta"]),
        ("kappa and beta", "kappa_beta", concl["kappa_vs_beta"]),
    ):
        lines.append(
            f"- {pair} look alike: the curves differ by at most {d:.2e} of their peak: **{v[key]}** "
            f"(identical: below 1e-3 of the peak; alike: below {ALIKE:.0%})."
        )
    lines.append(
        f"- branches 1, 2 and 3 give identical curves: largest difference {concl['symmetry']:.2e} m: **{_word(v['symmetric'])}**."
    )
    lines += ["", "## Case 2 (q = 1.778, 2.159, 1.956 m, the paper's error set, one error replaced)", ""]
    lines += [
        "| error | paper's value | metric there (mm) | metric at 0 (mm) | minimum at | minimum (mm) |",
        "|---|---|---|---|---|---|",
    ]
    for sw in curves:
        if sw.case != 2:
            continue
        c = concl["case2"][sw.name]
        unit = "mm" if sw.is_length else "deg"
        lines.append(
            f"| {sw.name} | {_display(sw, c['current']):.2f} {unit} | {c['at_current'] * 1e3:.3f} | "
            f"{c['at_zero'] * 1e3:.3f} | {_display(sw, c['argmin']):.2f} {unit} | {c['minimum'] * 1e3:.3f} |"
        )
    worse = concl["increases_when_zeroed"]
    lines += [
        "",
        "Paper's claim: reducing one error does not necessarily reduce the total error. "
        f"**{_word(v['not_monotone']).capitalize()}**: setting "
        f"{', '.join(worse) if worse else 'no error'} to zero, the others held, *increases* the metric "
        "(metric at 0 above the metric at the paper's value).",
        "",
    ]
    return "\n".join(lines) + "\n"
