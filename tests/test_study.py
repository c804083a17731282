"""The paper's study: slopes against finite differences, branch symmetry, files written."""

import os

import numpy as np
import pytest

from rpsjax import plots, study


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("study")
    return out, plots.run_study(str(out), quick=True, verbose=False)


def test_writes_figures_csv_and_summary(quick):
    out, res = quick
    names = set(os.listdir(out))
    stems = ["fig3_accuracy", *(f"fig4_case1_branch{b}" for b in (1, 2, 3)), *(f"fig6_case2_branch{b}" for b in (1, 2, 3))]
    expected = {f"{s}.{e}" for s in stems for e in ("png", "csv")} | {"fig5a_case2_configuration.png", "summary.md"}
    assert names == expected
    assert sorted(os.path.basename(f) for f in res["files"]) == sorted(expected)
    assert all(v["converged"] for v in res["curves"].values())
    # Units in every CSV header, the API's names (alpha_3, not d_alpha_3).
    header = (out / "fig4_case1_branch3.csv").read_text().splitlines()[0].split(",")
    assert "alpha_3_error_deg" in header and "r_p_3_error_mm" in header and "alpha_3_slope_m_per_rad" in header
    assert not any(h.startswith("d_") for h in header)


def test_fig3_accuracy_is_float64_exact(quick):
    """The paper reports 2.21e-9 m and 6.06e-9 m mean errors; float64 must reach 1e-13 m."""
    _, res = quick
    acc = res["accuracy"]
    assert acc["converged_a"] == acc["converged_b"] == len(acc["task"])
    assert np.mean(acc["a"]) < 1e-13 and np.max(acc["a"]) < 1e-12
    assert np.mean(acc["b"]) < 1e-13 and np.max(acc["b"]) < 1e-12


def test_verdicts_follow_from_the_curves(quick):
    """Each verdict recomputed here from the curves, and the paper's claims reproduced."""
    out, res = quick
    concl, curves = res["conclusions"], res["curves"]
    v = concl["verdicts"]
    c1 = {sw.name: vals["metric"] for sw, vals in curves.items() if sw.case == 1}
    peaks = {n: float(np.max(m)) for n, m in c1.items() if n.endswith("_3")}
    top2 = sorted(peaks, key=peaks.get)[-2:]
    assert v["largest"] == ({n[:-2] for n in top2} == {"gamma", "zeta"})
    assert v["significant"] == (min(peaks[f"{f}_3"] for f in ("kappa", "beta", "alpha")) > max(peaks["r_p_3"], peaks["r_b_3"]))
    for key, (a, b) in (("gamma_zeta", ("gamma_3", "zeta_3")), ("kappa_beta", ("kappa_3", "beta_3"))):
        d = np.max(np.abs(c1[a] - c1[b])) / np.max(c1[a])
        assert v[key] == ("identical" if d < 1e-3 else "alike" if d < study.ALIKE else "not alike")
    spread = max(np.max(np.abs(c1[f"{f}_{b}"] - c1[f"{f}_3"])) for f in study.SWEPT for b in (1, 2))
    assert v["symmetric"] == (spread <= 1e-12)
    raised = []
    for sw, vals in curves.items():
        if sw.case == 2:
            at_zero = vals["metric"][np.argmin(np.abs(vals["values"]))]
            if at_zero > np.interp(vals["current"], vals["values"], vals["metric"]):
                raised.append(sw.name)
    assert concl["increases_when_zeroed"] == raised and v["not_monotone"] == bool(raised)
    # The paper's conclusions (its Sec. 3), as rpsjax must reproduce them.
    assert v["largest"] and v["significant"] and v["symmetric"] and v["not_monotone"]
    assert v["gamma_zeta"] != "not alike" and v["kappa_beta"] != "not alike"
    text = (out / "summary.md").read_text()
    assert text.count("**confirmed**") == 3 and "**Confirmed**" in text and "not confirmed" not in text


def test_rerun_rewrites_identical_bytes(quick, tmp_path):
    """No timings or versions in the files: a second run gives the same bytes."""
    out, _ = quick
    plots.run_study(str(tmp_path), quick=True, verbose=False)
    for name in os.listdir(out):
        assert (out / name).read_bytes() == (tmp_path / name).read_bytes(), name


def test_slopes_match_finite_differences_of_the_curves(quick):
    _, res = quick
    q, base, mask, s = study.sweep_rows(study.sweeps(1) + study.sweeps(2), 41)
    nominal_refs = {}
    h = np.where(np.isin(np.argmax(mask.reshape(len(s), -1), 1) // 3, [0, 1, 7]), 1e-8, 1e-7)  # lengths: smaller step
    a_p = np.asarray(study.solve_sweep_rows(q, base, mask, s + h)[0])
    a_m = np.asarray(study.solve_sweep_rows(q, base, mask, s - h)[0])
    sweeps = study.sweeps(1) + study.sweeps(2)
    checked = 0
    for k, sw in enumerate(sweeps):
        v = res["curves"][sw]
        ref = nominal_refs.setdefault(sw.case, None)
        sl = slice(k * 41, (k + 1) * 41)
        if ref is None:
            # The reference joints: the metric at the swept value equals sum |A - A_ref|.
            import rpsjax
            from rpsjax import kinematics as kin

            qc = study.CASE1_Q if sw.case == 1 else study.CASE2_Q
            g = rpsjax.Geometry.nominal()
            ref = nominal_refs[sw.case] = np.asarray(kin.spherical_joints(rpsjax.fds(np.asarray(qc), g).pose, g))
        fd = (np.linalg.norm(a_p[sl] - ref, axis=-1).sum(-1) - np.linalg.norm(a_m[sl] - ref, axis=-1).sum(-1)) / (2 * h[sl])
        smooth = np.abs(v["values"]) > 0.05 * np.max(np.abs(v["values"])) if sw.case == 1 else np.ones(41, bool)
        rel = np.abs(v["slope"][smooth] - fd[smooth]) / np.maximum(np.abs(fd[smooth]), 1e-3 * np.max(np.abs(fd)))
        assert np.max(rel) <= 1e-5, (sw.name, np.max(rel))
        checked += 1
    assert checked == len(sweeps) == 38
