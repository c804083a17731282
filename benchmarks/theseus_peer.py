"""Theseus (PyTorch) as a peer of the solve benchmark: the paper's 9 loop equations in a
``CostFunction``, with a hand-written analytic Jacobian or by ``AutoDiffCostFunction``, solved
by ``th.LevenbergMarquardt`` over the whole batch (float64, CPU).

The geometry's constant factors (base and platform points, each revolute frame and prismatic
axis) are computed once per batch, outside the cost, as a user tuning Theseus would. Install
(not in the test extra; see docs/benchmarks.md):

    pip install -e '.[bench]' && pip install --no-build-isolation --no-deps theseus-ai==0.2.3
"""

from __future__ import annotations

import itertools

import numpy as np

#: Configurations tried (the documented options that matter for one small dense cost):
#: cost (analytic Jacobian or autodiff under vmap), linear solver, damping, threads.
#: ``vectorize`` batches cost functions of one type; with a single cost it changes nothing.
CONFIGS = [
    dict(cost=c, solver=s, adaptive=a, threads=t)
    for c, s, a, t in itertools.product(("analytic", "autodiff"), ("CholeskyDenseSolver", "LUDenseSolver"), (True, False), (2, 1))
]


def _rot(angle, axis):
    import torch

    c, s = torch.cos(angle), torch.sin(angle)
    o, z = torch.ones_like(c), torch.zeros_like(c)
    rows = {
        "x": ((o, z, z), (z, c, -s), (z, s, c)),
        "y": ((c, z, s), (z, o, z), (-s, z, c)),
        "z": ((c, -s, z), (s, c, z), (z, z, o)),
    }[axis]
    return torch.stack([torch.stack(r, -1) for r in rows], -2)


def _constants(geom: dict, batch: int):
    """Per-problem constants ``(B, 3, ...)`` from NumPy geometry fields ``(3,)`` or ``(B, 3)``."""
    import torch

    g = {k: torch.as_tensor(np.broadcast_to(v, (batch, 3)).copy(), dtype=torch.float64) for k, v in geom.items()}
    zero = torch.zeros_like(g["r_b"])
    b = torch.stack([g["r_b"] * torch.cos(g["beta"]), g["r_b"] * torch.sin(g["beta"]), zero], -1)
    a = torch.stack([g["r_p"] * torch.cos(g["alpha"]), g["r_p"] * torch.sin(g["alpha"]), zero], -1)
    frame = _rot(g["beta"], "z") @ _rot(np.pi / 2 + g["zeta"], "x") @ _rot(g["kappa"], "y")  # (B, 3, 3, 3)
    return b, a, frame, torch.cos(g["gamma"]), torch.sin(g["gamma"]), g["dq"]


def _parts(kind, u, known, consts):
    import torch

    b, a, frame, cg, sg, dq = consts
    if kind == "fds":
        x, y, z, psi, theta, phi = u[:, :6].unbind(-1)
        q = known
    else:
        x, y, phi = u[:, 0], u[:, 1], u[:, 2]
        z, psi, theta = known.unbind(-1)
        q = u[:, 3:6]
    lam = u[:, 6:9]
    rz, rx, ry = _rot(phi, "z"), _rot(psi, "x"), _rot(theta, "y")
    t = ry @ rx @ rz
    cl, sl = torch.cos(lam), torch.sin(lam)
    w = torch.stack([cl * cg, sl * cg, -sg], -1)  # Rz(lam) Ry(pi/2 + gamma) e_z, (B, 3, 3)
    dw = torch.stack([-sl * cg, cl * cg, torch.zeros_like(cl)], -1)
    direction = (frame @ w[..., None])[..., 0]
    length = q + dq
    p = torch.stack([x, y, z], -1)
    ta = torch.einsum("bij,bkj->bki", t, a)
    error = (b + direction * length[..., None] - p[:, None, :] - ta).reshape(-1, 9)
    return error, (rx, ry, rz, psi, theta, phi, direction, (frame @ dw[..., None])[..., 0], length)


