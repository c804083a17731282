"""All assembly modes per second: ``rpsjax.fds_all`` against the multi-start search a user would
write, at equal completeness.

Problems: random leg lengths in [1.75, 2.15] m (``rpsjax.testing.random_q``) on random error
sets in the paper's box (``rpsjax.testing.random_errors``): the extended model.

Peers, each in its best documented configuration for small dense problems:
- scipy: ``least_squares(method="lm")`` (MINPACK) on the 3 distance equations in the revolute
  angles (the same reduced system rpsjax polishes on; NumPy residual, analytic Jacobian,
  tolerances 1e-15), from K uniformly random starts per problem; distinct solutions with
  residual < 1e-11 m are collected.
- jax multi-start: ``rpsjax.fds`` itself (the batched LM, about 1 million solves/s) from K
  random start poses per problem, all problems and starts in one batch.

Completeness of a multi-start at K starts: the fraction of fds_all's solutions it finds. The
ratio is taken at the smallest K (of those tried) whose completeness reaches fds_all's (1.0:
across the problems no peer found a solution fds_all missed; that is checked and reported).

    python benchmarks/bench_assembly.py [--n 10000] [--scipy-problems 12] [--repeats 5]
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import numpy as np
from scipy.optimize import least_squares

import rpsjax
from rpsjax import testing


def circles(g, q):
    """Per leg ``(c, U, V)`` with ``A_i(lam) = c + U cos lam + V sin lam``, from the paper's loop (NumPy)."""
    out = []
    for i in range(3):
        b = g["r_b"][i] * np.array([np.cos(g["beta"][i]), np.sin(g["beta"][i]), 0.0])
        m = (
            testing.numpy_rotation(g["beta"][i], "z")
            @ testing.numpy_rotation(np.pi / 2 + g["zeta"][i], "x")
            @ testing.numpy_rotation(g["kappa"][i], "y")
        )
        tx, ty, tz = testing.numpy_rotation(np.pi / 2 + g["gamma"][i], "y") @ np.array([0, 0, q[i] + g["dq"][i]])
        out.append((b + m @ np.array([0, 0, tz]), m @ np.array([tx, ty, 0]), m @ np.array([-ty, tx, 0])))
    return out


def scipy_multistart(g, q, starts, rng):
    circ = circles(g, q)
    a = [g["r_p"][i] * np.array([np.cos(g["alpha"][i]), np.sin(g["alpha"][i]), 0.0]) for i in range(3)]
    pairs = ((0, 1), (1, 2), (2, 0))
    side = np.array([np.linalg.norm(a[i] - a[j]) for i, j in pairs])

    def points(lam):
        return [c + u * np.cos(x) + v * np.sin(x) for (c, u, v), x in zip(circ, lam)]

    def fun(lam):
        p = points(lam)
        return np.array([np.linalg.norm(p[i] - p[j]) for i, j in pairs]) - side

    def jac(lam):
        p = points(lam)
        dp = [-u * np.sin(x) + v * np.cos(x) for (c, u, v), x in zip(circ, lam)]
        out = np.zeros((3, 3))
        for k, (i, j) in enumerate(pairs):
            d = p[i] - p[j]
            d = d / np.linalg.norm(d)
            out[k, i] = d @ dp[i]
            out[k, j] = -d @ dp[j]
        return out

    found = []
    for x0 in rng.uniform(-np.pi, np.pi, (starts, 3)):
        r = least_squares(fun, x0, jac=jac, method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15)
        if np.max(np.abs(r.fun)) < 1e-11:
            lam = np.angle(np.exp(1j * r.x))
            if not any(gap(lam, f) < 1e-6 for f in found):
                found.append(lam)
    return found


def gap(a, b):
    return float(np.max(np.abs(np.angle(np.exp(1j * (np.asarray(a) - np.asarray(b)))))))


def completeness(found, mine):
    """Fraction of ``mine`` found, and how many found solutions ``mine`` lacks."""
    hit = sum(any(gap(m, f) < 1e-6 for f in found) for m in mine)
    extra = sum(not any(gap(f, m) < 1e-6 for m in mine) for f in found)
    return hit / max(len(mine), 1), extra


