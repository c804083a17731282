"""Calibration studies and designs: the spread of the identified parameters against the
first-order covariance (bands from the sample size), independence from the chunk size and the
device count, resume after a kill, and designed configurations against their starts and random
sets, with the index recomputed from a finite-difference Jacobian."""

import json
import os
import sys

import numpy as np
import pytest
from conftest import kill_at_first_checkpoint

import rpsjax
from rpsjax import Frames, testing
from rpsjax import _calibration as cd

N = 16  # measured and validation configurations: one compiled shape for both
Q = testing.random_q(np.random.default_rng(1), N)
VALIDATION = testing.random_q(np.random.default_rng(2), N)
# A tenth of the paper's box, a fixed instrument, low noise: the first-order regime.
SPEC = {
    "zeta": {"bound": 4e-3},
    "kappa": {"bound": 4e-3},
    "gamma": {"bound": 4e-3},
    "alpha": {"bound": 4e-3},
    "beta": {"bound": 4e-3},
    "r_p": {"bound": 1.3e-4},
    "r_b": {"sigma": 7e-5},
    "dq": {"bound": 1.3e-4},
}
FRAMES = Frames(np.array([1.2, -2.0, 0.4, 0.1, -0.2, 0.7]), np.array([0.05, 0.02, 0.1, 0.1, 0.0, -0.2]))
NOISE = (2e-6, 1e-5)
SAMPLES, CHUNK, SEED = 192, 64, 3
NOMINAL = rpsjax.Geometry.nominal()


def _study(chunk=CHUNK, **kw):
    args = dict(noise=NOISE, samples=SAMPLES, seed=SEED, validation=VALIDATION, frames=FRAMES, prior=None)
    run = rpsjax.RunSettings(chunk=chunk, progress=False)
    return rpsjax.calibration_study(rpsjax.tolerance_spec(SPEC), NOMINAL, Q, run=run, **{**args, **kw})


# The designs first: the calibration guides compile the same design programs, and a cold run
# (an empty compile cache) then loads them instead of compiling them at the same time.


def _fd_index(q, free):
    """Noise amplification s_min^2 / s_max of the finite-difference identification Jacobian."""
    names = rpsjax._calibration.parameter_names()
    j = testing.fd_identification_jacobian(q, NOMINAL, Frames.identity())[:, [n in free for n in names]]
    s = np.linalg.svd(j, compute_uv=False)
    return s[-1] ** 2 / s[0]


def test_designed_configurations_beat_their_starts_and_random_sets():
    d = rpsjax.design_calibration(NOMINAL, n=N, starts=3, steps=25, seed=4)  # (the plan-calibration guide's shape)
    assert d.q.shape == (N, 3) and np.all((d.q >= cd.DEFAULT_STROKE[0]) & (d.q <= cd.DEFAULT_STROKE[1]))
    designed = _fd_index(d.q, d.free)
    np.testing.assert_allclose(designed, d.index, rtol=1e-4)  # the implicit-derivative index, independently
    starts = [_fd_index(q, d.free) for q in d.start_q]
    rng = np.random.default_rng(9)
    random_sets = [_fd_index(rng.uniform(*cd.DEFAULT_STROKE, (N, 3)), d.free) for _ in range(5)]
    assert designed >= max(starts) and designed >= max(random_sets)
    assert designed >= 2 * np.median(random_sets)  # and by a clear margin
    assert np.all(np.diff(d.history, axis=0) >= 0)


def test_bad_design_arguments():
    with pytest.raises(ValueError, match="index must be"):
        rpsjax.design_calibration(NOMINAL, n=10, index="banana")
    with pytest.raises(ValueError, match=r"n = 2 configurations give 12 measured values, no more than the 34 parameters"):
        rpsjax.design_calibration(NOMINAL, n=2)
    with pytest.raises(ValueError, match="bounds keys"):
        rpsjax.design_calibration(NOMINAL, n=10, bounds={"x": (0, 1)})
    with pytest.raises(ValueError, match="lo < hi"):
        rpsjax.design_calibration(NOMINAL, n=10, bounds={"q": (2.0, 1.8)})


