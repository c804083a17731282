"""Sensitivities against finite differences; worst cases against random sampling."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import rpsjax
from rpsjax import _batching as batching
from rpsjax import _solve as S
from rpsjax import _tangents as tangents
from rpsjax import _tolerance as tol
from rpsjax import testing
from rpsjax.cli import main

Q = jnp.array([1.778, 2.159, 1.956])  # the paper's Case 2 leg lengths
SPEC = {
    "zeta": {"bound": 1e-3},
    "kappa": {"bound": 1e-3},
    "gamma": {"bound": 1e-3},
    "alpha": {"bound": 1e-3},
    "beta": {"bound": 1e-3},
    "r_p": {"bound": 1e-4},
    "r_b": {"bound": 1e-4},
    "dq": {"bound": 5e-5},
}


@pytest.fixture(scope="module")
def case2():
    return rpsjax.paper_case2()


@pytest.mark.parametrize("kind, x", [("fds", Q), ("ids", jnp.array([1.85, 0.05, -0.08]))])
def test_sensitivity_matches_finite_differences(case2, kind, x):
    s = rpsjax.sensitivity(kind, x, case2)
    assert s.pose.shape == (6, 22) and s.joints.shape == (3, 3, 22) and len(s.names) == 22
    assert "alpha_1" not in s.names and "beta_1" not in s.names and "r_b_1" in s.names
    solve = rpsjax.fds if kind == "fds" else rpsjax.ids
    p0 = rpsjax.parameters(case2)
    h = np.where(np.isin([f for f, _ in tol.PARAMETERS], ["r_b", "r_p", "dq"]), 1e-6, 1e-5)
    fd = testing.central_difference(lambda p: solve(x, rpsjax.with_parameters(case2, jnp.asarray(p))).pose, p0, h)
    testing.assert_matches_differences(s.pose, fd, rtol=1e-6)
    rev = jax.jacrev(lambda p: solve(x, rpsjax.with_parameters(case2, p)).pose)(p0)
    np.testing.assert_allclose(rev, s.pose, atol=1e-10, rtol=0)


def test_batched_sensitivity_equals_single(case2):
    qs = jnp.stack([Q, Q + 0.01, Q - 0.02])
    batched = rpsjax.sensitivity("fds", qs, case2)
    one = rpsjax.sensitivity("fds", qs[2], case2)
    assert batched.pose.shape == (3, 6, 22)
    np.testing.assert_allclose(batched.pose[2], one.pose, atol=1e-12)
    pose_only = rpsjax.sensitivity("fds", qs, case2, joints=False)
    assert pose_only.joints is None
    np.testing.assert_array_equal(pose_only.pose, batched.pose)


def test_linear_covariance_matches_sampling_for_small_tolerances(case2):
    spec = rpsjax.tolerance_spec({k: {"sigma": v["bound"] * 1e-2} for k, v in SPEC.items()})
    s = rpsjax.sensitivity("fds", Q, case2)
    cov, _ = rpsjax.linear_covariance(s, spec)
    rng = np.random.default_rng(1)
    n = 4000
    delta = rng.normal(size=(n, 22)) * spec.std
    g = rpsjax.with_parameters(case2, rpsjax.parameters(case2) + delta)
    sol = rpsjax.fds(Q, g)
    assert bool(jnp.all(sol.converged))
    sampled = np.cov(np.asarray(sol.pose).T)
    lin = np.asarray(cov)
    # Normal errors: a variance estimate's relative sd is sqrt(2 / (n - 1)) (2.2 % at n = 4000);
    # a correlation's sd is (1 - rho^2) / sqrt(n). 4.5 sd bands for the 6 variances and 15 correlations.
    z = (np.diag(sampled) / np.diag(lin) - 1) / np.sqrt(2 / (n - 1))
    assert np.all(np.abs(z) <= 4.5), z
    rho_lin = lin / np.sqrt(np.outer(np.diag(lin), np.diag(lin)))
    rho = sampled / np.sqrt(np.outer(np.diag(sampled), np.diag(sampled)))
    iu = np.triu_indices(6, 1)
    assert np.all(np.abs(rho[iu] - rho_lin[iu]) <= 4.5 * (1 - rho_lin[iu] ** 2) / np.sqrt(n) + 1e-9)


@pytest.mark.parametrize("kind", ["fds", "ids"])
def test_parameter_tangents_equal_the_linearisation_in_the_unit_directions(case2, kind):
    """The sensitivities' sparse path (each direction moves one branch; the response to the 9
    explicit components combined) against linearised with the 24 unit directions as given,
    for a geometry per problem and a shared one."""

    problem = S.problem(kind)
    rng = np.random.default_rng(3)
    x = (
        Q + rng.uniform(-0.05, 0.05, (5, 3))
        if kind == "fds"
        else np.array([1.85, 0.05, -0.08]) + rng.uniform(-0.05, 0.05, (5, 3))
    )
    per_problem = testing.random_errors(rng, 5)
    eye = np.eye(24)
    units = rpsjax.Geometry(**{f: jnp.asarray(eye[:, 3 * i : 3 * i + 3]) for i, f in enumerate(rpsjax._geometry.FIELDS)})
    for g in (case2, per_problem):
        sol = problem.solve(x, g)
        known, flat_g = batching.prepare(problem.known, x, g, None)[:2]
        u = problem.pack(sol.pose, sol.q, sol.lam)
        du, da = tangents.parameter_tangents(problem, u, sol.converged, known, flat_g)
        ref_du, ref_da = tangents.linearised(problem, u, sol.converged, known, flat_g, jnp.zeros((24, 3)), units)
        for got, ref in ((du, ref_du), (da, ref_da)):
            ref = np.stack(ref, 1)  # (24, 9, B)
            np.testing.assert_allclose(got, ref, rtol=1e-10, atol=1e-12 * np.max(np.abs(ref)))


@pytest.mark.parametrize("kind, x", [("fds", Q), ("ids", jnp.array([1.85, 0.05, -0.08]))])
def test_the_ascents_gradient_against_reverse_mode_and_finite_differences(case2, kind, x):
    """The worst-case ascent's gradient (the adjoint of the reduced system, no derivative through
    the solver) against central differences of the metric and, for the FDS, against JAX's reverse
    mode through the solve's implicit derivative."""
    spec = rpsjax.tolerance_spec(SPEC)
    deltas = spec.box * np.random.default_rng(5).uniform(-1, 1, (2, 22))
    metric = tol.displacement_metric(kind, x, case2)
    values, grad, ok = tol.displacement_gradient(kind, x, case2)(deltas)
    assert np.all(ok)
    np.testing.assert_allclose(values, metric(jnp.asarray(deltas))[0], rtol=1e-12)
    h = np.where(np.isin([f for f, _ in tol.PARAMETERS], ["r_b", "r_p", "dq"]), 1e-7, 1e-6)
    for k, d in enumerate(deltas):
        fd = testing.central_difference(lambda e: metric(jnp.asarray(e)[None])[0][0], d, h)
        testing.assert_matches_differences(grad[k], fd, rtol=1e-5, floor=1e-6)
        if kind == "fds":  # the same reverse-mode program as the optimality test below
            reverse = jax.grad(lambda e: jnp.sum(metric(e[None])[0]))(jnp.asarray(d))
            np.testing.assert_allclose(grad[k], reverse, rtol=1e-9, atol=1e-12 * np.max(np.abs(reverse)))


