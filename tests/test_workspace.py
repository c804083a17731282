"""Joint limits and the workspace against references written here in NumPy and scipy: the ideal
manipulator's IDS solved from its loop constraints, margins computed by hand at the level
platform, the legs' distance by brute force, and a singularity's determinant by central
differences."""

import json

import jax
import numpy as np
import pytest
from scipy.optimize import fsolve

import rpsjax
from rpsjax.cli import main

NOMINAL = rpsjax.Geometry.nominal()
R_B, R_P = 1.0, 0.5  # the nominal manipulator: ideal legs, branches at 0, 120, 240 deg
ANGLES = np.radians([0.0, 120.0, 240.0])


def _rotation(psi, theta, phi):
    c, s = np.cos, np.sin
    rx = np.array([[1, 0, 0], [0, c(psi), -s(psi)], [0, s(psi), c(psi)]])
    ry = np.array([[c(theta), 0, s(theta)], [0, 1, 0], [-s(theta), 0, c(theta)]])
    rz = np.array([[c(phi), -s(phi), 0], [s(phi), c(phi), 0], [0, 0, 1]])
    return ry @ rx @ rz


def _ideal_legs(task):
    """The ideal IDS in NumPy: each platform joint in the vertical plane of its leg,
    ``n_i . A_i = 0``, solved for ``(x, y, phi)`` by scipy; then the leg lengths."""
    z, psi, theta = task
    a = R_P * np.stack([np.cos(ANGLES), np.sin(ANGLES), np.zeros(3)], -1)
    b = R_B * np.stack([np.cos(ANGLES), np.sin(ANGLES), np.zeros(3)], -1)
    n = np.stack([-np.sin(ANGLES), np.cos(ANGLES), np.zeros(3)], -1)

    def joints(v):
        return np.array([v[0], v[1], z]) + a @ _rotation(psi, theta, v[2]).T

    v, info, ok, _ = fsolve(lambda v: np.sum(n * joints(v), -1), np.zeros(3), xtol=1e-12, full_output=True)
    assert np.max(np.abs(info["fvec"])) < 1e-12, info["fvec"]
    return np.linalg.norm(joints(v) - b, axis=-1)


def test_limits_read_and_write_json_and_reject_bad_values_naming_the_key(tmp_path):
    lim = rpsjax.Limits(q_min=1.6, q_max=[2.3, 2.3, 2.4], cone=0.5, leg_diameter=0.04)
    path = tmp_path / "limits.json"
    lim.to_json(path)
    back = rpsjax.Limits.from_json(path)
    assert back.to_dict() == lim.to_dict() and json.loads(path.read_text())["units"]["cone"] == "rad"
    for data, needle in (
        ({"q_min": 2.0, "q_max": 1.9}, "'q_min' must be below 'q_max'"),
        ({"cone": -0.1}, "'cone' must be finite and not negative"),
        ({"q_max": [1, 2]}, "'q_max' must be 3 numbers"),
        ({"stroke": 1}, "unknown limits key(s) ['stroke']"),
    ):
        with pytest.raises(ValueError, match=None) as e:
            rpsjax.Limits.from_dict(data)
        assert needle in str(e.value) and "\n" not in str(e.value)