def _jacobian(kind, u, known, consts):
    import torch

    error, (rx, ry, rz, psi, theta, phi, direction, ddir, length) = _parts(kind, u, known, consts)
    a = consts[1]
    batch = u.shape[0]

    def d(ang, axis):
        return _rot(ang + np.pi / 2, axis) * torch.tensor(  # the derivative of a rotation
            {
                "x": [[0, 0, 0], [0, 1, 1], [0, 1, 1]],
                "y": [[1, 0, 1], [0, 0, 0], [1, 0, 1]],
                "z": [[1, 1, 0], [1, 1, 0], [0, 0, 0]],
            }[axis],
            dtype=torch.float64,
        )

    dts = {"psi": ry @ d(psi, "x") @ rz, "theta": d(theta, "y") @ rx @ rz, "phi": ry @ rx @ d(phi, "z")}
    jac = torch.zeros(batch, 3, 3, 9, dtype=torch.float64)
    eye = torch.eye(3, dtype=torch.float64)
    if kind == "fds":
        jac[..., 0:3] = -eye
        for col, name in ((3, "psi"), (4, "theta"), (5, "phi")):
            jac[..., col] = -torch.einsum("bij,bkj->bki", dts[name], a)
    else:
        jac[..., 0:2] = -eye[:, :2]
        jac[..., 2] = -torch.einsum("bij,bkj->bki", dts["phi"], a)
        for i in range(3):
            jac[:, i, :, 3 + i] = direction[:, i]
    for i in range(3):
        jac[:, i, :, 6 + i] = ddir[:, i] * length[:, i, None]
    return error, jac.reshape(batch, 9, 9)


def solver(kind, known, geom: dict, config: dict, tol: float = 1e-12, max_iterations: int = 100):
    """A Theseus LM for a batch: ``known (B, 3)`` NumPy, ``geom`` NumPy fields. Returns
    ``solve(u0) -> (u (B, 9) NumPy, iterations (B,) NumPy)``."""
    import theseus as th
    import torch

    torch.set_num_threads(config["threads"])
    batch = known.shape[0]
    consts = _constants(geom, batch)
    k = torch.as_tensor(np.asarray(known), dtype=torch.float64)
    u = th.Vector(9, name="u", dtype=torch.float64)
    weight = th.ScaleCostWeight(torch.ones(1, dtype=torch.float64))

    class Loop(th.CostFunction):
        def __init__(self, var, name=None):
            super().__init__(weight, name=name)
            self.var = var
            self.register_optim_vars(["var"])

        def error(self):
            return _parts(kind, self.var.tensor, k, consts)[0]

        def jacobians(self):
            e, j = _jacobian(kind, self.var.tensor, k, consts)
            return [j], e

        def dim(self):
            return 9

        def _copy_impl(self, new_name=None):
            return Loop(self.var.copy(), name=new_name)

    if config["cost"] == "analytic":
        cost = Loop(u)
    else:
        # Under vmap each problem's data must be an auxiliary variable, split with the batch.
        aux = [th.Variable(x, name=f"aux{i}") for i, x in enumerate((k,) + consts)]

        def err(optim_vars, aux_vars):
            return _parts(
                kind,
                optim_vars[0].tensor,
                aux_vars[0].tensor,
                tuple(a.tensor for a in aux_vars[1:]),
            )[0]

        cost = th.AutoDiffCostFunction([u], err, 9, aux_vars=aux, cost_weight=weight, autograd_mode="vmap")
    objective = th.Objective(dtype=torch.float64)
    objective.add(cost)
    # The error metric is half the sum of squares: 1e-12 m per equation is about 5e-24.
    lm = th.LevenbergMarquardt(
        objective,
        getattr(th, config["solver"]),
        max_iterations=max_iterations,
        abs_err_tolerance=0.5 * tol * tol,
        rel_err_tolerance=1e-30,
    )
    layer = th.TheseusLayer(lm)

    def solve(u0):
        with torch.no_grad():
            sol, info = layer.forward(
                {"u": torch.as_tensor(np.asarray(u0), dtype=torch.float64)},
                optimizer_kwargs={
                    "adaptive_damping": config["adaptive"],
                    "damping": 1e-3,
                    "track_best_solution": False,
                    "verbose": False,
                },
            )
        iters = np.asarray(info.converged_iter)
        return sol["u"].numpy(), np.where(iters < 0, max_iterations, iters)

    return solve