def test_worst_case_beats_random_sampling_and_matches_first_order(case2):
    spec = rpsjax.tolerance_spec(SPEC)
    wc = rpsjax.worst_case("fds", Q, case2, spec, starts=4, steps=60)
    assert wc.converged
    assert np.all(np.abs(wc.nonlinear_delta) <= spec.box * (1 + 1e-12))
    rng = np.random.default_rng(2)
    metric = tol.displacement_metric("fds", Q, case2)
    values, ok = metric(jnp.asarray(spec.box * rng.uniform(-1, 1, (10000, 22))))
    assert bool(jnp.all(ok))
    assert wc.nonlinear >= float(jnp.max(values))
    # The attained error set really gives the reported value.
    again, _ = metric(jnp.asarray(wc.nonlinear_delta)[None])
    assert float(again[0]) == pytest.approx(wc.nonlinear, rel=1e-9)
    # As the box shrinks the first-order worst case becomes exact.
    gaps = []
    for factor in (1.0, 0.1, 0.01):
        w = rpsjax.worst_case("fds", Q, case2, spec.scaled(factor), starts=4, steps=40)
        gaps.append(abs(w.nonlinear / w.first_order - 1))
    assert gaps[2] < 2e-3 and gaps[2] < gaps[0]


def test_worst_cases_against_every_vertex_and_the_box_optimality_conditions(case2):
    """First order: the exact maximum of the linearised metric over all 2^22 vertices of the box
    (a convex function of delta peaks at a vertex). Nonlinear: a strict local maximiser in the
    box, certified at first order by the true metric's gradient."""
    spec = rpsjax.tolerance_spec(SPEC)
    wc = rpsjax.worst_case("fds", Q, case2, spec, starts=4, steps=60)
    jac = np.asarray(rpsjax.sensitivity("fds", Q, case2).joints).reshape(3, 3, 22).transpose(2, 0, 1).reshape(22, 9)
    scaled = jac * spec.box[:, None]
    bits = np.arange(2**16, dtype=np.uint32)[:, None] >> np.arange(16, dtype=np.uint32) & 1
    low = (1.0 - 2.0 * bits) @ scaled[:16]  # (65536, 9): every sign pattern of the first 16 parameters
    best = 0.0
    for high in range(2**6):
        signs = 1.0 - 2.0 * ((high >> np.arange(6)) & 1)
        v = low + signs @ scaled[16:]
        best = max(best, float(np.max(np.linalg.norm(v.reshape(-1, 3, 3), axis=-1).sum(-1))))
    assert wc.first_order == pytest.approx(best, rel=1e-12)
    # The nonlinear worst case: KKT conditions of the box.
    metric = tol.displacement_metric("fds", Q, case2)
    g = np.asarray(jax.grad(lambda d: jnp.sum(metric(d[None])[0]))(jnp.asarray(wc.nonlinear_delta)))
    # A vertex of the box where the gradient points strictly out of the box in every coordinate
    # is a strict local maximum (every feasible direction lowers the metric to first order): the
    # ascent ends at one (an ascent stopped inside the box, or at a vertex a feasible step would
    # improve, fails).
    assert np.all(np.abs(wc.nonlinear_delta) >= spec.box * (1 - 1e-9))
    outward = g * spec.box * np.sign(wc.nonlinear_delta)  # metres per box width
    assert np.all(outward > 0), outward / np.max(np.abs(outward))
    assert wc.nonlinear >= wc.first_order * 0.99