def test_design_command_writes_reachable_configurations(tmp_path, capsys):
    from rpsjax.cli import main

    out, rep = tmp_path / "poses.csv", tmp_path / "design.json"
    assert (
        main(
            [
                "design-calibration",
                "--n",
                str(N),
                "--starts",
                "3",
                "--steps",
                "2",
                "--bounds",
                "q=1.8:2.1",
                "--output",
                str(out),
                "--report",
                str(rep),
            ]
        )
        == 0
    )
    lines = out.read_text().splitlines()
    assert lines[0] == "q1,q2,q3,z,psi_rad,theta_rad" and len(lines) == N + 1
    q = np.array([[float(v) for v in line.split(",")[:3]] for line in lines[1:]])
    assert np.all((q >= 1.8) & (q <= 2.1)) and bool(np.all(rpsjax.fds(q, NOMINAL).converged))
    report = json.loads(rep.read_text())
    assert report["value"] >= max(report["start_values"]) and report["n"] == N
    assert "noise_amplification" in capsys.readouterr().err
    assert main(["design-calibration", "--n", "10", "--bounds", "x=1:2", "--output", str(out)]) == 2


@pytest.fixture(scope="module")
def study():
    return _study()


def test_identified_parameters_spread_as_the_first_order_covariance(study):
    r = study
    assert r.used == SAMPLES and r.status[0] == SAMPLES
    free = r.free
    s = r.used
    var, lin = np.diag(r.parameter_cov)[free], np.diag(r.parameter_linear_cov)[free]
    # The variance ratio of a normal sample: sd sqrt(2 / (s - 1)); 4.5 sd for 30 parameters.
    z = (var / lin - 1) / np.sqrt(2 / (s - 1))
    assert np.all(np.abs(z) <= 4.5), np.round(z, 2)
    # No bias: each mean within 4.5 standard errors.
    assert np.all(np.abs(r.parameter_mean[free]) <= 4.5 * np.sqrt(lin / s))
    # The reading's error at the validation configurations, likewise (6 components each).
    zr = (r.std[:, :6] ** 2 / r.linear_std**2 - 1) / np.sqrt(2 / (r.count[:, None] - 1))
    assert np.all(np.abs(zr) <= 5.0), np.round(zr, 2)
    # The weighted residual sum of squares after the fit is chi-square with M - P degrees of
    # freedom: per component, on average, 1 - P / M (sd of the mean over s samples: sqrt(2 / (M - P) / s)).
    m = 6 * N
    mean_square = np.mean((r.rms_mean / np.array(NOISE)) ** 2)
    assert abs(mean_square / (1 - free.sum() / m) - 1) <= 4 * np.sqrt(2 / (m - free.sum()) / s) + 1 / (m - free.sum())


def test_after_compensation_the_tool_errs_by_the_models_error_at_the_target(study):
    """Commanding the machine's own readings through the identified model leaves the model's
    error there: the sampled mean squares of the height and tool-axis errors match the
    first-order ones from the calibrations' covariance (the mean of s squares of a normal
    variable has relative sd sqrt(2 / s); for the axis, two components, at most that), and no
    sample lands far off (another assembly mode would be metres or radians off)."""
    r = study
    s = r.count[:, None]
    ratio = r.compensated_rms**2 / r.compensated_linear_rms**2
    assert np.all(np.abs(ratio - 1) <= 4.5 * np.sqrt(2 / (s - 1))), np.round(ratio, 2)
    assert np.all(r.compensated_max[:, 0] <= 20 * np.max(r.compensated_linear_rms[:, 0]))


def test_with_the_spec_as_prior_the_posterior_covariance_is_the_spread(study):
    """A maximum a posteriori fit whose prior has the spec's std: in the first-order regime its
    error about the truth has the posterior covariance it reports (prior and noise both count)."""
    r = _study(prior=rpsjax.tolerance_spec(SPEC))
    assert r.used == SAMPLES
    free = r.free
    var, post = np.diag(r.parameter_cov)[free], np.diag(r.parameter_linear_cov)[free]
    z = (var / post - 1) / np.sqrt(2 / (r.used - 1))
    assert np.all(np.abs(z) <= 4.5), np.round(z, 2)
    plain = np.diag(study.parameter_linear_cov)[free]
    assert np.any(post < 0.5 * plain)  # the prior carries weight: without it some std are more than 1.4x larger


