"""Calibration against independent references: simulated measurements of known manipulators,
a finite-difference identification Jacobian, and the chi-square law of the noise."""

import json
import warnings

import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

import rpsjax
from rpsjax import FRAME_NAMES, Frames, measure, measure_points, testing
from rpsjax import _calibration as cal
from rpsjax import _measurements as meas
from rpsjax.cli import main

N = 30  # configurations per calibration: one compiled shape for most tests
NOMINAL = rpsjax.Geometry.nominal()


@pytest.fixture(scope="module")
def setup():
    rng = np.random.default_rng(7)
    true = testing.random_errors(rng)
    frames = testing.random_frames(rng)
    q = testing.reachable_q(rng, true, N)
    q_check = testing.reachable_q(rng, true, 20)
    return true, frames, q, q_check


def _predicted(q, geometry, frames, measurement, targets=None):
    pose = rpsjax.fds(q, geometry).pose
    return np.asarray(measure(pose, frames) if measurement == "pose" else measure_points(pose, frames, targets))


@pytest.mark.parametrize("measurement", ["pose", "points"])
def test_noise_free_calibration_predicts_other_configurations(setup, measurement):
    true, frames, q, q_check = setup
    targets = testing.TARGETS if measurement == "points" else None
    measured, ok = testing.simulate(q, true, frames, measurement=measurement, targets=targets)
    assert ok.all()
    # The instrument's frames are unknown (estimated from the data); targets known to 3 mm.
    guess = None if targets is None else targets + 3e-3
    res = rpsjax.calibrate(q, measured, NOMINAL, measurement=measurement, targets=guess)
    assert int(res.status) == 0
    truth = _predicted(q_check, true, frames, measurement, targets)
    model = _predicted(q_check, res.geometry, res.frames, measurement, res.targets)
    before = _predicted(q_check, NOMINAL, Frames(res.start[22:28], res.start[28:34]), measurement, guess)
    err = np.abs(model - truth)
    if measurement == "pose":
        assert err[:, :3].max() <= 1e-9 and err[:, 3:].max() <= 1e-9
    else:
        assert err.max() <= 1e-9
    assert np.abs(before - truth)[..., :3].max() > 1e-4  # the start was really off
    assert res.rms_after[0] <= 1e-12 < res.rms_before[0]


def test_rank_and_null_space_agree_with_a_finite_difference_jacobian(setup):
    _, frames, q, _ = setup
    ident = rpsjax.identifiability(q, NOMINAL, frames)
    assert ident.names == rpsjax.PARAMETER_NAMES + FRAME_NAMES and ident.length == 1.0
    s_fd = np.linalg.svd(testing.fd_identification_jacobian(q, NOMINAL, frames), compute_uv=False)
    rank_fd = int(np.sum(s_fd > 1e-6 * s_fd[0]))  # FD noise ~1e-9 relative; the smallest real one ~1e-4
    assert ident.rank == rank_fd
    np.testing.assert_allclose(ident.singular_values[:rank_fd], s_fd[:rank_fd], rtol=1e-5)
    assert len(ident.identifiable) == ident.rank and len(ident.null_vectors) == 34 - ident.rank