def test_pose_only_sensitivity_gives_the_pose_covariance_and_refuses_a_ranking(case2):
    spec = rpsjax.tolerance_spec(SPEC)
    full, pose_only = rpsjax.sensitivity("fds", Q, case2), rpsjax.sensitivity("fds", Q, case2, joints=False)
    cov_pose, cov_joints = rpsjax.linear_covariance(pose_only, spec)
    assert cov_joints is None
    np.testing.assert_allclose(cov_pose, rpsjax.linear_covariance(full, spec)[0], rtol=1e-12, atol=1e-30)
    with pytest.raises(ValueError, match="joints=True"):
        rpsjax.ranking(pose_only, spec)


def test_ranking_orders_by_contribution(case2):
    """Each parameter's contribution is the joint metric's change when that parameter alone moves
    by its box (first order): against the metric itself at a hundred-thousandth of each box, whose
    second-order part is that fraction of the first-order one."""
    spec = rpsjax.tolerance_spec(SPEC)
    rows = rpsjax.ranking(rpsjax.sensitivity("fds", Q, case2), spec)
    h = 1e-5
    moved, ok = tol.displacement_metric("fds", Q, case2)(jnp.asarray(np.diag(h * spec.box)))
    assert np.all(np.asarray(ok))
    by_name = dict(zip(tol.NAMES, np.asarray(moved) / h))
    assert len(rows) == 22 and all(a[1] >= b[1] for a, b in zip(rows, rows[1:]))
    for name, contribution, per_unit in rows:
        assert contribution == pytest.approx(by_name[name], rel=1e-3)
        assert contribution == pytest.approx(per_unit * spec.box[tol.NAMES.index(name)], rel=1e-15)
    assert rows[0][0].split("_")[0] in ("gamma", "zeta")  # the paper's dominant errors


@pytest.mark.parametrize(
    "data, needle",
    [
        ({"banana": {"bound": 1}}, "unknown tolerance parameter 'banana'"),
        ({"zeta": {"bound": -1}}, "must be a finite number >= 0"),
        ({"zeta": {"bound": 1, "sigma": 2}}, "must be"),
        ({"zeta": 0.1}, "must be"),
    ],
)
def test_bad_tolerance_specs(data, needle):
    with pytest.raises(ValueError, match=None) as e:
        rpsjax.tolerance_spec(data)
    assert needle in str(e.value)


