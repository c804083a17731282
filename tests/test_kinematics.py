"""Kinematics against closed forms written independently of the library."""

import numpy as np
import pytest

import rpsjax


def rx(a):
    return np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])


def ry(a):
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


def rz(a):
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


def test_platform_rotation_is_ry_rx_rz():
    rng = np.random.default_rng(0)
    for psi, theta, phi in rng.uniform(-1, 1, (5, 3)):
        np.testing.assert_allclose(rpsjax.platform_rotation(psi, theta, phi), ry(theta) @ rx(psi) @ rz(phi), atol=1e-15)


def test_leg_joints_match_the_papers_product_of_rotations():
    rng = np.random.default_rng(1)
    g = rpsjax.Geometry.nominal(
        zeta=rng.normal(0, 0.05, 3), kappa=rng.normal(0, 0.05, 3), gamma=rng.normal(0, 0.05, 3), dq=rng.normal(0, 1e-3, 3)
    )
    q, lam = rng.uniform(1.8, 2.1, 3), rng.uniform(1.4, 1.8, 3)
    got = np.asarray(rpsjax.leg_joints(q, lam, g))
    for i in range(3):
        b = float(g.r_b[i]) * np.array([np.cos(g.beta[i]), np.sin(g.beta[i]), 0])
        rot = rz(g.beta[i]) @ rx(np.pi / 2 + g.zeta[i]) @ ry(g.kappa[i]) @ rz(lam[i]) @ ry(np.pi / 2 + g.gamma[i])
        np.testing.assert_allclose(got[i], b + rot @ [0, 0, q[i] + g.dq[i]], atol=1e-15)


def test_symmetric_closed_form(nominal):
    rng = np.random.default_rng(2)
    task = np.stack([rng.uniform(1.6, 2.1, 50), rng.uniform(-0.3, 0.3, 50), rng.uniform(-0.3, 0.3, 50)], -1)
    pose = np.asarray(rpsjax.ids_ideal(task, nominal).pose)
    z, psi, theta = task.T
    phi = np.arctan2(np.sin(theta) * np.sin(psi), np.cos(theta) + np.cos(psi))
    t = np.stack([ry(th) @ rx(ps) @ rz(ph) for ps, th, ph in zip(psi, theta, phi)])
    np.testing.assert_allclose(pose[:, 5], phi, atol=1e-15)
    np.testing.assert_allclose(pose[:, 0], 0.25 * (t[:, 0, 0] - t[:, 1, 1]), atol=1e-15)
    np.testing.assert_allclose(pose[:, 1], -0.5 * t[:, 1, 0], atol=1e-15)


def test_tip_only_and_equal_legs(nominal):
    psi = 0.2
    pose = np.asarray(rpsjax.ids_ideal([1.9, psi, 0.0], nominal).pose)
    np.testing.assert_allclose(pose, [0.25 * (1 - np.cos(psi)), 0, 1.9, psi, 0, 0], atol=1e-15)
    sol = rpsjax.fds(np.full(3, 1.956), nominal)
    np.testing.assert_allclose(np.asarray(sol.pose), [0, 0, np.sqrt(1.956**2 - 0.5**2), 0, 0, 0], atol=1e-13)
    assert abs(float(sol.pose[2]) - 1.891) < 5e-4  # the paper's Case 1: z = 1.891 m


@pytest.mark.parametrize("beta", [(0.0, 2.0, 4.3), (0.0, 1.7, 3.9), (0.0, np.pi / 2, 3 * np.pi / 2)])
def test_ideal_closed_form_any_branch_angles(beta):
    """Unequal angles (incl. tan(beta) undefined at 90 deg): each leg stays in its vertical plane."""
    g = rpsjax.Geometry.nominal(beta=beta, alpha=np.add(beta, [0, 0.02, -0.01]), r_p=[0.5, 0.52, 0.49])
    rng = np.random.default_rng(3)
    task = np.stack([rng.uniform(1.6, 2.1, 20), rng.uniform(-0.2, 0.2, 20), rng.uniform(-0.2, 0.2, 20)], -1)
    sol = rpsjax.ids_ideal(task, g)
    a = np.asarray(rpsjax.spherical_joints(sol.pose, g))
    n = np.stack([-np.sin(beta), np.cos(beta), np.zeros(3)], -1)
    assert np.max(np.abs(np.sum(a * n, -1))) < 1e-14
    assert float(np.max(sol.residual)) < 1e-14  # the loop closes with the returned q, lam
    assert np.all(np.abs(np.asarray(sol.pose[:, 5])) < 0.5)  # working mode, not phi + pi


