"""Implicit differentiation of the solves against finite differences and across modes."""

import jax
import jax.numpy as jnp
import numpy as np
from conftest import STRAGGLER_GEOMETRY, STRAGGLER_Q, take

import rpsjax
from rpsjax.testing import assert_matches_differences, central_difference

FIELDS_CHECKED = ("zeta", "gamma", "kappa", "beta", "r_p", "dq")


def test_fds_pose_gradient_matches_finite_differences(batch):
    # One Jacobian with respect to six fields at once (one trace), checked per field.
    task, geom, sol = batch
    i = 3
    g0, q0 = take(geom, i), sol.q[i]
    x0 = np.concatenate([np.asarray(getattr(g0, f)) for f in FIELDS_CHECKED])
    f = lambda v: rpsjax.fds(q0, g0.replace(**{f: v[3 * k : 3 * k + 3] for k, f in enumerate(FIELDS_CHECKED)})).pose  # noqa: E731
    jac = np.asarray(jax.jacfwd(f)(jnp.asarray(x0)))
    for k, field in enumerate(FIELDS_CHECKED):
        h = 1e-7 if field in ("r_p", "dq") else 1e-6
        fk = lambda v: f(np.concatenate([x0[: 3 * k], v, x0[3 * k + 3 :]]))  # noqa: E731
        assert_matches_differences(jac[:, 3 * k : 3 * k + 3], central_difference(fk, x0[3 * k : 3 * k + 3], h))
    np.testing.assert_allclose(np.asarray(jax.jacrev(f)(jnp.asarray(x0))), jac, atol=1e-10, rtol=0)


def test_ids_gradient_wrt_task_and_geometry(batch):
    task, geom, sol = batch
    g0 = take(geom, 5)
    f = lambda t: jnp.concatenate([rpsjax.ids(t, g0).pose, rpsjax.ids(t, g0).q, rpsjax.ids(t, g0).lam])  # noqa: E731
    jac = np.asarray(jax.jacfwd(f)(jnp.asarray(task[5])))
    assert_matches_differences(jac, central_difference(f, task[5], 1e-6))
    np.testing.assert_allclose(np.asarray(jax.jacrev(f)(jnp.asarray(task[5]))), jac, atol=1e-10, rtol=0)


def test_vmap_of_grad_and_grad_of_batched_loss(batch):
    task, geom, sol = batch
    g0 = take(geom, 0)
    loss = lambda q: jnp.sum(rpsjax.fds(q, g0).pose[:3] ** 2)  # noqa: E731
    qs = sol.q[:4]
    per = jax.vmap(jax.grad(loss))(qs)
    grad_one = jax.jit(jax.grad(loss))  # one compile for the four problems
    one = jnp.stack([grad_one(qs[k]) for k in range(4)])
    np.testing.assert_allclose(per, one, atol=1e-12)
    batched = lambda gamma: jnp.sum(rpsjax.fds(qs, g0.replace(gamma=gamma)).pose ** 2)  # noqa: E731
    g_rev = jax.grad(batched)(g0.gamma)  # (forward vs reverse mode: the FDS gradient test)
    assert_matches_differences(np.asarray(g_rev)[None], central_difference(batched, g0.gamma, 1e-6)[None])


def test_unconverged_problem_gives_zero_gradient_not_nan(batch):
    task, geom, sol = batch
    g_bad = rpsjax.Geometry(**{k: jnp.asarray(v) for k, v in STRAGGLER_GEOMETRY.items()})
    qs = jnp.stack([sol.q[0], jnp.asarray(STRAGGLER_Q)])
    g = jax.tree_util.tree_map(lambda a, b: jnp.stack([a, b]), take(geom, 0), g_bad)
    loss = lambda qs: jnp.sum(rpsjax.fds(qs, g).pose)  # noqa: E731
    grad = np.asarray(jax.grad(loss)(qs))
    assert np.all(np.isfinite(grad))
    assert np.all(grad[1] == 0) and np.any(grad[0] != 0)
    good_alone = jax.grad(lambda q: jnp.sum(rpsjax.fds(q, take(geom, 0)).pose))(sol.q[0])
    np.testing.assert_allclose(grad[0], good_alone, atol=1e-12)
