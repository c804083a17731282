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


def in_turn(calls: dict, rounds: int, block: int, warm_s: float = 0.1):
    """``calls`` (name -> function, each waited for) timed in ``rounds`` rounds; in each round each
    is called for at least ``warm_s`` seconds (at least once) without being counted, then
    ``block`` times in a row, counted. After another function, or any pause, a call finds
    caches, code and worker threads cold, and so do the calls after it for tens of milliseconds
    (the ``warm_up`` results of ``benchmarks/bench_solve.py`` measure it): a solver called in a loop runs at the
    rate after that. The machine's slow and fast phases fall on every function alike. Returns the
    last output and the median seconds of each."""
    outs: dict = {}
    times: dict = {name: [] for name in calls}
    for _ in range(rounds):
        for name, f in calls.items():
            t_end = time.perf_counter() + warm_s
            outs[name] = jax.block_until_ready(f())
            while time.perf_counter() < t_end:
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