def test_margins_at_the_level_platform_are_the_hand_computed_ones():
    """Level at height h: each leg runs from r_b to r_p radially and h up, in its vertical plane:
    length sqrt((r_b - r_p)^2 + h^2), revolute angle atan2(h, r_p - r_b), leaning
    atan((r_b - r_p) / h) from the platform normal; the legs' distance by brute force."""
    h = 1.9
    sol = rpsjax.ids(np.array([h, 0.0, 0.0]), NOMINAL)
    lim = rpsjax.Limits(q_min=1.5, q_max=2.2, lam_min=1.0, lam_max=2.5, cone=0.4, leg_diameter=0.03)
    c = rpsjax.check_limits(sol, NOMINAL, lim)
    length, lam, lean = np.hypot(R_B - R_P, h), np.arctan2(h, R_P - R_B), np.arctan((R_B - R_P) / h)
    t = np.linspace(0, 1, 20001)[:, None]
    a = np.stack([R_P * np.cos(ANGLES), R_P * np.sin(ANGLES), np.full(3, h)], -1)
    b = np.stack([R_B * np.cos(ANGLES), R_B * np.sin(ANGLES), np.zeros(3)], -1)
    seg = [b[i] + t * (a[i] - b[i]) for i in range(3)]
    gaps = [np.min(np.linalg.norm(seg[i][::50, None] - seg[j][None, ::50], axis=-1)) for i, j in ((0, 1), (1, 2), (2, 0))]
    expected = np.concatenate(
        [
            np.full(3, length - 1.5),
            np.full(3, 2.2 - length),
            np.full(3, lam - 1.0),
            np.full(3, 2.5 - lam),
            np.full(3, 0.4 - lean),
            np.array(gaps) - 0.03,
        ]
    )
    np.testing.assert_allclose(np.asarray(c.margins), expected, rtol=0, atol=1e-5)  # the brute force's grid: 2.5e-3 / 50
    np.testing.assert_allclose(np.asarray(c.margins)[:15], expected[:15], rtol=0, atol=1e-12)
    assert c.names[int(c.binding)] == lim.names()[int(np.argmin(expected))]
    assert bool(c.inside) == bool(np.all(expected > 0))
    # Tilted: the cone's margin about the platform normal T e_z, from the pose in NumPy.
    sol = rpsjax.ids(np.array([h, 0.2, -0.3]), NOMINAL)
    x, y, z, psi, theta, phi = np.asarray(sol.pose)
    rot = _rotation(psi, theta, phi)
    a = np.array([x, y, z]) + np.stack([R_P * np.cos(ANGLES), R_P * np.sin(ANGLES), np.zeros(3)], -1) @ rot.T
    leg = a - b
    lean = np.arccos(leg @ rot[:, 2] / np.linalg.norm(leg, axis=-1))
    np.testing.assert_allclose(np.asarray(rpsjax.check_limits(sol, NOMINAL, lim).margins)[12:15], 0.4 - lean, rtol=0, atol=1e-12)


def test_the_reachable_set_is_the_one_the_ideal_ids_and_the_strokes_give():
    z, psi, theta = [1.7, 1.9, 2.1], np.radians(np.linspace(-30, 30, 7)), np.radians(np.linspace(-30, 30, 7))
    lim = rpsjax.Limits(q_min=1.65, q_max=2.15)
    w = rpsjax.workspace(NOMINAL, lim, z, psi, theta)
    legs = np.array([_ideal_legs(t) for t in w.tasks])
    margin = np.minimum(legs - 1.65, 2.15 - legs).min(-1)
    clear = np.abs(margin) > 1e-9
    assert 0.2 < np.mean(margin > 0) < 0.8  # a set with both kinds of point
    np.testing.assert_array_equal(w.reachable[clear], (margin > 0)[clear])
    cell = 0.2 * np.radians(10) ** 2
    assert w.volume == pytest.approx(cell * np.sum(margin > 0), rel=0, abs=1e-12)


def test_a_singularity_it_finds_is_where_the_legs_jacobian_changes_sign():
    """Along the level line psi = 0, tilting in theta: the point of least direct inverse
    condition number is where det(dq / d(z, psi, theta)), by central differences of the NumPy
    IDS, changes sign; far from it the determinant keeps its sign."""
    theta = np.radians(np.linspace(0, 80, 81))
    w = rpsjax.workspace(NOMINAL, rpsjax.Limits(), [2.0], [0.0], theta)
    k = int(np.argmin(w.direct))
    assert 5 < k < 75 and w.direct[k] < 0.05 * np.median(w.direct)

    def det(t, h=1e-6):
        cols = [(_ideal_legs(t + h * e) - _ideal_legs(t - h * e)) / (2 * h) for e in np.eye(3)]
        return np.linalg.det(np.stack(cols, -1))

    d = [det(np.array([2.0, 0.0, theta[i]])) for i in (0, k - 2, k + 2)]
    assert np.sign(d[1]) != np.sign(d[2]) and np.sign(d[0]) == np.sign(d[1]), d