def median_time(fn, repeats):
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t)
    return float(np.median(times)), times


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=10000, help="problems in the fds_all batch")
    ap.add_argument("--scipy-problems", type=int, default=12, help="problems the scipy peer solves")
    ap.add_argument("--starts", default="25,50,100,200,400", help="multi-start sizes K tried")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--output", default=os.path.join(os.path.dirname(__file__), "results", "assembly_cpu.json"))
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    q = testing.random_q(rng, args.n)
    g = testing.random_errors(rng, args.n)

    t = time.perf_counter()
    asm = jax.block_until_ready(rpsjax.fds_all(q, g))
    first = time.perf_counter() - t
    sec, all_times = median_time(lambda: rpsjax.fds_all(q, g), args.repeats)
    count = np.asarray(asm.count)
    lam = np.asarray(asm.lam)
    result = {
        "command": "python benchmarks/bench_assembly.py "
        + " ".join(f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items() if k != "output"),
        "device": f"{jax.devices()[0].platform} x{len(jax.devices())}, {os.cpu_count()} cores",
        "problems": args.n,
        "rpsjax": {
            "seconds_median": sec,
            "seconds_all": all_times,
            "first_call_seconds": first,
            "problems_per_second": args.n / sec,
            "solutions_per_problem": np.bincount(count, minlength=17).tolist(),
            "max_residual_m": float(np.nanmax(np.asarray(asm.residual))),
        },
    }
    ks = [int(k) for k in args.starts.split(",")]

    # scipy multi-start, on the first problems
    sp = {k: {"seconds": [], "completeness": [], "extra": 0} for k in ks}
    for p in range(args.scipy_problems):
        gp = {f: np.asarray(getattr(g, f))[p] for f in rpsjax.FIELDS}
        mine = lam[p, : count[p]]
        for k in ks:
            t = time.perf_counter()
            found = scipy_multistart(gp, q[p], k, np.random.default_rng(p))
            sp[k]["seconds"].append(time.perf_counter() - t)
            c, extra = completeness(found, mine)
            sp[k]["completeness"].append(c)
            sp[k]["extra"] += extra
    result["scipy"] = {
        str(k): {
            "problems_per_second": 1 / float(np.median(v["seconds"])),
            "completeness_mean": float(np.mean(v["completeness"])),
            "all_found_fraction": float(np.mean(np.asarray(v["completeness"]) == 1.0)),
            "solutions_fds_all_missed": v["extra"],
        }
        for k, v in sp.items()
    }

    # JAX multi-start with rpsjax.fds from random start poses
    m = min(args.n, 2000)
    jx = {}
    for k in ks:
        r2 = np.random.default_rng(k)
        starts = np.concatenate(
            [
                r2.uniform(-0.5, 0.5, (m, k, 2)),
                r2.choice([-1, 1], (m, k, 1)) * r2.uniform(0.5, 2.2, (m, k, 1)),
                r2.uniform(-np.pi, np.pi, (m, k, 3)),
            ],
            -1,
        )
        qq = np.broadcast_to(q[:m, None], (m, k, 3))
        gg = rpsjax.Geometry(**{f: np.asarray(getattr(g, f))[:m, None] for f in rpsjax.FIELDS})
        sol = jax.block_until_ready(rpsjax.fds(qq, gg, start=starts))
        s2, _ = median_time(lambda: rpsjax.fds(qq, gg, start=starts), max(2, args.repeats // 2))
        lam2, ok = np.asarray(sol.lam), np.asarray(sol.converged)
        comp, extra = [], 0
        for p in range(min(m, 300)):
            found = []
            for x in lam2[p][ok[p]]:
                x = np.angle(np.exp(1j * x))
                if not any(gap(x, f) < 1e-6 for f in found):
                    found.append(x)
            c, e = completeness(found, lam[p, : count[p]])
            comp.append(c)
            extra += e
        jx[str(k)] = {
            "problems_per_second": m / s2,
            "completeness_mean": float(np.mean(comp)),
            "all_found_fraction": float(np.mean(np.asarray(comp) == 1.0)),
            "solutions_fds_all_missed": extra,
        }
    result["jax_fds_multistart"] = jx

    def at_equal(peer):
        for k in ks:
            if peer[str(k)]["all_found_fraction"] >= 1.0:
                return k, result["rpsjax"]["problems_per_second"] / peer[str(k)]["problems_per_second"]
        k = ks[-1]
        return None, result["rpsjax"]["problems_per_second"] / peer[str(k)]["problems_per_second"]

    for name in ("scipy", "jax_fds_multistart"):
        k, ratio = at_equal(result[name])
        result[name + "_equal_completeness"] = {
            "starts": k,
            "ratio": ratio,
            "note": None if k else f"no K tried reached completeness 1; ratio at K={ks[-1]}",
        }
    os.makedirs(os.path.dirname(args.output), exist_ok=True)
    with open(args.output, "w") as f:
        json.dump(result, f, indent=1)
    print(json.dumps({k: v for k, v in result.items() if k != "rpsjax"}, indent=1))
    print(json.dumps(result["rpsjax"], indent=1))


if __name__ == "__main__":
    main()
