"""Monte Carlo and the workspace study on several hosts, for real: two JAX processes on localhost
(``jax.distributed`` with a local coordinator and CPU collectives) give the numbers of one
process with as many devices, and of one device, and only process 0 writes files."""

import json
import os
import textwrap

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
    assert len(jax.devices()) == 2, jax.devices()
    rpsjax.montecarlo(spec, rpsjax.Geometry.nominal(), q=np.array([[1.9, 1.9, 1.9], [1.8, 2.0, 1.95]]),
                      samples=2048, run=rpsjax.RunSettings(out=out, chunk=512, progress=False))
    print("REACHED", json.dumps(workspace_counts(out + "_workspace")))
""")
)


@pytest.mark.slow
def test_two_processes_give_the_numbers_of_one_and_only_process_0_writes(tmp_path):
    script = tmp_path / "run.py"
    script.write_text(SCRIPT)
    tmp_path, outs = two_processes(script, tmp_path)
    one = one_process(script, tmp_path / "single")
    got = json.loads((tmp_path / "p0" / "results.json").read_text())
    want = json.loads((tmp_path / "single" / "results.json").read_text())
    assert got["configurations"] == want["configurations"]  # every float
    assert not os.path.exists(tmp_path / "p1") or os.listdir(tmp_path / "p1") == []
    # The workspace study: every process and the two-device process count what one device counts.
    runs = {}
    exec(RUNS, runs)
    want = runs["workspace_counts"]()
    assert 0 < min(c for c in want if c) < 96  # some points reached by some machines only
    for out in outs + [one]:
        assert json.loads(out.split("REACHED ")[1].splitlines()[0]) == want
    assert os.path.exists(tmp_path / "p0_workspace" / "state.npz")
    assert not os.path.exists(tmp_path / "p1_workspace") or os.listdir(tmp_path / "p1_workspace") == []
