"""Calibrations per second inside a calibration study, against the plain batched
``rpsjax.calibrate`` on the same problems, and the study's memory against its sample count.

Both sides calibrate batches of the same size (``--chunk``) of 30-configuration pose
calibrations of the same kind of problem: true manipulators drawn from the same spec
(figures/montecarlo/spec.json, by ``monte_carlo.sample_errors``), instruments anywhere in
``rpsjax._frames.INSTRUMENT_BOX``, the same noise. The plain side gets its measurements
ready-made (``rpsjax.testing.simulate``) and is timed on ``calibrate`` alone; the study does everything (draws, simulation, calibration, validation at
75 configurations, statistics, checkpoints). Medians of ``--repeats``; the first call of each is
reported apart (compilation). Memory: the peak resident size of a fresh process running a study
of ``chunk`` and of ``8 * chunk`` samples.

    python benchmarks/bench_calibration_study.py [--chunk 256] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time

import jax
import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
NOISE = (2e-5, 1e-4)
N = 30


def _study(samples, chunk, out=None):
    import rpsjax
    from rpsjax import _calibration as cs
    from rpsjax import _tolerance as tolerance
    from rpsjax import testing

    spec = tolerance.load_tolerance_spec(os.path.join(ROOT, "figures", "montecarlo", "spec.json"))
    q = testing.random_q(np.random.default_rng(0), N)
    return cs.calibration_study(
        spec,
        rpsjax.Geometry.nominal(),
        q,
        noise=NOISE,
        samples=samples,
        seed=2,
        prior=None,
        run=rpsjax.RunSettings(out=out, overwrite=out is not None, chunk=chunk, progress=False),
    )


def memory(samples, chunk):
    """Run in a child process: a study, then print the peak resident size (MiB)."""
    _study(samples, chunk)
    print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--chunk", type=int, default=256)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--memory-child", nargs=2, type=int, help=argparse.SUPPRESS)
    args = ap.parse_args()
    import rpsjax

    rpsjax.enable_compilation_cache()
    if args.memory_child:
        memory(*args.memory_child)
        return
    from rpsjax import _calibration as cal
    from rpsjax import _monte_carlo as mc
    from rpsjax import _tolerance as tolerance
    from rpsjax import testing

    c = args.chunk
    rng = np.random.default_rng(1)
    spec = tolerance.load_tolerance_spec(os.path.join(ROOT, "figures", "montecarlo", "spec.json"))
    delta = mc.sample_errors(
        jax.random.PRNGKey(5), jax.numpy.arange(c), jax.numpy.asarray(spec.bound), jax.numpy.asarray(spec.sigma)
    )
    true = rpsjax._geometry.add_errors(rpsjax.Geometry.nominal(), delta)
    frames = testing.random_frames(rng, c)
    q = np.broadcast_to(testing.random_q(np.random.default_rng(0), N), (c, N, 3)).copy()
    measured, _ = testing.simulate(q, true, frames, noise=NOISE, rng=rng)
    nominal = rpsjax.Geometry.nominal()

    def timed(fn):
        t = time.perf_counter()
        fn()
        return time.perf_counter() - t

    plain_first = timed(lambda: cal.calibrate(q, measured, nominal, sigma=NOISE, prior=None, loss="linear"))
    plain = [
        timed(lambda: cal.calibrate(q, measured, nominal, sigma=NOISE, prior=None, loss="linear")) for _ in range(args.repeats)
    ]
    samples = 4 * c
    with tempfile.TemporaryDirectory() as tmp:
        study_first = timed(lambda: _study(c, c, os.path.join(tmp, "s")))
        study = [timed(lambda: _study(samples, c, os.path.join(tmp, "s"))) for _ in range(args.repeats)]
    plain_rate = c / float(np.median(plain))
    study_rate = samples / float(np.median(study))
    mem = {}
    for s in (c, 8 * c):
        out = subprocess.run(
            [sys.executable, __file__, "--memory-child", str(s), str(c)], capture_output=True, text=True, check=True
        )
        mem[s] = float(out.stdout.strip().splitlines()[-1])
    result = {
        "benchmark": "calibration_study",
        "device": "cpu",
        "chunk": c,
        "configurations": N,
        "validation": 75,
        "noise": list(NOISE),
        "plain_calibrate": {"seconds_all": plain, "calibrations_per_second": plain_rate, "first_call_seconds": plain_first},
        "study": {
            "samples": samples,
            "seconds_all": study,
            "calibrations_per_second": study_rate,
            "first_call_seconds": study_first,
        },
        "overhead": plain_rate / study_rate - 1.0,
        "peak_rss_mib": {str(k): v for k, v in mem.items()},
        "command": " ".join(["python", "benchmarks/bench_calibration_study.py", *sys.argv[1:]]),
    }
    os.makedirs(os.path.join(ROOT, "benchmarks", "results"), exist_ok=True)
    with open(os.path.join(ROOT, "benchmarks", "results", "calibration_study_cpu.json"), "w") as f:
        json.dump(result, f, indent=1)
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
