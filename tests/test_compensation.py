"""Compensation against independent references: the IDS where the frames are the identity, a
machine hidden from the code (NumPy and scipy) calibrated from its simulated readings and then
commanded, and central differences of the commands."""

import dataclasses
import warnings

import hidden_machine as hm
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import rpsjax
from rpsjax import testing

NOMINAL = rpsjax.Geometry.nominal()


@pytest.fixture(scope="module")
def machine():
    """The hidden machine, 40 random configurations' readings (noise-free and noisy), and a
    3 x 3 x 3 grid of targets inside the measured range of the tool's z, psi, theta in {W}."""
    rng = np.random.default_rng(4)
    m = hm.machine(rng)
    q = testing.random_q(rng, 40)
    clean = np.array([hm.reading(hm.fds(qi, m["geometry"])[0], m) for qi in q])
    noisy = hm.measure(rng, m, q)
    lo, hi = np.percentile(clean[:, 2:5], [15, 85], 0)
    grid = np.stack(np.meshgrid(*[np.linspace(a, b, 3) for a, b in zip(lo, hi)], indexing="ij"), -1).reshape(-1, 3)
    return m, q, clean, noisy, grid


def _landed(c, m, grid):
    """The true machine's tool error in the commanded components at the commanded legs: ``(27, 2)``
    worst of z (m) and of psi, theta (rad) per target."""
    out = []
    for qi, t in zip(np.asarray(c.q), grid):
        pose, ok = hm.fds(qi, m["geometry"])
        tool = hm.reading(pose, m) if ok else np.full(6, np.inf)
        out.append([abs(tool[2] - t[0]), np.max(np.abs(tool[3:5] - t[1:]))])
    return np.array(out)


def test_with_identity_frames_it_is_the_ids(machine):
    *_, grid = machine
    g = rpsjax.paper_case2()
    task = testing.random_tasks(np.random.default_rng(1), len(grid))
    c = rpsjax.compensate(task, g, rpsjax.Frames.identity(), tool=np.zeros(6))
    ref = rpsjax.ids(task, g)
    assert np.all(np.asarray(c.status) == 0) and float(np.max(c.residual)) <= 1e-13
    np.testing.assert_allclose(c.q, ref.q, rtol=0, atol=1e-12)
    np.testing.assert_allclose(c.pose, ref.pose, rtol=0, atol=1e-12)
    np.testing.assert_allclose(c.tool[:, 2:5], task, rtol=0, atol=1e-12)


def test_a_calibrated_machine_lands_where_it_is_commanded(machine):
    m, q, clean, noisy, grid = machine
    # Noise-free readings, plain least squares: any model that predicts the readings commands exactly.
    cal = rpsjax.calibrate(q, clean, NOMINAL, prior=None)
    err = _landed(rpsjax.compensate(grid, cal.geometry, cal.frames), m, grid)
    assert err.max() <= 1e-9, err.max()
    # Tracker noise, calibrate's defaults, against the nominal model in the frames estimated from the data.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        cal = rpsjax.calibrate(q, noisy, NOMINAL)
    c = rpsjax.compensate(grid, cal.geometry, cal.frames)
    assert np.all(np.asarray(c.status) == 0)
    calibrated = _landed(c, m, grid)
    estimated = rpsjax.Frames(jnp.asarray(cal.start[22:28]), jnp.asarray(cal.start[28:34]))
    nominal = _landed(rpsjax.compensate(grid, NOMINAL, estimated), m, grid)
    # 20 um and 0.1 mrad of noise on 40 readings: commanded to tens of um and a fraction of a mrad,
    # where the nominal model misses by millimetres and milliradians.
    assert calibrated[:, 0].max() < 0.1 * nominal[:, 0].max() and calibrated[:, 1].max() < 0.1 * nominal[:, 1].max()
    assert calibrated[:, 0].max() <= 2e-4 and calibrated[:, 1].max() <= 1e-3, calibrated.max(0)