def _base_shift(frames, direction):
    """The null direction of relocating {O} in its own plane (along x, or along y with the turn that keeps
    B_1 on its x axis), written out from the geometry: r_b, beta, kappa of each branch and the base frame."""
    g = NOMINAL
    beta, r_b = np.asarray(g.beta), np.asarray(g.r_b)
    d = np.array([1.0, 0.0]) if direction == "x" else np.array([0.0, 1.0])
    turn = 0.0 if direction == "x" else -1.0 / r_b[0]  # rotation of the new frame about z, per unit shift
    v = dict.fromkeys(rpsjax.PARAMETER_NAMES + FRAME_NAMES, 0.0)
    for i in range(3):
        radial, tangent = np.array([np.cos(beta[i]), np.sin(beta[i])]), np.array([-np.sin(beta[i]), np.cos(beta[i])])
        v[f"r_b_{i + 1}"] = -radial @ d
        dbeta = -tangent @ d / r_b[i] - turn
        if i:
            v[f"beta_{i + 1}"] = dbeta
        v[f"kappa_{i + 1}"] = -turn - dbeta  # the revolute axes keep their direction in space
    rb, _ = (np.asarray(a) for a in rpsjax._frames.pose_matrix(frames.base))
    shift = rb @ np.array([d[0], d[1], 0.0])
    for c, x in zip("xyz", shift):
        v[f"base_{c}"] = x
    # The base frame turns by `turn` about its own z: d(psi, theta, phi) of Rb Rz(turn) at turn = 0.
    eps = 1e-7
    rot = np.asarray(
        rpsjax._frames.matrix_pose(
            jnp.asarray(
                rb
                @ np.array([[np.cos(eps * turn), -np.sin(eps * turn), 0], [np.sin(eps * turn), np.cos(eps * turn), 0], [0, 0, 1]])
            ),
            jnp.zeros(3),
        )
    )[3:]
    for c, x in zip(("psi", "theta", "phi"), (rot - np.asarray(frames.base)[3:]) / eps):
        v[f"base_{c}"] = x
    return np.array([v[n] for n in rpsjax.PARAMETER_NAMES + FRAME_NAMES])


@pytest.mark.parametrize("direction", ["x", "y"])
def test_relocating_the_base_frame_is_a_found_null_direction(setup, direction):
    _, frames, q, _ = setup
    ident = rpsjax.identifiability(q, NOMINAL, frames)
    v = _base_shift(frames, direction) / ident.scale  # into scaled units
    basis = np.linalg.qr(ident.null_vectors.T)[0]
    resid = v - basis @ (basis.T @ v)
    assert np.linalg.norm(resid) <= 1e-6 * np.linalg.norm(v)
    # and it really does not change the readings (independent of the analysis)
    theta = np.asarray(cal.pack(NOMINAL, frames))
    step = 1e-6 * _base_shift(frames, direction)
    g = rpsjax.with_parameters(NOMINAL, jnp.asarray(theta[:22] + step[:22]))
    moved = _predicted(q, g, Frames(jnp.asarray(theta[22:28] + step[22:28]), jnp.asarray(theta[28:34] + step[28:34])), "pose")
    assert np.abs(moved - _predicted(q, NOMINAL, frames, "pose")).max() <= 1e-11


C = 128  # simulated calibrations in one batch


@pytest.fixture(scope="module")
def noisy(setup):
    """C noisy calibrations of one manipulator at the same configurations, and the noise-free one
    (plain least squares, prior=None: its reported covariance is the sampling one)."""
    true, frames, q, _ = setup
    rng = np.random.default_rng(11)
    # Tiny noise: the weakest combinations (singular values ~1e-3 of the largest) are nonlinear
    # enough that at 1e-6 m the sampled errors are several times the first-order ones.
    sigma = (1e-8, 5e-8)
    clean, _ = testing.simulate(q, true, frames)
    qs = np.broadcast_to(q, (C,) + q.shape)
    noisy, _ = testing.simulate(qs, true, frames, noise=sigma, rng=rng)
    fit = lambda readings: rpsjax.calibrate(q if readings.ndim == 2 else qs, readings, NOMINAL, frames, sigma=sigma, prior=None)  # noqa: E731
    return fit(noisy), fit(clean), noisy


def test_noise_errors_follow_the_reported_covariance(noisy):
    res, ref, _ = noisy
    assert np.all(res.status == 0)
    free = res.free
    k = int(free.sum())
    err = res.parameters[:, free] - ref.parameters[free]
    chi2 = np.array([e @ np.linalg.solve(cv[np.ix_(free, free)], e) for e, cv in zip(err, res.covariance)])
    # mean of C chi-square(k) values: k +- 4 sqrt(2k / C)
    assert abs(chi2.mean() - k) <= 4 * np.sqrt(2 * k / C)
    assert stats.kstest(chi2, stats.chi2(k).cdf).pvalue > 1e-3
    # per parameter: the sampled std within the chi band of C samples (4 sigma: sd of s/sigma ~ 1/sqrt(2C))
    ratio = err.std(0) / np.sqrt(np.diagonal(ref.covariance)[free])
    assert np.all(np.abs(ratio - 1) <= 4 / np.sqrt(2 * C))


