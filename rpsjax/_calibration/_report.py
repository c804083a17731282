"""JSON and Markdown reports of a calibration and of an identifiability analysis."""

from __future__ import annotations

import numpy as np

from ._calibrate import Calibration, rms_by_group
from ._identifiability import Identifiability, undetermined
from ._model import is_angle


def identifiability_report(ident: Identifiability) -> dict:
    """JSON-ready summary of an :class:`Identifiability`."""
    return {
        "parameters": list(ident.names),
        "rank": ident.rank,
        "rank_threshold_relative": ident.threshold,
        "length_scale_m_per_rad": ident.length,
        "column_scaling": "lengths in m; angles times length_scale_m_per_rad (rows: angles times it too)",
        "singular_values": ident.singular_values.tolist(),
        "identifiable": list(ident.identifiable),
        "not_identifiable_combinations": [[{"parameter": n, "coefficient": c} for n, c in d] for d in ident.null_directions],
        "indices": ident.indices,
    }


def report(result: Calibration, index: int | None = None, ids=None) -> dict:
    """JSON-ready summary of one calibration (``index`` into a batch; None for an unbatched one).
    Rows (``outlier_rows``) are data rows counted from 1; ``ids`` (one per measurement, e.g. the
    input's id column) are listed beside them as ``outlier_ids``."""
    pick = (lambda a: np.asarray(a)) if index is None else (lambda a: np.asarray(a)[index])  # noqa: E731
    params, std, start, cov = pick(result.parameters), pick(result.std), pick(result.start), pick(result.covariance)
    units = ["rad" if is_angle(n) else "m" for n in result.names]
    over, combos = undetermined(std, cov, result.box, result.names)
    with_prior = bool(np.any(result.prior_std > 0))
    share = lambda sd, ps: float(1.0 - (sd / ps) ** 2) if ps > 0 else None  # noqa: E731
    return {
        "status": int(pick(result.status)),
        "iterations": int(pick(result.iterations)),
        "measurements": int(pick(result.reachable).size),
        "usable_measurements": int(np.sum(pick(result.reachable))),
        "outlier_rows": (np.flatnonzero(pick(result.outliers)) + 1).tolist(),
        "outlier_ids": None if ids is None else [ids[i] for i in np.flatnonzero(pick(result.outliers))],
        "loss": "robust (Huber's, or as asked)" if bool(pick(result.robust)) else "linear",
        "prior": (
            "a Gaussian around the nominal, std per parameter in prior_std (the spec's sigma, or bound / sqrt(3)): "
            "a maximum a posteriori fit; from_data is the share of the prior's variance the data removed"
            if with_prior
            else None
        ),
        "rms_before": _rms_dict(pick(result.rms_before)),
        "rms_after": _rms_dict(pick(result.rms_after)),
        "rms_after_other_rows": _rms_dict(
            rms_by_group(
                pick(result.residuals)[None], (pick(result.reachable) & ~pick(result.outliers))[None], result.measurement
            )[0]
        ),
        "parameters": [
            {
                "name": n,
                "unit": u,
                "value": float(v),
                "start": float(s0),
                "change": float(v - s0),
                "std": float(sd) if f else None,
                "free": bool(f),
                "prior_std": float(ps) if ps > 0 else None,
                "box": float(bx) if bx > 0 else None,
                "from_data": share(sd, ps) if f else None,
            }
            for n, u, v, s0, sd, f, ps, bx in zip(
                result.names, units, params, start, std, result.free, result.prior_std, result.box
            )
        ],
        "undetermined_parameters": over,
        "undetermined_combinations": combos,
        "identifiability": identifiability_report(result.identifiability),
    }


def _rms_dict(rms) -> dict:
    """``{"position_m", "angle_rad"}`` from an RMS pair ``(2,)`` (None where not a number)."""
    return {"position_m": _nan_none(rms[0]), "angle_rad": _nan_none(rms[1])}


def _nan_none(x):
    return None if not np.isfinite(x) else float(x)


def _summary(rep: dict) -> list:
    """The status line and the prior."""
    lines = [
        f"Status {rep['status']} ({'converged' if rep['status'] == 0 else 'not converged'}) after "
        f"{rep['iterations']} iterations; {rep['usable_measurements']} of {rep['measurements']} measurements used; "
        f"{rep['loss']} loss"
        + (
            f"; {len(rep['outlier_rows'])} outlier(s), data rows from 1: "
            + ", ".join(
                f"{r}" + (f" ({i})" if rep["outlier_ids"] else "")
                for r, i in zip(rep["outlier_rows"], rep["outlier_ids"] or rep["outlier_rows"])
            )
            if rep["outlier_rows"]
            else ""
        )
        + ".",
        "",
    ]
    lines += [f"Prior: {rep['prior']}." if rep["prior"] else "No prior: a plain least-squares fit.", ""]
    return lines