def test_longer_strokes_add_the_volume_a_finite_difference_predicts():
    """A sampled manipulator (errors in every parameter) with strokes [1.7, Q]: moving q_max by +d
    adds the points whose only failing margins are q_max ones short by less than d (exactly), and
    a volume the central difference of V(Q) over +-h predicts, within 4 sd of the grid counts
    (the slab counts taken as Poisson)."""
    from rpsjax.testing import random_errors

    g = jax.tree_util.tree_map(lambda a: a[0], random_errors(np.random.default_rng(5), 1))
    axes = (np.linspace(1.7, 2.1, 9), np.radians(np.linspace(-30, 30, 61)), np.radians(np.linspace(-30, 30, 61)))
    q_max, d, h = 2.05, 0.005, 0.02
    w = {s: rpsjax.workspace(g, rpsjax.Limits(q_min=1.7, q_max=q_max + s), *axes) for s in (0.0, d, -h, h)}
    margins = np.asarray(w[0.0].limits.margins)
    shifted = margins + d * np.array([name.startswith("q_max") for name in w[0.0].limits.names])
    converged = np.asarray(w[0.0].solution.converged)
    np.testing.assert_array_equal(w[d].reachable, converged & np.all(shifted > 0, -1))
    cell = w[0.0].volume / w[0.0].reachable.sum()
    added, wide = (w[d].volume - w[0.0].volume) / cell, (w[h].volume - w[-h].volume) / cell  # point counts
    assert added > 100  # the slab holds enough points for the band below to mean something
    assert abs(added - d / (2 * h) * wide) < 4 * np.sqrt(added + (d / (2 * h)) ** 2 * wide)


