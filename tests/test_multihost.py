"""Monte Carlo, the workspace study and the calibration study on several hosts, for real: two
JAX processes on localhost (``jax.distributed`` with a local coordinator and CPU collectives)
give the numbers of one process with as many devices, and of one device, and only process 0
writes files; calibrations split over four devices reach the one-device fits."""

import json
import os
import socket
import subprocess
import sys
import textwrap

import numpy as np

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
                                    np.linspace(-0.1, 0.1, 5), [-0.05, 0.0, 0.05], samples=96, chunk=32,
                                    commands="own", out=out, progress=False)
        return (st.fraction * 96).round().astype(int).tolist()
""")
SCRIPT = textwrap.dedent("""
    import sys
    import jax
    processes, pid, port, out = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3], sys.argv[4]
    if processes > 1:
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
        jax.distributed.initialize(coordinator_address=f"localhost:{port}", num_processes=processes, process_id=pid)
""") + RUNS + textwrap.dedent("""
    assert len(jax.devices()) == 2, jax.devices()
    rpsjax.montecarlo(spec, rpsjax.Geometry.nominal(), q=np.array([[1.9, 1.9, 1.9], [1.8, 2.0, 1.95]]),
                      samples=2048, chunk=512, out=out, progress=False)
    print("REACHED", json.dumps(workspace_counts(out + "_workspace")))
    import warnings
    warnings.simplefilter("ignore")
    def study(devices, folder):
        st = rpsjax.calibration_study(rpsjax.tolerance_spec({"r_b": {"bound": 1e-3}, "dq": {"bound": 1e-3}}),
                                      rpsjax.Geometry.nominal(), np.random.default_rng(0).uniform(1.8, 2.1, (12, 3)),
                                      noise=(2e-5, 1e-4), samples=4, chunk=4, validation=np.full((2, 3), 1.9),
                                      out=folder, progress=False, devices=devices)
        return {"count": st.count.tolist(), "mean": st.mean.tolist(), "cov": st.cov.tolist(),
                "used": int(st.used), "status": st.status.tolist(), "parameter_mean": st.parameter_mean.tolist()}
    print("STUDY", json.dumps(study(jax.devices(), out + "_study")))
