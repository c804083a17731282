"""Calibrations on several devices and hosts: calibrations split over four forced CPU devices
reach the one-device fits; a calibration study on two JAX processes on localhost gives every
process the same numbers, those of one process with two devices, and only process 0 writes."""

import json
import os
import textwrap

import numpy as np
import pytest
from multihost import PROLOGUE, one_process, two_processes

STUDY = PROLOGUE + textwrap.dedent("""
    import json
    import warnings
    import numpy as np
    import rpsjax
    warnings.simplefilter("ignore")
    if processes > 1:  # the Gloo context now, not at the first gather after the compiles (a 30 s rendezvous)
        from jax.experimental import multihost_utils
        multihost_utils.sync_global_devices("start")
    def study(devices, folder):
        st = rpsjax.calibration_study(rpsjax.tolerance_spec({"r_b": {"bound": 1e-3}, "dq": {"bound": 1e-3}}),
                                      rpsjax.Geometry.nominal(), np.random.default_rng(0).uniform(1.8, 2.1, (12, 3)),
                                      noise=(2e-5, 1e-4), samples=4, validation=np.full((2, 3), 1.9),
                                      run=rpsjax.RunSettings(out=folder, chunk=4, progress=False, devices=devices))
        return {"count": st.count.tolist(), "mean": st.mean.tolist(), "cov": st.cov.tolist(),
                "used": int(st.used), "status": st.status.tolist(), "parameter_mean": st.parameter_mean.tolist()}
    print("STUDY", json.dumps(study(jax.devices(), out + "_study")))
""")


@pytest.mark.slow
def test_a_study_on_two_processes_gives_the_numbers_of_one_with_two_devices(tmp_path):
    script = tmp_path / "study.py"
    script.write_text(STUDY)
    tmp_path, outs = two_processes(script, tmp_path)
    one = one_process(script, tmp_path / "single")
    # The calibration study: each process calibrates its device's half of every chunk and every
    # process ends with the same numbers (the calibrations gathered); process 1 writes nothing.
    studies = [json.loads(o.split("STUDY ")[1].splitlines()[0]) for o in outs + [one]]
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


@pytest.mark.slow
def test_calibrations_split_over_four_devices_reach_the_one_device_fits(tmp_path):
    # 7 calibrations on 4 forced CPU devices (padded to 8, two per device) against one device.
    script = tmp_path / "calibrations.py"
    script.write_text(CALIBRATIONS)
    got = json.loads(one_process(script, tmp_path / "out", devices=4).split("RESULT ")[1])
    assert got["devices"] == 4
    assert got["status"][0] == got["status"][1] == [0] * 7
    # A calibration's iterates depend on its batch at rounding level; the final objectives agree to
    # their resolution (the FDS solves to 16 ulps of 1 m: 1.8e-10 per weighted component, about
    # 3e-10 of the cost relative), and a cost difference d moves a parameter by at most
    # sqrt(2 d) standard deviations along the flattest direction.
    one, four = np.array(got["cost"])
    np.testing.assert_allclose(four, one, rtol=1e-9)
    assert got["in_std"] <= np.sqrt(2 * 1e-9 * one.max())