def _warning(rep: dict) -> list:
    """What the measurements do not determine, when something is not."""
    lines: list[str] = []
    if not (rep["undetermined_parameters"] or rep["undetermined_combinations"]):
        return lines
    lines += [
        "## Warning: what these measurements do not determine",
        "",
        "Standard deviation above the tolerance box "
        + ("of the prior" if rep["prior"] else "(the paper's error box)")
        + ": "
        + (", ".join(rep["undetermined_parameters"]) or "no single parameter")
        + ". Combinations:",
        "",
    ]
    for cmb in rep["undetermined_combinations"]:
        lines.append(
            f"- std {cmb['std_in_boxes']:.3g} boxes: "
            + " ".join(f"{t['coefficient']:+.2f} {t['parameter']}" for t in cmb["terms"])
        )
    lines += [
        "",
        "Do not rely on these values (commanding the machine with them may make it worse): plan "
        "configurations with `rpsjax design-calibration`, measure more, or give a prior (`--prior`).",
        "",
    ]
    return lines


def _residuals(rep: dict) -> list:
    """The RMS residuals before and after."""
    lines = [
        "| RMS residual component | before | after |",
        "|---|---|---|",
        f"| position (mm) | {rep['rms_before']['position_m'] * 1e3:.4g} | {rep['rms_after']['position_m'] * 1e3:.4g} |",
    ]
    if rep["rms_before"]["angle_rad"] is not None:
        lines.append(f"| angle (mrad) | {rep['rms_before']['angle_rad'] * 1e3:.4g} | {rep['rms_after']['angle_rad'] * 1e3:.4g} |")
    other = rep["rms_after_other_rows"]
    if rep["outlier_rows"] and other["position_m"] is not None:
        lines += [
            "",
            f"Without the outlier rows, after: position {other['position_m'] * 1e3:.4g} mm"
            + (f", angle {other['angle_rad'] * 1e3:.4g} mrad" if other["angle_rad"] is not None else "")
            + ".",
        ]
    return lines


def _parameters(rep: dict) -> list:
    """The parameter table."""
    lines = [
        "",
        "## Parameters",
        "",
        "Values in mm and mrad (absolute values for r_b, r_p, alpha, beta; errors for zeta, kappa, gamma, dq); "
        "held parameters kept their starting values. From data: the share of the prior's variance the "
        "measurements removed (0 %: the value is the prior's).",
        "",
        "| parameter | value | start | change | std | prior std | from data | |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for p in rep["parameters"]:
        f = 1e3
        num = lambda x, fmt=".4g": "" if x is None else format(x * f, fmt)  # noqa: E731
        share = "" if p["from_data"] is None else f"{100 * p['from_data']:.0f} %"
        lines.append(
            f"| {p['name']} | {p['value'] * f:.6g} | {p['start'] * f:.6g} | {p['change'] * f:.4g} | {num(p['std'])} | "
            f"{num(p['prior_std'])} | {share} | {'identified' if p['free'] else 'held'} |"
        )
    return lines


def _identifiability(rep: dict) -> list:
    """The rank and the undetermined combinations of the data alone."""
    ident = rep["identifiability"]
    lines = [
        "",
        "## Identifiability at the measured configurations (the data alone)",
        "",
        f"Rank {ident['rank']} of {len(ident['parameters'])} (singular values above "
        f"{ident['rank_threshold_relative']:g} of the largest; {ident['column_scaling']}, "
        f"{ident['length_scale_m_per_rad']:g} m/rad). Observability: "
        + ", ".join(f"{k} {v:.4g}" for k, v in ident["indices"].items())
        + ".",
        "",
    ]
    if ident["not_identifiable_combinations"]:
        lines += ["Combinations the measurements do not determine (scaled units, largest first):", ""]
        for d in ident["not_identifiable_combinations"]:
            lines.append(
                "- " + " ".join(f"{c['coefficient']:+.3f} {c['parameter']}" for c in d[:8]) + (" ..." if len(d) > 8 else "")
            )
    return lines


def report_markdown(rep: dict) -> str:
    """``report.md`` from :func:`report`'s dictionary."""
    lines = ["# rpsjax calibration report", ""]
    for section in (_summary, _warning, _residuals, _parameters, _identifiability):
        lines += section(rep)
    return "\n".join(lines) + "\n"