def test_the_command_writes_the_workspace_files(tmp_path, capsys):
    limits = tmp_path / "limits.json"
    limits.write_text(json.dumps({"q_min": 1.65, "q_max": 2.15}))
    out = tmp_path / "ws"
    assert (
        main(["workspace", "--limits", str(limits), "--grid", "1.7:2.1:3,-30:30:7,-30:30:7", "--degrees", "--out", str(out)]) == 0
    )
    summary = json.loads((out / "workspace.json").read_text())
    rows = (out / "workspace.csv").read_text().splitlines()
    assert rows[0].startswith("z_m,psi_rad,theta_rad,status,reachable,binding_limit") and len(rows) == 1 + 147
    assert summary["reachable_points"] == sum(r.split(",")[4] == "1" for r in rows[1:]) and (out / "workspace.png").exists()
    assert "m rad^2" in summary["units"]["volume"]
    capsys.readouterr()
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"q_min": "short"}))
    assert main(["workspace", "--limits", str(bad), "--grid", "1.7:2.1:3,-30:30:7,-30:30:7", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bad.json" in err[0] and "'q_min'" in err[0], err


def test_the_share_of_manufactured_machines_that_reach_a_point_is_the_closed_form_one():
    """Errors in dq alone, uniform within +-b, and a stroke limit q_max: a machine commanded by
    its own IDS needs q_i = q_nominal_i - dq_i, within the stroke with probability
    clip((b - q_nominal_i + q_max) / 2b, 0, 1) per leg, independently (binomial band from the
    sample count); commanded at the nominal legs, it never leaves the stroke."""
    b, q_max, samples = 0.01, 2.0, 640
    spec = rpsjax.tolerance_spec({"dq": {"bound": b}})
    lim = rpsjax.Limits(q_max=q_max)
    axes = (np.linspace(1.92, 1.955, 7), np.radians([-2.0, 0.0, 2.0]), np.radians([-2.0, 0.0, 2.0]))  # 63 points
    own = rpsjax.workspace_study(spec, NOMINAL, lim, *axes, samples=samples, commands="own", run=rpsjax.RunSettings(chunk=64))
    q = np.asarray(own.nominal.solution.q)
    expected = np.prod(np.clip((b - q + q_max) / (2 * b), 0.0, 1.0), -1)
    assert 0.1 < np.mean((expected > 0.05) & (expected < 0.95))  # points inside the transition
    band = 4.5 * np.sqrt(expected * (1 - expected) / samples) + 1.0 / samples
    assert np.all(np.abs(own.fraction - expected) <= band), np.round(own.fraction - expected, 3)
    assert own.volume == pytest.approx(np.sum(own.fraction >= 0.99) * 0.035 / 6 * np.radians(2.0) ** 2, rel=1e-12)
    uncalibrated = rpsjax.workspace_study(
        spec, NOMINAL, lim, *axes, samples=samples, commands="nominal", run=rpsjax.RunSettings(chunk=64)
    )
    np.testing.assert_array_equal(uncalibrated.fraction, own.nominal.reachable.astype(float))


def test_a_path_through_a_singularity_is_named_where_the_machine_switches_mode():
    """Tilting in theta at psi = 0 through the singularity of the test above: the sample where
    the determinant of dq / d(z, psi, theta) (central differences of the NumPy IDS) has changed
    sign is the one named as switching assembly mode, and nothing before it; a stroke limit
    ends the workspace at the sample where the NumPy legs first exceed it."""
    theta = np.radians(np.linspace(0, 80, 81))
    path = np.stack([np.full(81, 2.0), np.zeros(81), theta], -1)
    c = rpsjax.check_path(NOMINAL, rpsjax.Limits(), path)
    switched = [k for k, why in c.problems if why.startswith("switches assembly mode")]

    def det(t, h=1e-6):
        return np.linalg.det(np.stack([(_ideal_legs(t + h * e) - _ideal_legs(t - h * e)) / (2 * h) for e in np.eye(3)], -1))

    signs = np.sign([det(p) for p in path])
    crossing = int(np.flatnonzero(signs != signs[0])[0])
    assert switched[:1] == [crossing] and c.first >= crossing - 3, c.problems[:4]
    legs = np.array([_ideal_legs(p) for p in path])
    limited = rpsjax.check_path(NOMINAL, rpsjax.Limits(q_max=2.2), path)
    beyond = int(np.flatnonzero(legs.max(-1) > 2.2)[0])
    assert limited.first == beyond and "q_max" in limited.reason, limited.reason


def test_the_commands_add_the_sampled_share_and_check_a_path(tmp_path, capsys):
    """workspace --spec --samples adds each point's share (as workspace_study gives it);
    check-path writes a row per sample and names the first that needs attention (exit 1)."""
    limits, spec = tmp_path / "limits.json", tmp_path / "spec.json"
    limits.write_text(json.dumps({"q_max": 2.0}))
    spec.write_text(json.dumps({"dq": {"bound": 0.01}}))
    out = tmp_path / "ws"
    assert (
        main(
            [
                "workspace",
                "--limits",
                str(limits),
                "--grid",
                "1.92:1.955:7,-2:2:3,-2:2:3",
                "--degrees",
                "--spec",
                str(spec),
                "--samples",
                "64",
                "--commands",
                "own",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    rows = (out / "workspace.csv").read_text().splitlines()
    axes = (np.linspace(1.92, 1.955, 7), np.radians([-2.0, 0.0, 2.0]), np.radians([-2.0, 0.0, 2.0]))
    st = rpsjax.workspace_study(
        rpsjax.tolerance_spec({"dq": {"bound": 0.01}}), NOMINAL, rpsjax.Limits(q_max=2.0), *axes, samples=64, commands="own"
    )
    assert rows[0].endswith(",fraction_reached")
    np.testing.assert_allclose([float(r.split(",")[-1]) for r in rows[1:]], st.fraction, rtol=0, atol=0)
    again = [
        "workspace",
        "--limits",
        str(limits),
        "--grid",
        "1.92:1.955:7,-2:2:3,-2:2:3",
        "--degrees",
        "--spec",
        str(spec),
        "--samples",
        "64",
        "--commands",
        "own",
        "--out",
        str(out),
    ]
    capsys.readouterr()
    assert main(again) == 2 and "--resume" in capsys.readouterr().err  # the folder holds the study's checkpoint
    assert main(again + ["--resume"]) == 0 and (out / "workspace.csv").read_text().splitlines() == rows
    path = tmp_path / "path.csv"
    theta = np.linspace(0, 80, 81)
    path.write_text("id,z,psi,theta\n" + "".join(f"p{k},2.0,0,{float(t)!r}\n" for k, t in enumerate(theta)))
    checked = tmp_path / "checked.csv"
    capsys.readouterr()
    assert main(["check-path", "--limits", str(limits), "--path", str(path), "--degrees", "--output", str(checked)]) == 1
    ref = rpsjax.check_path(NOMINAL, rpsjax.Limits(q_max=2.0), np.stack([np.full(81, 2.0), np.zeros(81), np.radians(theta)], -1))
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"row {ref.first + 1} " in err[0] and ref.reason in err[0], err
    lines = checked.read_text().splitlines()
    assert lines[0].split(",")[0] == "id" and len(lines) == 82 and lines[ref.first + 1].split(",")[-1] != ""


def test_a_study_is_checkpointed_and_resumes_with_the_same_numbers(tmp_path, monkeypatch):
    spec, lim = rpsjax.tolerance_spec({"dq": {"bound": 0.01}}), rpsjax.Limits(q_max=2.0)
    axes = (np.linspace(1.92, 1.955, 7), np.radians([-2.0, 0.0, 2.0]), np.radians([-2.0, 0.0, 2.0]))

    def run(**kw):
        return rpsjax.workspace_study(
            spec,
            NOMINAL,
            lim,
            *axes,
            samples=128,
            commands="own",
            run=rpsjax.RunSettings(chunk=64, progress=False, **kw),
        )

    plain = run()
    # Interrupted (Ctrl-C) right after its first checkpoint, then resumed: the uninterrupted numbers.
    save = rpsjax._runs.ChunkedRun.save

    def save_then_stop(self, done_chunks):
        save(self, done_chunks)
        raise KeyboardInterrupt

    with monkeypatch.context() as m:
        m.setattr(rpsjax._runs.ChunkedRun, "save", save_then_stop)
        with pytest.raises(KeyboardInterrupt):
            run(out=str(tmp_path / "part"), checkpoint_every=0.0)
    with np.load(tmp_path / "part" / "state.npz") as st:
        assert int(st["done"]) == 1  # of 2 chunks
    np.testing.assert_array_equal(run(out=str(tmp_path / "part"), resume=True).fraction, plain.fraction)
    saved = run(out=str(tmp_path / "run"))
    np.testing.assert_array_equal(saved.fraction, plain.fraction)
    with monkeypatch.context() as m:  # the grid's 63 points in blocks of 20 (the last padded): the same counts
        m.setattr(rpsjax._workspaces, "POINTS_PER_PROGRAM", 20)
        np.testing.assert_array_equal(run().fraction, plain.fraction)
    with pytest.raises(ValueError, match="already holds a run"):
        run(out=str(tmp_path / "run"))
    np.testing.assert_array_equal(run(out=str(tmp_path / "run"), resume=True).fraction, plain.fraction)
    with pytest.raises(ValueError, match="different settings"):
        rpsjax.workspace_study(
            spec,
            NOMINAL,
            lim,
            *axes,
            samples=128,
            commands="nominal",
            run=rpsjax.RunSettings(chunk=64, progress=False, out=str(tmp_path / "run"), resume=True),
        )
