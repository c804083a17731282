"""The paper's study: slopes against finite differences, branch symmetry, files written."""

import os

import numpy as np
import pytest

from rpsjax import study


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("study")
    return out, study.run_study(str(out), quick=True)


def test_writes_figures_csv_and_summary(quick):
    out, res = quick
    names = set(os.listdir(out))
    for stem in ["fig3_accuracy", *(f"fig4_case1_branch{b}" for b in (1, 2, 3)), *(f"fig6_case2_branch{b}" for b in (1, 2, 3))]:
        assert f"{stem}.png" in names and f"{stem}.csv" in names
    assert "fig5a_case2_configuration.png" in names
    text = (out / "summary.md").read_text()
    assert "2.21e-09" in text and "Confirmed" in text or "Not confirmed" in text
    assert all(v["converged"] for v in res["curves"].values())


def test_case1_branches_are_identical(quick):
    _, res = quick
    assert res["conclusions"]["symmetry"] <= 1e-12


def test_slopes_match_finite_differences_of_the_curves(quick):
    _, res = quick
    q, base, mask, s = study._rows(study.sweeps(1) + study.sweeps(2), 41)
    nominal_refs = {}
    h = np.where(np.isin(np.argmax(mask.reshape(len(s), -1), 1) // 3, [0, 1, 7]), 1e-8, 1e-7)  # lengths: smaller step
    a_p, _, _ = (np.asarray(x) for x in study._solve_rows(q, base, mask, s + h))
    a_m, _, _ = (np.asarray(x) for x in study._solve_rows(q, base, mask, s - h))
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
    assert checked == 38
