"""Monte Carlo, the workspace study and the calibration study on several hosts, for real: two JAX
processes on localhost (``jax.distributed`` with a local coordinator and CPU collectives) give
the numbers of one process with as many devices, and of one device, and only process 0 writes
files. One script runs all three (one start of each process for the three)."""

import json
import os
import textwrap

import numpy as np
import pytest
from multihost import PROLOGUE, one_process, two_processes

# The runs, as a process executes them and as this test does in-process (one device): the
# samples' dq errors straddle the workspace's stroke at some grid points.
RUNS = textwrap.dedent("""
    import json
    import numpy as np
    import rpsjax
    spec = rpsjax.tolerance_spec({"zeta": {"bound": 1e-3}, "gamma": {"sigma": 5e-4}, "r_b": {"bound": 1e-4},
                                  "dq": {"bound": 2e-3}})
    def workspace_counts(out=None):
        st = rpsjax.workspace_study(spec, rpsjax.Geometry.nominal(), rpsjax.Limits(q_max=1.95), [1.85, 1.9],
                                    np.linspace(-0.1, 0.1, 5), [-0.05, 0.0, 0.05], samples=96, commands="own",
                                    run=rpsjax.RunSettings(out=out, chunk=32, progress=False))
        return (st.fraction * 96).round().astype(int).tolist()
""")
SCRIPT = (
    PROLOGUE
    + RUNS
    + textwrap.dedent("""
    import warnings
    assert len(jax.devices()) == 2, jax.devices()
    if processes > 1:  # the Gloo context now, not at the first gather after the compiles (a 30 s rendezvous)
        from jax.experimental import multihost_utils
        multihost_utils.sync_global_devices("start")
    rpsjax.montecarlo(spec, rpsjax.Geometry.nominal(), q=np.array([[1.9, 1.9, 1.9], [1.8, 2.0, 1.95]]),
                      samples=2048, run=rpsjax.RunSettings(out=out, chunk=512, progress=False))
    print("REACHED", json.dumps(workspace_counts(out + "_workspace")))
    warnings.simplefilter("ignore")
    st = rpsjax.calibration_study(rpsjax.tolerance_spec({"r_b": {"bound": 1e-3}, "dq": {"bound": 1e-3}}),
                                  rpsjax.Geometry.nominal(), np.random.default_rng(0).uniform(1.8, 2.1, (12, 3)),
                                  noise=(2e-5, 1e-4), samples=4, validation=np.full((2, 3), 1.9),
                                  run=rpsjax.RunSettings(out=out + "_study", chunk=4, progress=False))
    print("STUDY", json.dumps({"count": st.count.tolist(), "mean": st.mean.tolist(), "cov": st.cov.tolist(),
                               "used": int(st.used), "status": st.status.tolist()}))
""")
)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """The script on two processes and on one with two devices: ``(folder, [out 0, out 1, out single])``."""
    tmp_path = tmp_path_factory.mktemp("multihost")
    script = tmp_path / "run.py"
    script.write_text(SCRIPT)
    tmp_path, outs = two_processes(script, tmp_path)
    return tmp_path, outs + [one_process(script, tmp_path / "single")]


def _printed(out, tag):
    return json.loads(out.split(tag + " ")[1].splitlines()[0])


@pytest.mark.slow
def test_two_processes_give_the_numbers_of_one_and_only_process_0_writes(runs):
    tmp_path, outs = runs
    got = json.loads((tmp_path / "p0" / "results.json").read_text())
    want = json.loads((tmp_path / "single" / "results.json").read_text())
    assert got["configurations"] == want["configurations"]  # every float
    assert not os.path.exists(tmp_path / "p1") or os.listdir(tmp_path / "p1") == []
    # The workspace study: every process and the two-device process count what one device counts.
    exec(RUNS, namespace := {})
    want = namespace["workspace_counts"]()
    assert 0 < min(c for c in want if c) < 96  # some points reached by some machines only
    for out in outs:
        assert _printed(out, "REACHED") == want
    assert os.path.exists(tmp_path / "p0_workspace" / "state.npz")
    assert not os.path.exists(tmp_path / "p1_workspace") or os.listdir(tmp_path / "p1_workspace") == []


@pytest.mark.slow
def test_a_calibration_study_on_two_processes_gives_the_numbers_of_one_with_two_devices(runs):
    tmp_path, outs = runs
    # Each process calibrates its device's half of every chunk and every process ends with the
    # same numbers (the calibrations gathered); process 1 writes nothing.
    studies = [_printed(out, "STUDY") for out in outs]
    assert studies[0] == studies[1]
    assert os.path.exists(tmp_path / "p0_study" / "results.json")
    assert not os.path.exists(tmp_path / "p1_study") or os.listdir(tmp_path / "p1_study") == []
    # Against one process with two devices: the same counts. A calibration's iterates depend on
    # its batch and program at rounding level (each identified parameter within 1e-3 of its std,
    # test_multihost_calibration.py), so the means agree to within 1e-3 of the spread.
    two = studies[2]
    assert two["used"] == 4
    assert [studies[0][k] for k in ("count", "used", "status")] == [two[k] for k in ("count", "used", "status")]
    sd = np.sqrt(np.diagonal(np.array(two["cov"]), axis1=-2, axis2=-1))
    assert np.all(np.abs(np.array(two["mean"]) - np.array(studies[0]["mean"])) <= 1e-3 * sd)