def test_batch_equals_each_calibration_alone(noisy, setup):
    res, _, readings = noisy
    _, frames, q, _ = setup
    for i in (0, C - 1):
        one = rpsjax.calibrate(q, readings[i], NOMINAL, frames, sigma=(1e-8, 5e-8), prior=None)
        # Alone and in the batch the LM takes different rounding paths; the FDS's own rounding
        # (residuals ~1e-15 m) leaves the weakest combinations flat to ~1e-9: compare against
        # the statistical uncertainty, and the readings the two models predict.
        free = res.free
        diff = np.abs(one.parameters - res.parameters[i])[free] / res.std[i][free]
        assert diff.max() <= 1e-3
        np.testing.assert_allclose(one.covariance, res.covariance[i], rtol=1e-4, atol=0)
        np.testing.assert_allclose(one.residuals, res.residuals[i], rtol=0, atol=1e-12)


def test_bad_data(setup):
    true, frames, q, _ = setup
    measured, _ = testing.simulate(q, true, frames)
    bad = measured.copy()
    bad[3, 2] = np.nan
    with pytest.raises(ValueError, match=r"row\(s\) 3 .*NaN"):
        rpsjax.calibrate(q, bad, NOMINAL)
    free = rpsjax.identifiability(q, NOMINAL, frames).identifiable
    few = q.copy()
    few[4:] = [0.2, 0.2, 4.0]  # 4 usable configurations (the others cannot be assembled), one compiled shape
    with pytest.raises(ValueError, match=r"24 measured values \(from 4 usable measurements\) are fewer than the 30 free"):
        rpsjax.calibrate(few, measured, NOMINAL, frames, free=free, prior=None)
    with pytest.raises(ValueError, match="24 measured values .* no more than the 24 parameters they determine"):
        rpsjax.calibrate(few, measured, NOMINAL, frames)
    with pytest.raises(ValueError, match="shape"):
        rpsjax.calibrate(q, measured[:, :5], NOMINAL)


def test_unidentifiable_free_parameters_warn_and_do_not_move(setup):
    true, frames, q, q_check = setup
    measured, _ = testing.simulate(q, true, frames)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = rpsjax.calibrate(q, measured, NOMINAL, frames, free=rpsjax.parameter_names(), prior=None)
    text = " ".join(str(w.message) for w in caught)
    assert "alpha_2" in text and "beta_3" in text and "not identifiable" in text
    ident = rpsjax.identifiability(q, NOMINAL, frames)
    basis = np.linalg.qr(ident.null_vectors.T)[0]
    moved = (res.parameters - res.start) / ident.scale
    assert np.linalg.norm(basis.T @ moved) <= 1e-9 * np.linalg.norm(moved)
    model = _predicted(q_check, res.geometry, res.frames, "pose")
    assert np.abs(model - _predicted(q_check, true, frames, "pose")).max() <= 1e-9


def test_an_unreachable_configuration_is_flagged_and_the_rest_used(setup):
    true, frames, q, q_check = setup
    measured, _ = testing.simulate(q, true, frames)
    q = q.copy()
    q[5] = [0.2, 0.2, 4.0]  # no assembly
    res = rpsjax.calibrate(q, measured, NOMINAL, frames)
    assert not res.reachable[5] and res.reachable.sum() == N - 1 and int(res.status) == 0
    model = _predicted(q_check, res.geometry, res.frames, "pose")
    assert np.abs(model - _predicted(q_check, true, frames, "pose")).max() <= 1e-9