def test_commands_differentiate_as_central_differences(machine):
    """Forward and reverse mode through the target, the base frame, the tool frame and the
    geometry (gamma, r_p) at once, against central differences of the commands."""
    *_, grid = machine
    g, fr = rpsjax.paper_case2(), testing.random_frames(np.random.default_rng(3))
    tool0 = np.asarray(fr.platform)
    target = np.asarray(rpsjax.compensate(grid, g, fr).tool)[:, 2:5]  # reachable targets
    rng = np.random.default_rng(5)
    x0 = (jnp.asarray(target), jnp.asarray(fr.base), jnp.asarray(tool0), g.gamma, g.r_p)
    dx = (
        rng.normal(size=target.shape) * 1e-2,
        rng.normal(size=6) * 1e-2,
        rng.normal(size=6) * 1e-2,
        rng.normal(size=3) * 1e-3,
        rng.normal(size=3) * 1e-3,
    )
    dx = tuple(jnp.asarray(d) for d in dx)

    def q(t, base, tool, gamma, r_p):
        geometry = dataclasses.replace(g, gamma=gamma, r_p=r_p)
        return rpsjax.compensate(t, geometry, rpsjax.Frames(base, fr.platform), tool=tool).q

    h = 1e-5
    fd = (q(*(x + h * d for x, d in zip(x0, dx))) - q(*(x - h * d for x, d in zip(x0, dx)))) / (2 * h)
    _, jvp = jax.jvp(q, x0, dx)
    np.testing.assert_allclose(jvp, fd, rtol=0, atol=1e-8 * np.abs(fd).max())
    w = jnp.asarray(rng.normal(size=(len(grid), 3)))
    _, vjp = jax.vjp(q, *x0)
    cts = vjp(w)
    np.testing.assert_allclose(sum(float(np.sum(c * d)) for c, d in zip(cts, dx)), float(np.sum(w * jvp)), rtol=1e-10)


def test_a_target_without_a_solution_gets_its_status_and_bad_input_an_error(machine):
    """Without joint limits every finite target has legs (as for the IDS); a NaN one gets
    NONFINITE, alone: the other problems of its batch are solved."""
    *_, grid = machine
    fr = rpsjax.Frames.identity()
    task = testing.random_tasks(np.random.default_rng(2), len(grid))  # the grid's shape: one compiled program
    task[5, 1] = np.nan
    c = rpsjax.compensate(task, NOMINAL, fr, tool=np.zeros(6))
    status = np.asarray(c.status)
    assert status[5] == rpsjax.Status.NONFINITE and np.all(np.delete(status, 5) == 0)
    np.testing.assert_allclose(
        np.delete(np.asarray(c.q), 5, 0), np.delete(np.asarray(rpsjax.ids(task, NOMINAL).q), 5, 0), rtol=0, atol=1e-12
    )
    for args, needle in (
        ((np.zeros((2, 2)), NOMINAL, fr), r"target must be a real array of shape \(\.\.\., 3\)"),
        ((task, NOMINAL, rpsjax.Frames(np.zeros(5), np.zeros(6))), r"frames.base must be .* \(\.\.\., 6\)"),
        ((task, NOMINAL, rpsjax.Frames(np.zeros((4, 6)), np.zeros(6))), "batch shapes do not broadcast"),
    ):
        with pytest.raises(ValueError, match=needle):
            rpsjax.compensate(*args)