def test_numbers_do_not_depend_on_the_chunk_size(study):
    other = _study(chunk=32)
    assert other.used == study.used
    np.testing.assert_array_equal(other.count, study.count)
    np.testing.assert_array_equal(other.hist, study.hist)

    # A calibration's iterates depend at rounding level on the slot of the batch it runs in
    # (rpsjax._calibration.fit), and the weakest combinations are flat there: as in
    # test_batch_equals_each_calibration_alone, the numbers agree to 1e-3 of their spread.
    def close(a, b, spread):
        assert np.all(np.abs(a - b) <= 1e-3 * spread)

    std, p_std = study.std, np.sqrt(np.diag(study.parameter_cov))
    close(other.max, study.max, study.max)
    close(other.mean, study.mean, std)
    close(other.cov, study.cov, std[..., :, None] * std[..., None, :])
    close(other.parameter_cov, study.parameter_cov, np.outer(p_std, p_std))
    np.testing.assert_array_equal(other.parameter_percentiles, study.parameter_percentiles)


def _cli_files(tmp_path):
    (tmp_path / "spec.json").write_text(json.dumps(SPEC))
    for name, arr in (("q.csv", Q), ("v.csv", VALIDATION)):
        (tmp_path / name).write_text("q1,q2,q3\n" + "\n".join(",".join(repr(float(x)) for x in row) for row in arr) + "\n")
    (tmp_path / "frames.json").write_text(json.dumps(FRAMES.to_dict()))


def _cmd(tmp_path, out, *extra):
    return [
        sys.executable,
        "-m",
        "rpsjax.cli",
        "calibration-study",
        "--spec",
        str(tmp_path / "spec.json"),
        "--q",
        str(tmp_path / "q.csv"),
        "--validation",
        str(tmp_path / "v.csv"),
        "--frames",
        str(tmp_path / "frames.json"),
        "--noise",
        ",".join(map(str, NOISE)),
        "--samples",
        str(SAMPLES),
        "--seed",
        str(SEED),
        "--chunk",
        str(CHUNK),
        "--out",
        str(out),
        "--no-progress",
        "--prior",
        "none",
        *extra,
    ]


@pytest.mark.slow
def test_resume_after_a_kill_on_four_devices_gives_the_uninterrupted_numbers(study, tmp_path, capsys):
    """Killed part way in a process with four (forced CPU) devices, resumed in this process (one
    device): every float of results.json equals the uninterrupted in-process run's."""
    _cli_files(tmp_path)
    out = tmp_path / "run"
    cache = os.environ.get("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "cache"))
    four = {**os.environ, "JAX_COMPILATION_CACHE_DIR": cache, "XLA_FLAGS": "--xla_force_host_platform_device_count=4"}
    done = kill_at_first_checkpoint(_cmd(tmp_path, out, "--checkpoint-every", "0"), four, out / "state.npz")
    assert 1 <= done < SAMPLES // CHUNK
    from rpsjax.cli import main

    # The command's checks and the resumed run, here (the programs the study fixture loaded).
    assert main(_cmd(tmp_path, out)[3:]) == 2 and "--resume" in capsys.readouterr().err
    assert main(_cmd(tmp_path, out, "--resume")[3:]) == 0, capsys.readouterr().err
    saved = json.loads((out / "results.json").read_text())
    want = json.loads(json.dumps(study.to_json()))
    assert saved["validation"] == want["validation"] and saved["parameters"] == want["parameters"]
    assert saved["residual_rms"] == want["residual_rms"]
    header = (out / "results.csv").read_text().splitlines()[0].split(",")
    assert "p95_position_m" in header and "linear_std_rx_rad" in header
    assert (out / "errors_over_validation.png").exists()


def test_bad_study_arguments():
    spec = rpsjax.tolerance_spec(SPEC)
    with pytest.raises(ValueError, match="noise"):
        rpsjax.calibration_study(spec, NOMINAL, Q, noise=(-1e-6, 1e-5), samples=4)
    with pytest.raises(ValueError, match="q must be"):
        rpsjax.calibration_study(spec, NOMINAL, Q[:, :2], noise=NOISE, samples=4)
    with pytest.raises(ValueError, match="samples"):
        rpsjax.calibration_study(spec, NOMINAL, Q, noise=NOISE, samples=0)
    with pytest.raises(ValueError, match="targets"):
        rpsjax.calibration_study(spec, NOMINAL, Q, noise=NOISE, samples=4, measurement="points")