def test_robust_loss_flags_an_outlier(setup):
    true, frames, q, q_check = setup
    rng = np.random.default_rng(3)
    measured, _ = testing.simulate(q, true, frames, noise=(2e-5, 1e-4), rng=rng)
    measured[7, :3] += 5e-3  # a 5 mm blunder
    plain = rpsjax.calibrate(q, measured, NOMINAL, frames, sigma=(2e-5, 1e-4), loss="linear")
    robust = rpsjax.calibrate(q, measured, NOMINAL, frames, sigma=(2e-5, 1e-4), loss="huber")
    assert robust.outliers[7] and robust.outliers.sum() <= 2
    # Against the fit without the blundered row: both rest on the same 29 good rows (Huber's loss
    # weights some of them a little less), each unbiased with about the covariance reported, so
    # their predicted positions at other configurations differ by a few standard deviations of
    # that prediction at most (4 sd over 20 x 3 values); the plain fit is dragged far beyond.
    # (The blundered row is left out as calibrate leaves out a configuration that does not
    # assemble: the same shape as the other fits, so the same compiled program.)
    q_dropped = q.copy()
    q_dropped[7] = [0.2, 0.2, 4.0]
    dropped = rpsjax.calibrate(q_dropped, measured, NOMINAL, frames, sigma=(2e-5, 1e-4), loss="linear")
    assert not dropped.reachable[7]  # (the premise: the row is out)
    position = lambda r: _predicted(q_check, r.geometry, r.frames, "pose")[:, :3]  # noqa: E731
    jac = np.asarray(cal.evaluate(dropped.parameters[None], q_check[None], np.zeros((1, 20, 6)), NOMINAL, "pose", 0)[1])[0, :, :3]
    sd = np.sqrt(np.einsum("vip,pq,viq->vi", jac, dropped.covariance, jac))

    def in_sd(r):
        return float(np.max(np.abs(position(r) - position(dropped)) / sd))

    assert in_sd(robust) <= 4.0 and in_sd(plain) > 20.0
    # The default loss fits linearly, finds the blunder and refits with Huber's, saying so;
    # without sigma it flags with the robust estimate of the noise.
    for given in ((2e-5, 1e-4), None):
        with pytest.warns(UserWarning, match=r"beyond 4 sigma \(0-based rows: 7\): refitted with the Huber loss"):
            auto = rpsjax.calibrate(q, measured, NOMINAL, frames, sigma=given)
        assert bool(auto.robust) and auto.outliers[7] and in_sd(auto) <= 4.0
    np.testing.assert_allclose(auto.sigma, (2e-5, 1e-4), rtol=0.3)  # MAD of 180 components: ~7 % sd


# ---------------------------------------------------------------------------- the command (same worker: compiled shapes shared)


def _calibration_files(tmp_path):
    rng = np.random.default_rng(5)
    true, frames = testing.random_errors(rng), testing.random_frames(rng)
    q = testing.reachable_q(rng, true, N)  # the shape the other tests compiled
    readings, _ = testing.simulate(q, true, frames, noise=(2e-5, 1e-4), rng=rng)
    m = tmp_path / "m.csv"
    m.write_text(
        "q1,q2,q3,x,y,z,psi,theta,phi\n" + "".join(",".join(repr(float(v)) for v in (*a, *b)) + "\n" for a, b in zip(q, readings))
    )
    planned = tmp_path / "q.csv"
    planned.write_text("q1,q2,q3\n" + "".join(",".join(repr(float(v)) for v in a) + "\n" for a in q))
    return m, planned, q