def test_tolerance_command(tmp_path, capsys):
    import json

    spec = tmp_path / "tol.json"
    spec.write_text(json.dumps({**SPEC, "r_b": {"sigma": 4e-5}}))  # a sigma: its box is +-3 sigma
    out = tmp_path / "report.json"
    assert (
        main(
            ["tolerance", "--spec", str(spec), "--q", "1.778,2.159,1.956", "--output", str(out), "--starts", "4", "--steps", "10"]
        )
        == 0
    )
    rep = json.loads(out.read_text())
    assert len(rep["ranking"]) == 22 and rep["worst_case"]["nonlinear_m"] >= rep["worst_case"]["first_order_m"] * 0.9
    assert "3 sigma" in rep["box_rule"]
    box = rep["box_half_width"]
    assert box["r_b_2"] == pytest.approx(1.2e-4, rel=1e-15) and box["zeta_1"] == 1e-3 and len(box) == 22
    for row in rep["ranking"]:
        assert row["contribution_m"] == pytest.approx(row["per_unit"] * box[row["parameter"]], rel=1e-12)
    assert "worst case joint displacement" in capsys.readouterr().out
    assert main(["tolerance", "--spec", str(tmp_path / "missing.json"), "--q", "1,2,3"]) == 2
    capsys.readouterr()
    assert main(["tolerance", "--spec", str(spec), "--q", "1.778,2.159,1.956", "--starts", "0"]) == 2
    assert (
        capsys.readouterr().err.strip() == "rpsjax tolerance: --starts must be at least 1 and --steps at least 0, got 0 and 100"
    )


def test_worst_case_refuses_what_it_cannot_search(case2):
    spec = rpsjax.tolerance_spec(SPEC)
    with pytest.raises(ValueError, match="starts must be an integer >= 1"):
        rpsjax.worst_case("fds", Q, case2, spec, starts=0)
    with pytest.raises(ValueError, match=r"one configuration \(3,\) and one Geometry"):
        rpsjax.worst_case("fds", jnp.stack([Q, Q]), case2, spec)
    with pytest.raises(ValueError, match=r"one configuration \(3,\) and one Geometry"):
        tol.report("fds", Q, jax.tree_util.tree_map(lambda a: jnp.stack([a, a]), case2), spec)


def test_sensitivity_in_blocks_equals_one_problem_at_a_time(case2, monkeypatch):
    """A batch over several blocks (cut, the last padded, copied into one output) gives each
    problem's own numbers, bit for bit (the same compiled size), with an error set per problem."""
    monkeypatch.setattr(tol, "SENSITIVITY_BLOCK", 32)  # 40 problems would otherwise be one block of 64
    n = 40  # blocks of 32 and 8 (padded to 32)
    rng = np.random.default_rng(5)
    qs = jnp.asarray(Q + rng.uniform(-0.02, 0.02, (n, 3)))
    g = jax.tree_util.tree_map(lambda a: jnp.asarray(a * (1 + 1e-3 * rng.uniform(-1, 1, (n, 3)))), case2)
    assert batching.chunks(n, tol.SENSITIVITY_BLOCK) == [(0, 32, 32), (32, 8, 32)]
    batched = rpsjax.sensitivity("fds", qs, g)
    empty = rpsjax.sensitivity("fds", qs[:0], case2)
    assert empty.pose.shape == (0, 6, 22) and empty.joints.shape == (0, 3, 3, 22)
    for i in (0, 31, 32, 39):  # the problem twice, with its own error set: the same compiled size
        # (a single problem alone is solved by a program of its own, of size 1)
        one = rpsjax.sensitivity("fds", qs[jnp.array([i, i])], jax.tree_util.tree_map(lambda a: a[jnp.array([i, i])], g))
        np.testing.assert_array_equal(batched.pose[i], one.pose[0])
        np.testing.assert_array_equal(batched.joints[i], one.joints[0])


def test_sensitivity_with_an_error_set_per_problem(case2):
    """A batched Geometry (one error set per configuration) used to fail in the tangents."""
    qs = jnp.stack([Q, Q + 0.01, Q - 0.02])
    g = jax.tree_util.tree_map(lambda a: jnp.stack([a, a * 1.001, a]), case2)
    batched = rpsjax.sensitivity("fds", qs, g, joints=False)
    for i in (1, 2):
        one = rpsjax.sensitivity("fds", qs[i], jax.tree_util.tree_map(lambda a: a[i], g), joints=False)
        np.testing.assert_allclose(batched.pose[i], one.pose, atol=1e-12)
