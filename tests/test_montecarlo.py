"""Monte Carlo studies: statistics against the raw samples and the linearised prediction,
resume after a hard kill, and four forced CPU devices against one."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from conftest import kill_at_first_checkpoint

import rpsjax
from rpsjax import RunSettings
from rpsjax import _monte_carlo as mc
from rpsjax import _runs as runs

# Small tolerances (about a tenth of the paper's box): the first-order prediction should hold.
SPEC = {
    "zeta": {"bound": 4e-3},
    "kappa": {"bound": 4e-3},
    "gamma": {"sigma": 2e-3},
    "alpha": {"bound": 4e-3},
    "beta": {"bound": 4e-3},
    "r_p": {"sigma": 1e-4},
    "r_b": {"bound": 1.3e-4},
    "dq": {"sigma": 1e-4},
}
Q = np.array([[1.956, 1.956, 1.956], [1.778, 2.159, 1.956]])
CHUNK, SAMPLES, SEED = 128, 128 * 160, 11


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """One in-process run with the raw samples kept; the CLI runs below repeat it."""
    out = tmp_path_factory.mktemp("mc")
    res = rpsjax.montecarlo(
        rpsjax.tolerance_spec(SPEC),
        rpsjax.Geometry.nominal(),
        q=Q,
        samples=SAMPLES,
        seed=SEED,
        keep_samples=True,
        run=RunSettings(out=str(out), chunk=CHUNK, progress=False),
    )
    return res, out


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    d = tmp_path_factory.mktemp("mc_inputs")
    (d / "spec.json").write_text(json.dumps(SPEC))
    (d / "q.csv").write_text("q1,q2,q3\n" + "\n".join(",".join(repr(float(v)) for v in row) for row in Q) + "\n")
    return d


def _raw(out):
    files = sorted((out / "samples").glob("chunk_*.npz"))
    parts = [np.load(f) for f in files]
    return {k: np.concatenate([p[k] for p in parts]) for k in ("errors", "pose_joint_errors", "status")}


def test_streamed_statistics_equal_those_of_the_raw_samples(run):
    res, out = run
    raw = _raw(out)
    assert raw["errors"].shape == (SAMPLES, 22)
    # The samples follow the spec: uniform within the bound, normal with sigma.
    spec = rpsjax.tolerance_spec(SPEC)
    assert np.all(np.abs(raw["errors"]) <= np.where(spec.bound > 0, spec.bound, np.inf))
    # Their shapes (Kolmogorov-Smirnov, each parameter; p >= 1e-4 for 22 tests) and independence
    # (correlations within 4.5 / sqrt(n)).
    from scipy import stats

    for k in range(22):
        x = raw["errors"][:, k]
        law = stats.uniform(-spec.bound[k], 2 * spec.bound[k]) if spec.bound[k] > 0 else stats.norm(0, spec.sigma[k])
        assert stats.kstest(x, law.cdf).pvalue >= 1e-4, k
    rho = np.corrcoef(raw["errors"].T)[np.triu_indices(22, 1)]
    assert np.all(np.abs(rho) <= 4.5 / np.sqrt(SAMPLES))
    for c in range(len(Q)):
        ok = raw["status"][:, c] == 0
        e = raw["pose_joint_errors"][ok, c]
        assert res.count[c] == ok.sum() == SAMPLES
        np.testing.assert_allclose(res.mean[c], e.mean(0), rtol=1e-9, atol=1e-14)
        np.testing.assert_allclose(res.cov[c], np.cov(e.T), rtol=1e-9, atol=1e-18)
        mags = np.asarray(mc.magnitudes(e))
        # the same magnitudes, computed here in another program: equal to an ulp or two
        np.testing.assert_allclose(res.max[c], mags.max(0), rtol=4 * np.finfo(float).eps, atol=0)
        edges = mc.bin_edges()  # every magnitude in its bin, those beyond the ends in the end bins
        for q in range(len(mc.QUANTITIES)):
            want = np.histogram(np.clip(mags[:, q], edges[0], edges[-1]), bins=edges)[0]
            np.testing.assert_array_equal(res.hist[c, q], want)
        for k, p in enumerate(mc.PERCENTILES):  # histogram percentiles: within half a bin
            exact = np.percentile(mags, p, axis=0)
            np.testing.assert_allclose(res.percentiles[k, c], exact, rtol=0.012)


def test_sampled_moments_match_the_linearised_prediction():
    # The mean error is second order in the tolerances (the z error of a symmetric pose is
    # quadratic), so "small" must be small against the sampling error: 1/200 of the spec above.
    res = rpsjax.montecarlo(
        rpsjax.tolerance_spec(SPEC).scaled(0.005),
        rpsjax.Geometry.nominal(),
        q=Q,
        samples=SAMPLES,
        seed=SEED + 1,
        run=RunSettings(chunk=CHUNK, progress=False),
    )  # same shapes: no new compile
    n = res.count[:, None, None]
    sd = np.sqrt(np.diagonal(res.linear_cov, axis1=-2, axis2=-1))
    # Sampling error of a mean and of a covariance entry (normal approximation), 5 sigma.
    assert np.all(np.abs(res.mean) <= 5 * sd / np.sqrt(res.count[:, None]))
    cov_err = np.sqrt((sd[:, :, None] ** 2 * sd[:, None, :] ** 2 + res.linear_cov**2) / n)
    assert np.all(np.abs(res.cov - res.linear_cov) <= 5 * cov_err)


def _cli(inputs, out, *extra, env=None):
    # The subprocesses share a persistent compilation cache (the suite's, see conftest.py): the
    # resumed run reuses the killed run's compiled functions.
    env = {"JAX_COMPILATION_CACHE_DIR": os.environ.get("JAX_COMPILATION_CACHE_DIR", str(inputs / "jax_cache")), **(env or {})}
    cmd = [
        sys.executable,
        "-m",
        "rpsjax.cli",
        "montecarlo",
        "--spec",
        str(inputs / "spec.json"),
        "--q",
        str(inputs / "q.csv"),
        "--samples",
        str(SAMPLES),
        "--seed",
        str(SEED),
        "--chunk",
        str(CHUNK),
        "--out",
        str(out),
        "--no-progress",
        *extra,
    ]
    return cmd, {**os.environ, **env}


def _configurations(path):
    return json.loads((path / runs.RESULTS_FILE).read_text())["configurations"]


@pytest.mark.slow
def test_resume_after_a_kill_gives_the_uninterrupted_numbers(run, inputs, tmp_path, capsys):
    from rpsjax.cli import main

    res, _ = run
    out = tmp_path / "killed"
    cmd, env = _cli(inputs, out, "--keep-samples", "--checkpoint-every", "0")
    done = kill_at_first_checkpoint(cmd, env, out / runs.STATE_FILE, timeout=240)
    assert 1 <= done < SAMPLES // CHUNK  # killed part way
    assert not (out / runs.RESULTS_FILE).exists()
    # Without --resume the folder is refused; with it the run completes (the command run here,
    # on the programs the run fixture loaded).
    assert main(cmd[3:]) == 2 and "resume" in capsys.readouterr().err
    assert main(cmd[3:] + ["--resume"]) == 0, capsys.readouterr().err
    assert _configurations(out) == res.to_json()["configurations"]  # exactly, every float


def test_a_used_folder_needs_resume_or_overwrite_and_the_settings_are_recorded(run, tmp_path):
    import shutil

    res, out = run
    spec, g = rpsjax.tolerance_spec(SPEC), rpsjax.Geometry.nominal()
    again = tmp_path / "again"
    shutil.copytree(out, again)
    kw = dict(q=Q, samples=SAMPLES, seed=SEED)
    with pytest.raises(ValueError, match=r"resume=True \(--resume\).*overwrite=True \(--overwrite\)"):
        rpsjax.montecarlo(spec, g, run=RunSettings(out=str(again), chunk=CHUNK, progress=False), **kw)
    # Overwrite at twice the tolerances (same shapes: no new compile).
    res2 = rpsjax.montecarlo(
        spec, g, scale=2.0, run=RunSettings(out=str(again), overwrite=True, chunk=CHUNK, progress=False), **kw
    )
    assert not list((again / "samples").glob("chunk_*.npz"))  # the old run's samples are gone
    np.testing.assert_allclose(res2.linear_cov, 4 * res.linear_cov, rtol=1e-12, atol=0)
    saved = json.loads((again / runs.RESULTS_FILE).read_text())
    assert saved["scale"] == 2.0 and saved["spec"] == {n: e for n, e in _per_parameter(SPEC).items()}
    assert saved["geometry"] == json.loads(json.dumps(g.to_dict()))
    assert saved["rpsjax_version"] == rpsjax.__version__ and saved["chunk"] == CHUNK
    assert "rad" in saved["units"]["errors"] and saved["configurations"][0]["samples"] == SAMPLES


def _per_parameter(spec):
    """SPEC written out per parameter (a field's entry applies to each of its parameters)."""
    out = {}
    for name in rpsjax.PARAMETER_NAMES:
        field = name.rsplit("_", 1)[0]
        if field in spec:
            out[name] = spec[field]
    return out


def test_results_csv_names_units_and_converts_angles(run):
    import csv
    import io

    res, _ = run
    rad = list(csv.DictReader(io.StringIO(mc.results_csv(res))))
    deg = list(csv.DictReader(io.StringIO(mc.results_csv(res, degrees=True))))
    assert len(rad) == len(Q)
    for name in rad[0]:
        assert name.endswith(("_m", "_rad")) or name in ("reference_status", "convergence_rate"), name
        other = name.replace("_rad", "_deg")
        factor = 180 / np.pi if name.endswith("_rad") else 1.0
        for r, d in zip(rad, deg):
            np.testing.assert_allclose(float(d[other]), float(r[name]) * factor, rtol=1e-15)
    assert [float(r["q1_m"]) for r in rad] == Q[:, 0].tolist()
    assert {"mean_psi_deg", "p95_joints_m", "max_phi_deg"} <= set(deg[0])
    tagged = list(csv.DictReader(io.StringIO(mc.results_csv(res, ids=[f"c,{i}" for i in range(len(Q))]))))
    assert [r["id"] for r in tagged] == [f"c,{i}" for i in range(len(Q))]  # the input's ids, quoted where needed
    assert [r["q1_m"] for r in tagged] == [r["q1_m"] for r in rad]


@pytest.mark.slow
def test_four_devices_give_the_single_device_numbers(run, inputs, tmp_path):
    res, _ = run
    cmd, env = _cli(inputs, tmp_path / "sharded", env={"XLA_FLAGS": "--xla_force_host_platform_device_count=4"})
    probe = subprocess.run(
        [sys.executable, "-c", "import jax; print(jax.device_count())"], env=env, capture_output=True, text=True
    )
    assert probe.stdout.strip() == "4"
    done = subprocess.run(cmd, env=env, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    got, want = _configurations(tmp_path / "sharded"), res.to_json()["configurations"]
    for g, w in zip(got, want):
        assert g["status_counts"] == w["status_counts"] and g["converged"] == w["converged"]
        for key in ("mean", "std", "max"):
            np.testing.assert_allclose(list(g[key].values()), list(w[key].values()), rtol=1e-12, atol=1e-18)
        np.testing.assert_allclose(g["covariance"], w["covariance"], rtol=1e-10, atol=1e-22)
        for p in w["percentiles"]:
            np.testing.assert_allclose(list(g["percentiles"][p].values()), list(w["percentiles"][p].values()), rtol=1e-12)


def test_bad_arguments_are_refused():
    spec, g = rpsjax.tolerance_spec(SPEC), rpsjax.Geometry.nominal()
    with pytest.raises(ValueError, match="exactly one of q"):
        rpsjax.montecarlo(spec, g, samples=10)
    with pytest.raises(ValueError, match="samples"):
        rpsjax.montecarlo(spec, g, q=Q, samples=0)
    with pytest.raises(ValueError, match="q must have shape"):
        rpsjax.montecarlo(spec, g, q=np.ones((2, 4)), samples=10)
    with pytest.raises(ValueError, match="batch shape"):
        rpsjax.montecarlo(spec, rpsjax.with_errors(g, zeta=np.zeros((5, 3))), q=Q, samples=10)
    with pytest.raises(ValueError, match="resume needs out"):
        rpsjax.montecarlo(spec, g, q=Q, samples=10, run=RunSettings(resume=True))
    with pytest.raises(ValueError, match="resume or overwrite, not both"):
        RunSettings(out="x", resume=True, overwrite=True)
    with pytest.raises(ValueError, match="chunk must be a positive integer"):
        RunSettings(chunk=0)
    with pytest.raises(ValueError, match="keep_samples needs run.out"):
        rpsjax.montecarlo(spec, g, q=Q, samples=10, keep_samples=True)
    with pytest.raises(ValueError, match="run must be an rpsjax.RunSettings"):
        rpsjax.montecarlo(spec, g, q=Q, samples=10, run={"out": "x"})
    with pytest.raises(ValueError, match="scale"):
        rpsjax.montecarlo(spec, g, q=Q, samples=10, scale=-1.0)


def _threefry_2x32(key, counter):
    """Threefry-2x32 with 20 rounds (Salmon et al., SC'11), written out in NumPy."""
    mask = 0xFFFFFFFF
    ks = [int(key[0]), int(key[1]), int(key[0]) ^ int(key[1]) ^ 0x1BD11BDA]
    x = [(int(counter[0]) + ks[0]) & mask, (int(counter[1]) + ks[1]) & mask]
    rotations = ((13, 15, 26, 6), (17, 29, 16, 24))
    for block in range(5):
        for r in rotations[block % 2]:
            x[0] = (x[0] + x[1]) & mask
            x[1] = (((x[1] << r) | (x[1] >> (32 - r))) & mask) ^ x[0]
        x = [(x[0] + ks[(block + 1) % 3]) & mask, (x[1] + ks[(block + 2) % 3] + block + 1) & mask]
    return x


def _splitmix64(seed, j):
    """Output ``j`` (1-based) of SplitMix64 from ``seed`` (Steele et al., OOPSLA 2014), in Python integers."""
    mask = (1 << 64) - 1
    z = (seed + j * 0x9E3779B97F4A7C15) & mask
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & mask
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & mask
    return z ^ (z >> 31)


def _words(key_data, i, words):
    """Sample ``i``'s words as documented: SplitMix64 from the Threefry hash of ``(i, 0)``."""
    hi, lo = _threefry_2x32(key_data, (i, 0))
    out = []
    for j in range(1, -(-words // 2) + 1):
        z = _splitmix64((hi << 32) | lo, j)
        out += [z >> 32, z & 0xFFFFFFFF]
    return out[:words]


def test_sample_words_are_splitmix64_from_threefry_of_the_sample():
    import jax
    import jax.numpy as jnp

    assert _threefry_2x32((0, 0), (0, 0)) == [0x6B200159, 0x99BA4EFE]  # Random123's known answer
    assert _splitmix64(0, 1) == 0xE220A8397B1DCDAF  # SplitMix64's first output from seed 0
    assert [_splitmix64(1234567, j) for j in (1, 2)] == [6457827717110365317, 3203168211198807973]
    key = jax.random.PRNGKey(11)
    index = [0, 5, 2**31 - 1]
    words = np.asarray(mc.sample_words(key, jnp.asarray(index, jnp.int32), 23))
    kd = np.asarray(jax.random.key_data(key))
    for row, i in enumerate(index):
        assert words[row].tolist() == _words(kd, i, 23)


def test_inverse_cdf_only_where_normal_gives_the_same_draws():
    import jax
    import jax.numpy as jnp
    from jax.scipy.special import ndtri

    rng = np.random.default_rng(4)
    bound = np.where(rng.uniform(size=22) < 0.5, 1e-3, 0.0)
    sigma = np.where(bound == 0, 2e-4, 0.0)
    bound[3] = sigma[3] = 0.0  # held
    key, index = jax.random.PRNGKey(3), jnp.arange(1000, dtype=jnp.int32)
    normal = tuple(int(i) for i in np.nonzero(sigma > 0)[0])
    full = mc.sample_errors(key, index, jnp.asarray(bound), jnp.asarray(sigma))
    np.testing.assert_array_equal(mc.sample_errors(key, index, jnp.asarray(bound), jnp.asarray(sigma), normal), full)
    # Independently: u from the sample's own words (in Python, as documented), then bound (2u - 1) or sigma ndtri(u).
    words = np.array(_words(np.asarray(jax.random.key_data(key)), 7, 22))
    u = (words.astype(float) + 0.5) * 2.0**-32
    np.testing.assert_allclose(
        full[7], np.where(sigma > 0, sigma * np.asarray(ndtri(u)), bound * (2 * u - 1)), rtol=1e-15, atol=0
    )
    assert np.all(full[:, 3] == 0) and np.all(np.abs(full[:, bound > 0]) < bound[bound > 0])


def test_chunk_size_does_not_change_the_numbers(run):
    res, _ = run
    other = rpsjax.montecarlo(
        rpsjax.tolerance_spec(SPEC),
        rpsjax.Geometry.nominal(),
        q=Q,
        samples=SAMPLES,
        seed=SEED,
        run=RunSettings(chunk=4 * CHUNK, progress=False),
    )
    np.testing.assert_array_equal(other.count, res.count)
    np.testing.assert_array_equal(other.hist, res.hist)
    np.testing.assert_array_equal(other.max, res.max)
    np.testing.assert_allclose(other.mean, res.mean, rtol=1e-10, atol=1e-18)
    np.testing.assert_allclose(other.cov, res.cov, rtol=1e-10, atol=1e-24)


def test_tasks_commanded_through_the_legs_and_solved_by_ids():
    spec, g = rpsjax.tolerance_spec(SPEC), rpsjax.Geometry.nominal()
    task = rpsjax.workspace_grid([1.85], [0.0, 0.1], [0.05])
    assert task.shape == (2, 3) and np.allclose(task, [[1.85, 0.0, 0.05], [1.85, 0.1, 0.05]])
    kw = dict(samples=CHUNK * 2, seed=SEED, run=RunSettings(chunk=CHUNK, progress=False))
    commanded = rpsjax.montecarlo(spec, g, task=task, kind="fds", **kw)
    direct = rpsjax.montecarlo(spec, g, q=np.asarray(rpsjax.ids(task, g).q), **kw)
    np.testing.assert_array_equal(commanded.mean, direct.mean)
    np.testing.assert_array_equal(commanded.x, direct.x)
    np.testing.assert_array_equal(commanded.task, task)
    inverse = rpsjax.montecarlo(spec, g, task=task, **kw)  # kind "ids": z, psi, theta are the input
    assert inverse.kind == "ids"
    np.testing.assert_allclose(inverse.reference_pose[:, 2:5], task, atol=1e-15)
    assert np.all(inverse.std[:, 2:5] == 0) and np.all(inverse.std[:, [0, 1, 5]] > 0)