def test_calibrate_writes_a_usable_model_and_a_report(tmp_path, capsys):
    m, planned, q = _calibration_files(tmp_path)
    out, rep = tmp_path / "identified.json", tmp_path / "rep"
    assert main(["calibrate", "--measurements", str(m), "--output", str(out), "--report", str(rep)]) == 0
    data = json.loads(out.read_text())
    assert data["calibration"]["status"] == 0 and data["calibration"]["rms_after"]["position_m"] < 3e-5
    for name in ("report.md", "report.json", "residuals.csv", "residuals.png", "singular_values.png"):
        assert (rep / name).stat().st_size > 0
        assert (rep / name).stat().st_mode & 0o044 == 0o044  # readable by others, as the umask gives
    header = (rep / "residuals.csv").read_text().splitlines()[0].split(",")
    assert header[:4] == ["row", "reachable", "outlier", "before_x_m"] and "after_rot_z_rad" in header
    assert "Rank 30 of 34" in (rep / "report.md").read_text()
    assert all((rep / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for name in ("residuals.png", "singular_values.png"))
    # the identified file is a geometry and a frames file for the other commands
    g = rpsjax.Geometry.from_json(out)
    fr = rpsjax.Frames.from_json(out)
    # The report's residuals are the identified model's: its FDS at the encoder readings, seen
    # through its frames, minus what was measured (positions), and their RMS is the output's.
    table = np.loadtxt(rep / "residuals.csv", delimiter=",", skiprows=1)
    measured = np.loadtxt(m, delimiter=",", skiprows=1)[:, 3:6]
    predicted = np.asarray(measure(rpsjax.fds(q, g).pose, fr))[:, :3]
    after = table[:, [header.index(f"after_{c}_m") for c in "xyz"]]
    np.testing.assert_allclose(after, predicted - measured, rtol=0, atol=1e-12)
    report = json.loads((rep / "report.json").read_text())
    assert report["rms_after"] == data["calibration"]["rms_after"]
    assert report["rms_after"]["position_m"] == pytest.approx(np.sqrt(np.mean(after**2)), rel=1e-12)
    np.testing.assert_allclose(np.asarray(g.r_b), data["geometry"]["r_b"])
    np.testing.assert_allclose(np.asarray(fr.base), data["frames"]["base"])
    assert main(["fds", "--input", str(planned), "--geometry", str(out), "--output", str(tmp_path / "fds.csv")]) == 0
    capsys.readouterr()
    assert main(["identifiability", "--q", str(planned)]) == 0
    text = capsys.readouterr().out
    assert "rank 30 of 34" in text and "alpha_2" in text.split("not identifiable")[1]


def test_calibrate_errors_are_one_line_with_exit_2(tmp_path, capsys):
    m, _, _ = _calibration_files(tmp_path)
    assert main(["calibrate", "--measurements", str(m), "--output", str(tmp_path / "nope" / "x.json")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "nope" in err and "does not exist" in err
    lines = m.read_text().splitlines()
    bad = tmp_path / "bad.csv"
    bad.write_text("\n".join(lines[:3] + [lines[3].replace(lines[3].split(",")[4], "nan", 1)] + lines[4:]) + "\n")
    assert main(["calibrate", "--measurements", str(bad), "--output", str(tmp_path / "x.json")]) == 2
    assert "bad.csv: row(s) 3 contain NaN" in capsys.readouterr().err  # data rows count from 1, as in fds and ids
    assert main(["calibrate", "--measurements", str(m), "--sigma", "1e-5", "--output", str(tmp_path / "x.json")]) == 2
    assert "--sigma must be position_m,angle_rad" in capsys.readouterr().err


@pytest.mark.parametrize("kind", [meas.POSE, meas.POINTS])
def test_frames_in_closed_form_from_exact_readings_ignore_the_rows_left_out(kind):
    """Model poses read exactly through known frames: the closed-form estimate of every
    calibration of a batch returns those frames, whatever the rows it is told to leave out read."""
    rng = np.random.default_rng(11)
    c, n = 3, 12
    pose = np.asarray(rpsjax.ids(testing.random_tasks(rng, c * n), NOMINAL).pose).reshape(c, n, 6)
    true = testing.random_frames(rng, c)
    targets = testing.TARGETS if kind is meas.POINTS else None
    if targets is not None:  # (points: the platform frame is the identity, targets in {O'})
        true = Frames(true.base, np.zeros((c, 6)))
    each = Frames(np.asarray(true.base)[:, None], np.asarray(true.platform)[:, None])
    readings = np.array(kind.model(pose, each, targets))
    rows = rng.random((c, n)) > 0.3
    rows[:, 0] = False  # (the reference row of the relative motions is one of the rows used)
    readings[~rows] += 0.05  # what a blundered reading or an unassembled row would leave there
    est = kind.estimate_frames(pose, readings, targets, rows)
    np.testing.assert_allclose(np.asarray(est.base), np.asarray(true.base), atol=1e-10)
    np.testing.assert_allclose(np.asarray(est.platform), np.asarray(true.platform), atol=1e-10)


@pytest.mark.parametrize("measurement", ["pose", "points"])
def test_closed_form_residual_jacobians_equal_forward_mode(measurement):
    import jax

    rng = np.random.default_rng(5)
    pose, base, other = (jnp.asarray(rng.normal(size=(4, 6)) * s) for s in (1.0, 1.0, 0.3))
    if measurement == "pose":
        fn, jac, measured = meas.pose_residual, meas.pose_residual_jacobians, jnp.asarray(rng.normal(size=(4, 6)))
    else:
        other = jnp.asarray(rng.normal(size=(4, 9)) * 0.1)  # three targets
        fn, jac, measured = meas.points_residual, meas.points_residual_jacobians, jnp.asarray(rng.normal(size=(4, 3, 3)))
    closed = jac(pose, base, other, measured)
    for i in range(4):
        forward = jax.jacfwd(lambda *a: fn(*a, measured[i]), argnums=(0, 1, 2))(pose[i], base[i], other[i])
        for c, f in zip(closed, forward):
            np.testing.assert_allclose(c[i], f, rtol=0, atol=1e-14)


def test_the_model_is_evaluated_configuration_by_configuration():
    """rpsjax._calibration.evaluate runs the C x N configurations as rows in programs of two sizes
    (64 rows, or chunks of 4,160, the last padded): 2 calibrations of 2,100 configurations (two
    chunks) give, row for row, what each calibration's windows of 30 give alone, including the
    rows on either side of the chunks' seam (row 4,160 is configuration 2,060 of the second)."""
    rng = np.random.default_rng(8)
    true, frames = testing.random_errors(rng, 2), testing.random_frames(rng, 2)
    q = testing.reachable_q(rng, true, 2100)
    measured, ok = testing.simulate(q, true, frames, noise=(2e-5, 1e-4), rng=rng)
    theta = np.asarray(cal.pack(NOMINAL, frames))
    r, jac, reach = (np.asarray(a) for a in cal.evaluate(theta, q, measured, NOMINAL, "pose", 0))
    assert r.shape == (2, 2100, 6) and jac.shape == (2, 2100, 6, 34) and reach.all() and ok.all()
    for c, lo in ((0, 0), (0, 2070), (1, 0), (1, 2045), (1, 2070)):
        w = slice(lo, lo + 30)
        r1, j1, ok1 = (
            np.asarray(a)[0] for a in cal.evaluate(theta[c : c + 1], q[c : c + 1, w], measured[c : c + 1, w], NOMINAL, "pose", 0)
        )
        assert ok1.all()
        # The same solves in other batch positions agree to rounding: the FDS stops within 16 ulp
        # of 1 m (about 4e-15 m), the Jacobian's entries are O(1).
        np.testing.assert_allclose(r[c, w], r1, rtol=0, atol=1e-13)
        np.testing.assert_allclose(jac[c, w], j1, rtol=0, atol=1e-11 * np.max(np.abs(j1)))


# ---------------------------------------------------------------------------- a machine hidden from the code


@pytest.fixture(scope="module")
def hidden():
    """A true manipulator simulated in NumPy/scipy (errors ~1 mm, 1 deg; instrument at random),
    40 random configurations with tracker noise, and a grid of tasks inside the measured range."""
    import hidden_machine as hm

    rng = np.random.default_rng(2)
    m = hm.machine(rng)
    q = testing.random_q(rng, 40)
    poses = np.array([hm.fds(qi, m["geometry"])[0] for qi in q])
    lo, hi = np.percentile(poses[:, 2:5], [15, 85], 0)
    grid = np.stack(np.meshgrid(*[np.linspace(a, b, 3) for a, b in zip(lo, hi)], indexing="ij"), -1).reshape(-1, 3)
    return m, q, hm.measure(rng, m, q), grid


def test_default_calibration_of_a_hidden_machine_can_be_trusted(hidden):
    import hidden_machine as hm

    m, q, measured, grid = hidden
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = rpsjax.calibrate(q, measured, NOMINAL)  # the defaults: the paper's box as prior, sigma estimated
    text = " ".join(str(w.message) for w in caught)
    assert int(res.status) == 0
    # every identified error inside its tolerance box, or named in a warning
    change = np.abs(res.parameters[:22] - np.asarray(rpsjax.parameters(NOMINAL)))
    outside = [n for n, d, b in zip(res.names, change, res.box) if d > b]
    assert all(n in text for n in outside), (outside, text)
    # commanded through the calibrated model, the true machine lands no worse than through the nominal one
    err = {
        name: hm.commanded_error(np.asarray(rpsjax.ids(grid, g).q), grid, m).max(0)
        for name, g in (("calibrated", res.geometry), ("nominal", NOMINAL))
    }
    assert np.all(err["calibrated"] <= err["nominal"]), err


def test_plain_least_squares_on_random_configurations_warns(hidden):
    """Without the prior the weak combinations are fitted to noise: the fit must say so."""
    m, q, measured, _ = hidden
    with pytest.warns(UserWarning, match=r"the data do not determine .*dq_.* do not command the machine with them"):
        res = rpsjax.calibrate(q, measured, NOMINAL, prior=None)
    rep = cal.report(res)
    assert rep["undetermined_parameters"] and rep["undetermined_combinations"]
    assert "Warning: what these measurements do not determine" in cal.report_markdown(rep)


def test_prior_weights_the_parameters_the_data_leave_open(hidden):
    """The posterior std: at most the prior's; near it where the data say little, far below
    where they determine the parameter (the share of variance removed, in the report)."""
    _, q, measured, _ = hidden
    res = rpsjax.calibrate(q, measured, NOMINAL, sigma=hidden_noise())
    sd, prior_sd = res.std[:22], res.prior_std[:22]
    assert np.all(sd <= prior_sd * (1 + 1e-9))
    rep = cal.report(res)
    share = np.array([p["from_data"] for p in rep["parameters"][:22]])
    assert share.max() > 0.99 and share.min() < 0.5
    with pytest.raises(ValueError, match="prior=None for the plain"):
        rpsjax.calibrate(q, measured, NOMINAL, prior={})


def hidden_noise():
    import hidden_machine as hm

    return hm.NOISE


def test_readings_no_instrument_gives_are_refused(setup):
    true, frames, q, _ = setup
    measured, _ = testing.simulate(q, true, frames)
    for row, col, value, needle in ((4, 1, 1e200, r"row\(s\) 4 .* beyond 1000 m"), (6, 3, 30.0, r"row\(s\) 6 .* beyond 2 pi")):
        bad = measured.copy()
        bad[row, col] = value
        with pytest.raises(ValueError, match=needle):
            rpsjax.calibrate(q, bad, NOMINAL)
    with pytest.raises(ValueError, match="real numbers"):
        rpsjax.calibrate(q + 0j, measured, NOMINAL)
    with pytest.raises(ValueError, match="same leg lengths"):
        rpsjax.calibrate(np.broadcast_to(q[0], q.shape), measured, NOMINAL)


def test_calibrate_names_every_outlier_by_row_and_id(tmp_path, capsys):
    m, _, _ = _calibration_files(tmp_path)
    lines = m.read_text().splitlines()
    rows = [line.split(",") for line in lines[1:]]
    for r in (3, 8):
        rows[r][3] = repr(float(rows[r][3]) + 5e-3)  # 5 mm blunders in x on data rows 4 and 9
    tagged = tmp_path / "tagged.csv"
    tagged.write_text("id," + lines[0] + "\n" + "".join(f"m{i + 1}," + ",".join(r) + "\n" for i, r in enumerate(rows)))
    rep = tmp_path / "rep"
    assert main(["calibrate", "--measurements", str(tagged), "--output", str(tmp_path / "i.json"), "--report", str(rep)]) == 0
    err = capsys.readouterr().err
    assert "2 outlier row(s), beyond 4 sigma: 4 (m4), 9 (m9); refitted with the Huber loss" in err and "0-based" not in err
    assert "2 outlier(s), data rows from 1: 4 (m4), 9 (m9)" in (rep / "report.md").read_text()
    table = (rep / "residuals.csv").read_text().splitlines()
    assert table[0].startswith("row,id,reachable,outlier") and table[4].startswith("4,m4,1,1")