def test_a_path_keeps_its_mode_and_names_the_rows_it_cannot_reach(machine):
    """Along a path each target starts from the previous solution: the commands are the batch's
    (the same working mode), a NaN target is named with its status and the path goes on past it."""
    *_, grid = machine
    g, fr = rpsjax.paper_case2(), testing.random_frames(np.random.default_rng(3))
    target = np.array(rpsjax.compensate(grid, g, fr).tool)[:, 2:5]
    target[7] = np.nan
    c = rpsjax.compensate_path(target, g, fr)
    batch = rpsjax.compensate(target, g, fr)
    ok = np.arange(len(grid)) != 7
    assert np.all(np.asarray(c.status)[ok] == 0) and np.asarray(c.status)[7] == rpsjax.Status.NONFINITE
    np.testing.assert_allclose(np.asarray(c.q)[ok], np.asarray(batch.q)[ok], rtol=0, atol=1e-12)
    named = rpsjax.path_problems(c)
    assert [i for i, _ in named] == [7] and "non-finite" in named[0][1]
    k = np.sort(np.asarray(c.cond)[ok])[len(grid) // 2]  # a threshold some rows exceed
    assert [i for i, _ in rpsjax.path_problems(c, near_singular=k)] == sorted(
        [7] + [i for i in np.flatnonzero(ok) if c.cond[i] > k]
    )


def test_the_command_reads_identified_json_and_writes_the_commands(machine, tmp_path, capsys):
    import json

    from rpsjax.cli import main

    *_, grid = machine
    g, fr = rpsjax.paper_case2(), testing.random_frames(np.random.default_rng(6))
    ident = tmp_path / "identified.json"
    ident.write_text(json.dumps({"geometry": g.to_dict(), "frames": fr.to_dict(), "calibration": {"status": 0}}))
    targets = tmp_path / "targets.csv"
    target = np.asarray(rpsjax.compensate(grid, g, fr).tool)[:, 2:5]
    targets.write_text(
        "id,z,psi,theta\n" + "".join(f"t{i}," + ",".join(repr(float(v)) for v in row) + "\n" for i, row in enumerate(target))
    )
    out = tmp_path / "commands.csv"
    assert main(["compensate", "--identified", str(ident), "--targets", str(targets), "--output", str(out)]) == 0
    lines = out.read_text().splitlines()
    header = lines[0].split(",")
    assert header[:4] == ["id", "q1_m", "q2_m", "q3_m"] and "tool_phi_rad" in header and "residual_m" in header
    rows = [line.split(",") for line in lines[1:]]
    assert [r[0] for r in rows] == [f"t{i}" for i in range(len(grid))]
    q = np.array([[float(v) for v in r[1:4]] for r in rows])
    np.testing.assert_allclose(q, rpsjax.compensate(target, g, fr).q, rtol=0, atol=1e-12)
    # As a path, every condition number above the threshold: the rows are named on stderr.
    capsys.readouterr()
    assert (
        main(
            [
                "compensate",
                "--identified",
                str(ident),
                "--targets",
                str(targets),
                "--path",
                "--near-singular",
                "1",
                "--output",
                str(out),
            ]
        )
        == 0
    )
    named = [line for line in capsys.readouterr().err.splitlines() if "near a singularity" in line]
    assert named[0].startswith("rpsjax compensate: path row 1:") and len(named) == 10
    np.testing.assert_allclose(
        np.array([[float(v) for v in r.split(",")[1:4]] for r in out.read_text().splitlines()[1:]]), q, rtol=0, atol=1e-12
    )
    bad = tmp_path / "bad.csv"
    bad.write_text("z,psi,theta\n1.9,0,0\n1.9,nan,0\n")
    tool = tmp_path / "tool.json"
    tool.write_text('{"tool": [0, 0, 0.1]}')
    for argv, needle in (
        (["--targets", str(bad)], "bad.csv: row(s) 2 contain NaN or inf"),
        (["--targets", str(targets), "--tool", str(tool)], "'tool' must be 6 finite numbers"),
    ):
        assert main(["compensate", "--identified", str(ident), *argv, "--output", str(tmp_path / "x.csv")]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and needle in err, err


def test_verify_compares_the_measured_tool_with_the_targets(tmp_path, capsys):
    """Measured minus target per row, in the targets' order, with the ids carried; a measurement
    file with a row missing is a one-line error."""
    from rpsjax.cli import main

    targets, measured, out = tmp_path / "targets.csv", tmp_path / "measured.csv", tmp_path / "errors.csv"
    targets.write_text("id,z,psi,theta\na,0.5,0.1,-0.2\nb,0.6,-0.3,0.25\n")
    measured.write_text("x,y,z,psi,theta,phi\n1,2,0.50002,0.1001,-0.2,9\n1,2,0.59999,-0.3,0.2497,9\n")
    assert main(["verify", "--targets", str(targets), "--measured", str(measured), "--output", str(out)]) == 0
    lines = out.read_text().splitlines()
    assert lines[0] == "id,dz_m,dpsi_rad,dtheta_rad,tilt_rad" and [r.split(",")[0] for r in lines[1:]] == ["a", "b"]
    err = np.array([[float(v) for v in r.split(",")[1:]] for r in lines[1:]])
    np.testing.assert_allclose(err, [[2e-5, 1e-4, 0.0, 1e-4], [-1e-5, 0.0, -3e-4, 3e-4]], rtol=0, atol=1e-12)
    assert "2 targets" in capsys.readouterr().err
    measured.write_text("z,psi,theta\n0.5,0.1,-0.2\n")
    assert main(["verify", "--targets", str(targets), "--measured", str(measured), "--output", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "1 data rows, but" in err, err
