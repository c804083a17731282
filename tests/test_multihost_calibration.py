"""Calibrations on several devices: calibrations split over four forced CPU devices reach the
one-device fits (the calibration study on several hosts: test_multihost.py)."""

import json
import textwrap

import numpy as np
import pytest
from multihost import one_process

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
