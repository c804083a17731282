"""What the benchmarks share: the median time of a jitted call after a warm-up call, of several calls
timed in turn, and writing a result."""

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


def in_turn(calls: dict, rounds: int, block: int):
    """``calls`` (name -> function, each waited for) timed in ``rounds`` rounds; in each round each
    is called ``block + 1`` times in a row and the first of those calls is not counted (after
    another function, a call pays for the caches and code it finds cold; a solver called in a loop
    does not). The machine's slow and fast phases fall on every function alike. Returns the last
    output and the median seconds of each."""
    outs: dict = {}
    times: dict = {name: [] for name in calls}
    for _ in range(rounds):
        for name, f in calls.items():
            outs[name] = jax.block_until_ready(f())
            for _ in range(block):
                t0 = time.perf_counter()
                outs[name] = jax.block_until_ready(f())
                times[name].append(time.perf_counter() - t0)
    return outs, {name: float(np.median(t)) for name, t in times.items()}


def write_result(path, result: dict) -> None:
    """Write a benchmark's ``result`` as JSON to ``path`` (its folder made) and print it."""
    import json
    import os

    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w") as f:
        json.dump(result, f, indent=1)
    print(json.dumps(result, indent=1))