""")


def _free_port():
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _two_processes(script, env, out):
    port = str(_free_port())
    procs = [subprocess.Popen([sys.executable, str(script), "2", str(pid), port, str(out / f"p{pid}")], env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) for pid in (0, 1)]
    return procs, [p.communicate(timeout=400)[0] for p in procs]


def test_two_processes_give_the_numbers_of_one_and_only_process_0_writes(tmp_path):
    script = tmp_path / "run.py"
    script.write_text(SCRIPT)
    env = {**os.environ, "XLA_FLAGS": ""}
    procs, outs = _two_processes(script, env, tmp_path)
    if any("Gloo context initialization failed" in o for o in outs):
        # jaxlib's Gloo rendezvous waits 30 s (not configurable) for the other process to reach
        # the first collective; on 2 cores shared with another test worker one process can lag
        # more while compiling. One more try, in fresh folders; the numbers are checked as ever.
        tmp_path = tmp_path / "again"
        tmp_path.mkdir()
        procs, outs = _two_processes(script, env, tmp_path)
    assert [p.returncode for p in procs] == [0, 0], "\n".join(o[-2000:] for o in outs)
    one = subprocess.run([sys.executable, str(script), "1", "0", "0", str(tmp_path / "single")],  # (no coordinator)
                         env={**env, "XLA_FLAGS": "--xla_force_host_platform_device_count=2"},
                         capture_output=True, text=True, timeout=400)
    assert one.returncode == 0, one.stderr[-2000:]
    got = json.loads((tmp_path / "p0" / "results.json").read_text())
    want = json.loads((tmp_path / "single" / "results.json").read_text())
    assert got["configurations"] == want["configurations"]  # every float
    assert not os.path.exists(tmp_path / "p1") or os.listdir(tmp_path / "p1") == []
    # The workspace study: every process and the two-device process count what one device counts.
    runs = {}
    exec(RUNS, runs)
    want = runs["workspace_counts"]()
    assert 0 < min(c for c in want if c) < 96  # some points reached by some machines only
    for out in outs + [one.stdout]:
        assert json.loads(out.split("REACHED ")[1].splitlines()[0]) == want
    assert os.path.exists(tmp_path / "p0_workspace" / "state.npz")
    assert not os.path.exists(tmp_path / "p1_workspace") or os.listdir(tmp_path / "p1_workspace") == []
    # The calibration study: each process calibrates its device's half of every chunk and every
    # process ends with the same numbers (the calibrations gathered); process 1 writes nothing.
    studies = [json.loads(o.split("STUDY ")[1].splitlines()[0]) for o in outs + [one.stdout]]
    assert studies[0] == studies[1]
    assert os.path.exists(tmp_path / "p0_study" / "results.json")
    assert not os.path.exists(tmp_path / "p1_study") or os.listdir(tmp_path / "p1_study") == []
    # Against one process with two devices: the same counts. A calibration's iterates depend on
    # its batch and program at rounding level (each identified parameter within 1e-3 of its std,
    # test_calibrations_split_over_four_devices_reach_the_one_device_fits), so the means agree
    # to within 1e-3 of the spread.
    two = studies[2]
    assert two["used"] == 4
    assert [studies[0][k] for k in ("count", "used", "status")] == [two[k] for k in ("count", "used", "status")]
    sd = np.sqrt(np.diagonal(np.array(two["cov"]), axis1=-2, axis2=-1))
    assert np.all(np.abs(np.array(two["mean"]) - np.array(studies[0]["mean"])) <= 1e-3 * sd)


CALIBRATIONS = textwrap.dedent("""
    import json, warnings
    import jax
    import numpy as np
    import rpsjax
    from rpsjax import testing
    warnings.simplefilter("ignore")
    rng = np.random.default_rng(3)
    true, frames = testing.random_errors(rng, 7), testing.random_frames(rng, 7)
    q = testing.reachable_q(rng, true, 16)
    measured, _ = testing.simulate(q, true, frames, noise=(2e-5, 1e-4), rng=rng)
    kw = dict(sigma=(2e-5, 1e-4), max_steps=50)
    one = rpsjax.calibrate(q, measured, rpsjax.Geometry.nominal(), **kw)
    four = rpsjax.calibrate(q, measured, rpsjax.Geometry.nominal(), devices=jax.devices(), **kw)
    nominal = np.asarray(rpsjax.parameters(rpsjax.Geometry.nominal()))
    def cost(r):  # the fitted objective: the weighted data and the prior's rows (on the 22 errors)
        std = r.prior_std[:22]
        prior = np.where(std > 0, (r.parameters[:, :22] - nominal) / np.where(std > 0, std, 1.0), 0.0)
        return 0.5 * (np.sum((r.residuals / np.repeat(kw["sigma"], 3)) ** 2, (-1, -2)) + np.sum(prior ** 2, -1))
    free = one.free
    print("RESULT", json.dumps({"devices": len(jax.devices()), "status": [one.status.tolist(), four.status.tolist()],
        "cost": [cost(one).tolist(), cost(four).tolist()],
        "in_std": float(np.max(np.abs(one.parameters - four.parameters)[:, free] / one.std[:, free]))}))
""")


def test_calibrations_split_over_four_devices_reach_the_one_device_fits():
    # 7 calibrations on 4 forced CPU devices (padded to 8, two per device) against one device.
    out = subprocess.run([sys.executable, "-c", CALIBRATIONS], capture_output=True, text=True, timeout=400,
                         env={**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=4"})
    assert out.returncode == 0, out.stderr[-2000:]
    got = json.loads(out.stdout.split("RESULT ")[1])
    assert got["devices"] == 4
    assert got["status"][0] == got["status"][1] == [0] * 7
    # A calibration's iterates depend on its batch at rounding level; the final objectives agree to
    # their resolution (the FDS solves to 16 ulps of 1 m: 1.8e-10 per weighted component, about
    # 3e-10 of the cost relative), and a cost difference d moves a parameter by at most
    # sqrt(2 d) standard deviations along the flattest direction.
    one, four = np.array(got["cost"])
    np.testing.assert_allclose(four, one, rtol=1e-9)
    assert got["in_std"] <= np.sqrt(2 * 1e-9 * one.max())
