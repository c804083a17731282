"""A "true" manipulator simulated in NumPy and scipy only (rpsjax's solver is not used), for
tests that calibrate it and then command it: errors of about 1 mm and 1 deg, an instrument
placed at random, tracker noise of 20 um and 0.1 mrad."""

import numpy as np
from scipy.optimize import least_squares

from rpsjax.testing import numpy_loop_jacobian, numpy_rotation

NOISE = (2e-5, 1e-4)  # tracker: position (m), angle (rad)
ANGLE, LENGTH = np.radians(1.0), 1e-3
NOMINAL = {
    "r_b": np.full(3, 1.0),
    "r_p": np.full(3, 0.5),
    "alpha": np.radians([0.0, 120.0, 240.0]),
    "beta": np.radians([0.0, 120.0, 240.0]),
    "zeta": np.zeros(3),
    "kappa": np.zeros(3),
    "gamma": np.zeros(3),
    "dq": np.zeros(3),
}


def _rotation(psi, theta, phi):
    return numpy_rotation(theta, "y") @ numpy_rotation(psi, "x") @ numpy_rotation(phi, "z")


def machine(rng) -> dict:
    """A true geometry (NumPy fields) and instrument frames: errors of +-1 mm and +-1 deg."""
    g = {k: v.copy() for k, v in NOMINAL.items()}
    for f in ("zeta", "kappa", "gamma"):
        g[f] = rng.choice([-1, 1], 3) * rng.uniform(0.5, 1.0, 3) * ANGLE
    for f in ("alpha", "beta"):
        g[f][1:] += rng.choice([-1, 1], 2) * rng.uniform(0.5, 1.0, 2) * ANGLE
    for f in ("r_b", "r_p", "dq"):
        g[f] += rng.choice([-1, 1], 3) * rng.uniform(0.5, 1.0, 3) * LENGTH
    base = np.concatenate([rng.uniform(-3, 3, 3), rng.uniform(-0.5, 0.5, 2), rng.uniform(-np.pi, np.pi, 1)])
    platform = np.concatenate([rng.uniform(-0.1, 0.1, 3), rng.uniform(-0.3, 0.3, 3)])
    return {"geometry": g, "base": base, "platform": platform}


def fds(q, g: dict):
    """``(pose (6,), converged)`` of the true machine at legs ``q (3,)``, by scipy from the equal-leg pose."""
    z0 = np.sqrt(np.mean(q) ** 2 - 0.25)
    u0 = np.array([0.0, 0.0, z0, 0.0, 0.0, 0.0, *(np.arctan2(z0, 0.5) + np.zeros(3))])

    def fun(u):
        return numpy_loop_jacobian(u[:6], q, u[6:], g)[0]

    def jac(u):
        _, d_pose, _, d_lam = numpy_loop_jacobian(u[:6], q, u[6:], g)
        return np.concatenate([d_pose, d_lam], 1)

    sol = least_squares(fun, u0, jac=jac, method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15)
    return sol.x[:6], bool(np.max(np.abs(sol.fun)) < 1e-11)


def reading(pose, m: dict) -> np.ndarray:
    """The tracker's noise-free reading ``(x, y, z, psi, theta, phi)`` of {P} in {W}."""
    rb, rp = _rotation(*m["base"][3:]), _rotation(*pose[3:])
    rm = _rotation(*m["platform"][3:])
    t = m["base"][:3] + rb @ (pose[:3] + rp @ m["platform"][:3])
    r = rb @ rp @ rm
    return np.array(
        [*t, np.arctan2(-r[1, 2], np.hypot(r[0, 2], r[2, 2])), np.arctan2(r[0, 2], r[2, 2]), np.arctan2(r[1, 0], r[1, 1])]
    )


def measure(rng, m: dict, q) -> np.ndarray:
    """Noisy readings ``(N, 6)`` at legs ``q (N, 3)`` (a random rotation of NOISE[1] per axis)."""
    out = []
    for qi in q:
        pose, ok = fds(qi, m["geometry"])
        assert ok
        clean = reading(pose, m)
        w = rng.normal(size=3) * NOISE[1]
        r = _rotation(*clean[3:])
        angle = np.linalg.norm(w)
        k = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]) / angle
        rot = np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k
        rr = rot @ r
        out.append(
            [
                *(clean[:3] + rng.normal(size=3) * NOISE[0]),
                np.arctan2(-rr[1, 2], np.hypot(rr[0, 2], rr[2, 2])),
                np.arctan2(rr[0, 2], rr[2, 2]),
                np.arctan2(rr[1, 0], rr[1, 1]),
            ]
        )
    return np.array(out)


def commanded_error(q, tasks, m: dict):
    """How far the true platform lands from each task ``(z, psi, theta)`` when its legs are set to
    ``q (N, 3)``: ``(position m, angle rad)`` per task, the worst of z and of psi, theta."""
    err = []
    for qi, t in zip(q, tasks):
        pose, ok = fds(qi, m["geometry"])
        err.append([abs(pose[2] - t[0]), np.max(np.abs(pose[3:5] - t[1:]))] if ok else [np.inf, np.inf])
    return np.array(err)