def test_joint_displacement_metric_and_its_gradient_at_zero():
    import jax

    a = np.arange(9.0).reshape(3, 3)
    b = a + np.array([[3.0, 4.0, 0.0], [0, 0, 0], [1.0, 0, 0]])
    assert float(rpsjax.joint_displacement(a, b)) == pytest.approx(6.0)
    grad = jax.grad(lambda x: rpsjax.joint_displacement(x, a))(a)
    assert np.all(np.isfinite(grad)) and np.all(grad == 0)


def test_cos_sin_against_numpy_per_element():
    """The polynomial cosine and sine every kinematic function uses: 1 ulp from numpy's, the
    library functions beyond their range, and each element independent of its batch."""
    import jax
    import jax.numpy as jnp

    from rpsjax._fusion import POLY_LIMIT, cos_sin

    rng = np.random.default_rng(5)
    near = np.concatenate(
        [
            rng.uniform(-4, 4, 20000),
            rng.uniform(-POLY_LIMIT, POLY_LIMIT, 20000),
            np.arange(-40, 41) * np.pi / 4,
            [0.0, -0.0, 1e-300, 5e-324],
        ]
    )
    c, s = (np.asarray(v) for v in cos_sin(jnp.asarray(near)))
    for got, want in ((c, np.cos(near)), (s, np.sin(near))):
        assert np.all(np.abs(got - want) <= np.spacing(np.abs(want)))
    far = np.array([POLY_LIMIT, -3e7, 1e300, np.inf, -np.inf, np.nan])
    mixed = np.concatenate([near[:500], far])
    c, s = cos_sin(jnp.asarray(mixed))
    np.testing.assert_array_equal(c[500:], jnp.cos(far))
    np.testing.assert_array_equal(s[500:], jnp.sin(far))
    np.testing.assert_array_equal(c[:500], cos_sin(jnp.asarray(near[:500]))[0])  # far neighbours change nothing
    np.testing.assert_array_equal(s[:3], np.asarray([cos_sin(jnp.asarray(x))[1] for x in near[:3]]))
    # The derivative: (-sin, cos), forward and reverse, jitted and vmapped.
    x = jnp.asarray(near[:300])
    dc = jax.vmap(jax.grad(lambda a: cos_sin(a)[0]))(x)
    ds = jax.jit(lambda a: jax.jvp(lambda b: cos_sin(b)[1], (a,), (jnp.ones_like(a),))[1])(x)
    np.testing.assert_allclose(dc, -np.sin(near[:300]), rtol=0, atol=2e-16)
    np.testing.assert_allclose(ds, np.cos(near[:300]), rtol=0, atol=2e-16)


def test_arctan2_against_numpy_per_element():
    """The polynomial arctan2 of the FDS's start and recovery: within 2 ulp of numpy's at every
    scale and on the circle, numpy's own values at signed zeros, infinities and NaN (where the
    library function is patched in), each element independent of its batch, and the exact
    derivative (x dy - y dx) / (x^2 + y^2) forward and reverse."""
    import jax
    import jax.numpy as jnp

    from rpsjax._fusion import arctan2

    rng = np.random.default_rng(6)
    scale = 10.0 ** rng.uniform(-300, 300, 20000)
    y = np.concatenate([rng.standard_normal(20000) * scale, np.sin(np.linspace(-np.pi, np.pi, 20001))])
    x = np.concatenate([rng.standard_normal(20000) * scale, np.cos(np.linspace(-np.pi, np.pi, 20001))])
    got, want = np.asarray(arctan2(jnp.asarray(y), jnp.asarray(x))), np.arctan2(y, x)
    assert np.all(np.abs(got - want) <= 2 * np.spacing(np.abs(want)))
    special = np.array([0.0, -0.0, 1.0, -1.0, np.inf, -np.inf, np.nan])  # (XLA flushes subnormals to zero)
    sy, sx = (a.ravel() for a in np.meshgrid(special, special))
    ys, xs = np.concatenate([y[:100], sy]), np.concatenate([x[:100], sx])
    out = np.asarray(arctan2(jnp.asarray(ys), jnp.asarray(xs)))
    np.testing.assert_array_equal(out[100:], np.arctan2(sy, sx))
    np.testing.assert_array_equal(np.signbit(out[100:]), np.signbit(np.arctan2(sy, sx)))
    np.testing.assert_array_equal(out[:100], got[:100])  # non-finite neighbours change nothing
    a, b = jnp.asarray(y[20000:20300]), jnp.asarray(x[20000:20300])
    dy = jax.vmap(jax.grad(lambda p, q: arctan2(p, q)))(a, b)
    dx = jax.jit(lambda p, q: jax.jvp(lambda r: arctan2(p, r), (q,), (jnp.ones_like(q),))[1])(a, b)
    r2 = x[20000:20300] ** 2 + y[20000:20300] ** 2
    np.testing.assert_allclose(dy, x[20000:20300] / r2, rtol=1e-15, atol=0)
    np.testing.assert_allclose(dx, -y[20000:20300] / r2, rtol=1e-15, atol=0)
