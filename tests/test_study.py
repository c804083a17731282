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


def test_the_paper_s_conclusions_are_reproduced(quick):
    """The paper's claims (its Sec. 3) hold on the study's curves, and the summary says so."""
    out, res = quick
    concl = res["conclusions"]
    v = concl["verdicts"]
    assert v["largest"] and v["significant"] and v["symmetric"] and v["not_monotone"]
    assert v["gamma_zeta"] != "not alike" and v["kappa_beta"] != "not alike"
    assert concl["ranked"][0].rsplit("_", 1)[0] in ("gamma", "zeta") and concl["increases_when_zeroed"]
    text = (out / "summary.md").read_text()
    assert text.count("**confirmed**") == 3 and "**Confirmed**" in text and "not confirmed" not in text


def test_each_verdict_turns_when_its_curves_break_the_claim(quick):
    """study.conclusions on copies of the curves edited to break one claim at a time: that
    verdict turns and the others stay."""
    _, res = quick
    curves = res["curves"]
    base = study.conclusions(curves)["verdicts"]

    def verdicts(field, fn, branches=(0, 1, 2)):  # the Case 1 curves of ``field`` edited by ``fn``
        edited = {
            sw: ({**v, "metric": fn(v["metric"])} if sw.case == 1 and sw.field == field and sw.branch in branches else v)
            for sw, v in curves.items()
        }
        got = study.conclusions(edited)["verdicts"]
        return {k for k in got if got[k] != base[k]}, got

    def case1(field):
        return next(v["metric"] for sw, v in curves.items() if (sw.case, sw.field, sw.branch) == (1, field, 2))

    kappa, angles_low = case1("kappa"), min(np.max(case1(f)) for f in ("kappa", "beta", "alpha"))
    assert verdicts("zeta", lambda m: 0.5 * angles_low * m / np.max(m)) == (
        {"largest", "gamma_zeta"},
        {**base, "largest": False, "gamma_zeta": "not alike"},
    )
    assert verdicts("r_b", lambda m: 1.01 * angles_low * m / np.max(m))[0] == {"significant"}  # above the lowest angle only
    assert verdicts("beta", lambda m: m + 1e-9, branches=(0,))[0] == {"symmetric"}
    peak = np.max(np.abs(kappa))
    for off, word in ((0.5e-3, "identical"), (0.5 * (1e-3 + study.ALIKE), "alike"), (2 * study.ALIKE, "not alike")):
        assert verdicts("beta", lambda m: kappa + off * peak)[1]["kappa_beta"] == word
    # Case 2: every curve lowest at zero error (zeroing an error never raises the metric).
    flat = {sw: ({**v, "metric": np.abs(v["values"])} if sw.case == 2 else v) for sw, v in curves.items()}
    got = study.conclusions(flat)
    assert got["increases_when_zeroed"] == [] and not got["verdicts"]["not_monotone"]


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
            from rpsjax import _kinematics as kin

            qc = study.CASE1_Q if sw.case == 1 else study.CASE2_Q
            g = rpsjax.Geometry.nominal()
            ref = nominal_refs[sw.case] = np.asarray(kin.spherical_joints(rpsjax.fds(np.asarray(qc), g).pose, g))
        fd = (np.linalg.norm(a_p[sl] - ref, axis=-1).sum(-1) - np.linalg.norm(a_m[sl] - ref, axis=-1).sum(-1)) / (2 * h[sl])
        smooth = np.abs(v["values"]) > 0.05 * np.max(np.abs(v["values"])) if sw.case == 1 else np.ones(41, bool)
        rel = np.abs(v["slope"][smooth] - fd[smooth]) / np.maximum(np.abs(fd[smooth]), 1e-3 * np.max(np.abs(fd)))
        assert np.max(rel) <= 1e-5, (sw.name, np.max(rel))
        checked += 1
    assert checked == len(sweeps) == 38
