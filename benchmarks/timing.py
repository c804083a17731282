"""What the benchmarks share: the median time of a jitted call, after a warm-up call."""

import time

import jax
import numpy as np


def timed(fn, repeats):
    """``(fn()'s result, median seconds of `repeats` calls)``, each waited for, after one warm-up call."""
    jax.block_until_ready(fn())
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t0)
    return out, float(np.median(ts))


def write_result(path, result: dict) -> None:
    """Write a benchmark's ``result`` as JSON to ``path`` (its folder made) and print it."""
    import json
    import os

    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w") as f:
        json.dump(result, f, indent=1)
    print(json.dumps(result, indent=1))
