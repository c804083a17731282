"""Bad inputs: each problem reports its own status, good problems are unaffected, the API
rejects malformed arguments before tracing, float32 is honest about its precision."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import rpsjax
from rpsjax import Status
from rpsjax._solve import warn_low_precision
from rpsjax.testing import ERROR_ANGLE as ANGLE
from rpsjax.testing import ERROR_LENGTH as LENGTH

G = rpsjax.Geometry.nominal()
GOOD = np.array([[1.9, 1.95, 2.0], [1.8, 2.1, 1.9], [2.0, 2.0, 2.0], [1.85, 1.9, 2.1]])
UNREACHABLE = [0.3, 2.0, 2.0]  # leg 1 far too short for the other two


def _mixed():
    """8 FDS problems: 4 good ones among NaN, inf, unreachable and degenerate ones."""
    q = np.array([GOOD[0], [np.nan, 2.0, 2.0], GOOD[1], [2.0, np.inf, 2.0], GOOD[2], UNREACHABLE, GOOD[3], GOOD[0]])
    r_p = np.full((8, 3), 0.5)
    r_p[7] = 0.0  # r_p = 0: all platform joints coincide
    alpha = np.tile(np.deg2rad([0.0, 120.0, 240.0]), (8, 1))
    return q, G.replace(r_p=jnp.asarray(r_p), alpha=jnp.asarray(alpha))


GOOD_ROWS = [0, 2, 4, 6]
EXPECTED = [
    Status.CONVERGED,
    Status.NONFINITE,
    Status.CONVERGED,
    Status.NONFINITE,
    Status.CONVERGED,
    Status.STATIONARY,
    Status.CONVERGED,
    Status.DEGENERATE,
]


def test_every_bad_problem_gets_its_documented_status():
    q, g = _mixed()
    sol = rpsjax.fds(q, g)
    assert [int(s) for s in sol.status] == [int(s) for s in EXPECTED]
    assert list(np.asarray(sol.converged)) == [s == Status.CONVERGED for s in EXPECTED]
    pose = np.asarray(sol.pose)
    assert np.all(np.isnan(pose[[1, 3, 7]]))  # NONFINITE and DEGENERATE: NaN outputs
    assert np.all(np.isfinite(pose[5])) and float(sol.residual[5]) > 1e-3  # STATIONARY: the minimiser
    assert np.all(np.asarray(sol.residual)[GOOD_ROWS] <= 1e-12)
    # The IDS reports alike; the last problem has two coincident platform joints.
    r_p = np.full((4, 3), 0.5)
    r_p[2] = 0.0
    alpha = np.tile(np.deg2rad([0.0, 120.0, 240.0]), (4, 1))
    alpha[3, 1] = 0.0
    ids = rpsjax.ids(
        jnp.array([[1.9, 0.1, 0.0], [np.nan, 0.0, 0.0], [1.9, 0.1, 0.0], [1.9, 0.1, 0.0]]),
        G.replace(r_p=jnp.asarray(r_p), alpha=jnp.asarray(alpha)),
    )
    assert [int(s) for s in ids.status] == [Status.CONVERGED, Status.NONFINITE, Status.DEGENERATE, Status.DEGENERATE]


def _jacobians(q, g):
    """Per-problem d pose / d q ``(8, 6, 3)`` of an 8-problem batch (problems are independent)."""
    return np.stack(
        [
            np.asarray(jax.jvp(lambda x: rpsjax.fds(x, g).pose, (jnp.asarray(q),), (jnp.zeros((8, 3)).at[:, j].set(1.0),))[1])
            for j in range(3)
        ],
        -1,
    )


def test_good_problems_are_isolated_from_bad_ones():
    q, g = _mixed()
    mixed = rpsjax.fds(q, g)
    jac_mixed = _jacobians(q, g)
    assert np.all(np.isfinite(jac_mixed))
    assert np.all(jac_mixed[[1, 3, 5, 7]] == 0.0)  # unconverged: zero derivative, not NaN
    clean_q = q.copy()
    clean_q[[1, 3, 5, 7]] = GOOD[[0, 1, 2, 3]]
    clean_g = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (8, 3)), G)  # same shapes: no new compile
    jac_clean = _jacobians(clean_q, clean_g)  # the good problems without bad neighbours
    for i in GOOD_ROWS:
        alone = rpsjax.fds(jnp.asarray(q[i]), G)
        np.testing.assert_allclose(mixed.pose[i], alone.pose, rtol=0, atol=1e-14)
        np.testing.assert_allclose(mixed.lam[i], alone.lam, rtol=0, atol=1e-14)
        assert int(mixed.iterations[i]) == int(alone.iterations)
        np.testing.assert_allclose(jac_mixed[i], jac_clean[i], rtol=0, atol=1e-14)
    # A batched loss over the mixed batch (inf and NaN replaced) has a finite gradient.
    loss = lambda x: jnp.sum(jnp.where(rpsjax.fds(x, g).converged[:, None], rpsjax.fds(x, g).pose, 0.0) ** 2)  # noqa: E731
    assert np.all(np.isfinite(np.asarray(jax.grad(loss)(jnp.nan_to_num(jnp.asarray(q))))))


def test_conditioning_grows_towards_a_singularity():
    # Bisect between a reachable leg set and an unreachable one: the last converged point sits
    # next to the fold where the working-mode solution disappears (a singular Jacobian).
    q0, q1 = GOOD[0], np.array(UNREACHABLE)
    lo, hi = 0.0, 1.0
    for _ in range(40):
        mid = (lo + hi) / 2
        ok = bool(rpsjax.fds(jnp.asarray(q0 + mid * (q1 - q0)), G).converged)
        lo, hi = (mid, hi) if ok else (lo, mid)
    regular = rpsjax.fds(jnp.asarray(q0), G)
    near = rpsjax.fds(jnp.asarray(q0 + lo * (q1 - q0)), G)
    beyond = rpsjax.fds(jnp.asarray(q0 + hi * (q1 - q0)), G)
    assert float(regular.cond) < 100
    assert bool(near.converged) and float(near.cond) > 1e4 * float(regular.cond)
    assert int(beyond.status) in (Status.STATIONARY, Status.SINGULAR, Status.MAX_STEPS)


def test_step_limit_and_singular_configurations_are_reported():
    """MAX_STEPS: a regular problem given one step. SINGULAR: a platform twice the base's size
    lying in the base plane, every leg horizontal and radial: the equations hold exactly, and a
    common vertical motion of the three joints keeps every distance, so the FDS Jacobian is zero."""
    from rpsjax import testing

    q_asym = GOOD[[0, 1, 3]]  # (GOOD[2], all legs equal, starts at its solution)
    cut = rpsjax.fds(jnp.asarray(q_asym), G, max_steps=1)
    full = rpsjax.fds(jnp.asarray(q_asym), G)
    assert np.all(np.asarray(cut.status) == Status.MAX_STEPS) and np.all(np.asarray(cut.iterations) == 1)
    assert np.all(np.asarray(full.status) == Status.CONVERGED) and np.all(np.asarray(full.iterations) > 1)
    assert np.all(np.isfinite(np.asarray(cut.pose))) and np.all(np.asarray(cut.residual) > 1e-9)
    planar = rpsjax.with_errors(G, r_b=[-0.5] * 3, r_p=[0.5] * 3)  # r_b = 0.5 m, r_p = 1 m
    q = np.full(3, 0.5)  # r_b + q = r_p
    sol = rpsjax.fds(jnp.asarray(q), planar, start=np.zeros(6))
    assert int(sol.status) == Status.SINGULAR
    resid = testing.numpy_loop(np.asarray(sol.pose), q, np.asarray(sol.lam), testing.numpy_geometry(planar))
    assert np.max(np.abs(resid)) <= 1e-15 and float(sol.cond) > 1e-3 / np.finfo(float).eps
    assert "singular" in rpsjax.MESSAGES[Status.SINGULAR] and "step limit" in rpsjax.MESSAGES[Status.MAX_STEPS]


@pytest.mark.parametrize(
    "call, needle",
    [
        (lambda: rpsjax.fds(np.ones((4, 2)), G), r"q must have shape \(\.\.\., 3\), got \(4, 2\)"),
        (lambda: rpsjax.ids(np.ones(4), G), r"task must have shape \(\.\.\., 3\)"),
        (
            lambda: rpsjax.fds(np.ones((4, 3)) * 2, G.replace(zeta=jnp.zeros((5, 3)))),
            r"batch shapes do not broadcast: q: \(4, 3\)",
        ),
        (
            lambda: rpsjax.fds(np.ones((4, 3)) * 2, G.replace(gamma=jnp.zeros((4, 2)))),
            r"geometry.gamma must have shape \(\.\.\., 3\)",
        ),
        (lambda: rpsjax.fds(np.ones(3, complex), G), r"q must be a real array.*complex128"),
        (lambda: rpsjax.fds(np.ones(3, bool), G), r"q must be a real array.*bool"),
        (lambda: rpsjax.fds("1.9,2,2", G), r"q must be a real array"),
        (lambda: rpsjax.fds(np.ones(3) * 2, {"r_b": 1.0}), r"geometry must be an rpsjax.Geometry"),
        (lambda: rpsjax.fds(np.ones((4, 3)) * 2, G, start=np.zeros((4, 5))), r"start must be a pose of shape \(\.\.\., 6\)"),
        (lambda: rpsjax.fds(np.ones((4, 3)) * 2, G, start=np.zeros((3, 6))), r"start shape \(3, 6\) does not broadcast"),
    ],
)
def test_malformed_arguments_raise_before_tracing(call, needle):
    with pytest.raises(ValueError, match=needle):
        call()


def test_float32_warns_and_reports_its_own_precision():
    warn_low_precision.cache_clear()
    q = np.asarray(GOOD, np.float32)
    with pytest.warns(UserWarning, match="float32"):
        sol = rpsjax.fds(q, G)
    assert sol.pose.dtype == jnp.float32
    ref = rpsjax.fds(np.asarray(GOOD), G)
    assert np.all(np.asarray(sol.converged))
    # Converged means float32's own tolerance (16 ulp of the size, ~4e-6 m), not 1e-12 m.
    assert np.all(np.asarray(sol.residual) <= 4 * 16 * np.finfo(np.float32).eps * 2.1)
    np.testing.assert_allclose(np.asarray(sol.pose, np.float64), ref.pose, atol=1e-4)


_unit = st.floats(-1.0, 1.0, allow_nan=False)


@settings(max_examples=8, deadline=None)
@given(st.lists(_unit, min_size=16 * 25, max_size=16 * 25))
def test_property_round_trip_and_honest_status(u):
    """Random error sets inside the paper's box and random poses, 16 at a time (one compile)."""
    u = np.asarray(u).reshape(16, 25)
    scale = np.array([ANGLE] * 9 + [ANGLE] * 6 + [LENGTH] * 9)
    e = u[:, :24] * scale
    frame = np.array([0.0, 1.0, 1.0])
    g = rpsjax.with_errors(
        G,
        zeta=e[:, 0:3],
        kappa=e[:, 3:6],
        gamma=e[:, 6:9],
        alpha=e[:, 9:12] * frame,
        beta=e[:, 12:15] * frame,
        r_p=e[:, 15:18],
        r_b=e[:, 18:21],
        dq=e[:, 21:24],
    )
    task = np.stack([1.85 + 0.25 * u[:, 24], np.deg2rad(15) * u[:, 0], np.deg2rad(15) * u[:, 1]], -1)
    inv = rpsjax.ids(task, g)
    fwd = rpsjax.fds(inv.q, g)
    for sol in (inv, fwd):
        tol = 4 * 16 * np.finfo(np.float64).eps * 2.2
        assert np.all(~np.asarray(sol.converged) | (np.asarray(sol.residual) <= tol))
        assert set(np.unique(np.asarray(sol.status))) <= {int(s) for s in Status}
    ok = np.asarray(inv.converged & fwd.converged)
    assert ok.mean() == 1.0  # inside this box every problem is solvable
    np.testing.assert_allclose(np.asarray(fwd.pose)[ok], np.asarray(inv.pose)[ok], rtol=0, atol=1e-11)


@pytest.mark.parametrize(
    "text, key",
    [
        ('{"zeta": [0, null, 0]}', "zeta"),
        ('{"zeta": "0.01"}', "zeta"),
        ('{"dq": [[0, 0.01, 0], [0, 0, 0]]}', "dq"),
        ('{"r_b": [1, 1]}', "r_b"),
    ],
)
def test_geometry_json_holds_one_manipulator_of_numbers(tmp_path, text, key):
    path = tmp_path / "g.json"
    path.write_text(text)
    with pytest.raises(ValueError, match=rf"'{key}' must have shape \(\.\.\., 3\): one finite number or a list of 3") as e:
        rpsjax.Geometry.from_json(path)
    assert "absolute values" in str(e.value) and str(path) in str(e.value)


def test_with_errors_names_the_field_and_shape():
    with pytest.raises(ValueError, match=r"with_errors: zeta must have shape \(\.\.\., 3\)"):
        rpsjax.with_errors(rpsjax.Geometry.nominal(), zeta=[0, 0.01])


def test_csv_with_a_byte_order_mark_is_read(tmp_path):
    from rpsjax.cli import read_columns

    path = tmp_path / "q.csv"
    path.write_bytes("q1,q2,q3\n1.9,1.9,1.9\n".encode("utf-8-sig"))
    np.testing.assert_array_equal(read_columns(str(path), ("q1", "q2", "q3")), [[1.9, 1.9, 1.9]])


def test_version(capsys):
    from rpsjax.cli import main

    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0 and capsys.readouterr().out.strip() == f"rpsjax {rpsjax.__version__}"


def test_every_command_and_option_is_described():
    """Each subcommand has a description line for its --help, each option a help text, and the
    default geometry is given with its numbers."""
    import argparse

    from rpsjax import cli

    parser = cli.build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    for name, sp in sub.choices.items():
        assert sp.description, name
        for action in sp._actions:
            if not isinstance(action, argparse._HelpAction):
                assert action.help, (name, action.option_strings)
            if "--geometry" in action.option_strings and "nominal" in action.help:
                assert "r_b = 1 m, r_p = 0.5 m" in action.help, name
