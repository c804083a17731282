"""rpsjax.fds_all against independent references: NumPy loop equations, scipy multi-start.

One batch shape (40 problems, per-problem geometry) and one single-problem shape are compiled.
"""

import csv
import io

import numpy as np
import pytest
from scipy.optimize import least_squares

import rpsjax
from rpsjax import cli, testing

N = 40


def _multistart(g, q, starts, seed):
    """Every solution scipy's LM finds from ``starts`` random revolute angles (the 3 distance equations,
    with their Jacobian written out)."""

    legs = [testing.numpy_leg(g, i) for i in range(3)]  # (b_i, frame, axis): all but Rz(lam) fixed

    def point(i, lam):
        b, frame, axis = legs[i]
        return b + frame @ (testing.numpy_rotation(lam, "z") @ axis) * (q[i] + g["dq"][i])

    a = [g["r_p"][i] * np.array([np.cos(g["alpha"][i]), np.sin(g["alpha"][i]), 0.0]) for i in range(3)]
    pairs = ((0, 1), (1, 2), (2, 0))
    side = [np.linalg.norm(a[i] - a[j]) for i, j in pairs]

    def res(lam):
        p = [point(i, lam[i]) for i in range(3)]
        return np.array([np.linalg.norm(p[i] - p[j]) - s for (i, j), s in zip(pairs, side)])

    def turn(i, lam):  # d point(i, lam) / d lam: d Rz(lam) / d lam = Rz(lam + pi/2) without its z row
        _, frame, axis = legs[i]
        return frame @ (np.diag([1.0, 1.0, 0.0]) @ testing.numpy_rotation(lam + np.pi / 2, "z") @ axis) * (q[i] + g["dq"][i])

    def jac(lam):
        p = [point(i, lam[i]) for i in range(3)]
        d = [turn(i, lam[i]) for i in range(3)]
        out = np.zeros((3, 3))
        for k, (i, j) in enumerate(pairs):
            u = (p[i] - p[j]) / np.linalg.norm(p[i] - p[j])
            out[k, i], out[k, j] = u @ d[i], -(u @ d[j])
        return out

    found = []
    for x0 in np.random.default_rng(seed).uniform(-np.pi, np.pi, (starts, 3)):
        r = least_squares(res, x0, jac=jac, method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15)
        if np.max(np.abs(r.fun)) < 1e-11:
            lam = np.angle(np.exp(1j * r.x))
            if not any(_gap(lam, f) < 1e-6 for f in found):
                found.append(lam)
    return found


def _gap(a, b):
    return float(np.max(np.abs(np.angle(np.exp(1j * (np.asarray(a) - np.asarray(b)))))))


def _stack(geometries):
    return rpsjax.Geometry(
        **{f: np.concatenate([np.broadcast_to(np.asarray(getattr(g, f)), (n, 3)) for g, n in geometries]) for f in rpsjax.FIELDS}
    )


@pytest.fixture(scope="module")
def problems():
    """40 problems: the nominal manipulator (random legs, equal legs, two equal legs: exact double
    roots in lam_1), the paper's Case 2 errors, random error sets (extended), and legs too short."""
    rng = np.random.default_rng(7)
    q = np.concatenate(
        [
            testing.random_q(rng, 10),
            [[1.956] * 3, [1.95, 1.95, 2.1], [1.8, 2.1, 2.1]],
            testing.random_q(rng, 12),
            testing.random_q(rng, 14),
            [[0.2, 0.2, 0.2]],
        ]
    )
    g = _stack(
        [
            (rpsjax.Geometry.nominal(), 13),
            (rpsjax.paper_case2(), 12),
            (testing.random_errors(rng, 14), 14),
            (rpsjax.Geometry.nominal(), 1),
        ]
    )
    return q, g, rpsjax.fds_all(q, g)


def test_every_solution_closes_the_loop(problems):
    q, g, a = problems
    valid = np.asarray(a.valid)
    assert valid.sum() > 300
    worst = 0.0
    for k, m in zip(*np.nonzero(valid)):
        r = testing.numpy_loop(np.asarray(a.pose[k, m]), q[k], np.asarray(a.lam[k, m]), testing.numpy_geometry(g, k))
        worst = max(worst, np.max(np.abs(r)))
    assert worst <= 1e-12, worst
    # valid slots first, the rest NaN
    count = np.asarray(a.count)
    assert np.array_equal(valid, np.arange(rpsjax.MODES)[None] < count[:, None])
    assert np.all(np.isnan(np.asarray(a.pose))[~valid])


def test_no_two_solutions_coincide_and_order_is_by_height(problems):
    _, _, a = problems
    for k in range(N):
        n = int(a.count[k])
        lam, z = np.asarray(a.lam[k, :n]), np.asarray(a.pose[k, :n, 2])
        for i in range(n):
            for j in range(i):
                assert _gap(lam[i], lam[j]) > 1e-6, (k, i, j)
        assert np.all(np.diff(z) <= 1e-9)


def test_complete_against_dense_multistart(problems):
    """scipy from 600 random starts per problem finds no solution fds_all missed (the clustered
    and the double-root cases included)."""
    q, g, a = problems
    for k in (0, 11, 12, 13, 20, 25, 30):
        ref = _multistart(testing.numpy_geometry(g, k), q[k], 600, seed=k)
        mine = np.asarray(a.lam[k, : int(a.count[k])])
        missed = [r for r in ref if not any(_gap(r, m) < 1e-6 for m in mine)]
        assert not missed, (k, missed)
        assert len(ref) >= 8


def test_working_mode_is_what_fds_returns(problems):
    q, g, a = problems
    s = rpsjax.fds(q, g)
    w = np.asarray(a.working)
    conv = np.asarray(s.converged)
    assert np.array_equal(w >= 0, conv)
    k = np.flatnonzero(conv)
    np.testing.assert_allclose(np.asarray(a.pose)[k, w[k]], np.asarray(s.pose)[k], atol=1e-12, rtol=0)
    assert conv[:-1].all()


def test_unreachable_legs_give_no_solution(problems):
    _, _, a = problems
    assert int(a.count[-1]) == 0 and int(a.working[-1]) == -1
    assert not np.asarray(a.valid[-1]).any()


def test_counts_are_even_or_flagged(problems):
    """Real roots of a real system come in pairs only with multiplicity: where the number of
    solutions drops along a segment of leg lengths (the nominal manipulator, problems 0 and 1,
    16 and 12 solutions), bracketed by bisection to a few ulp, it drops by a pair, and the two
    modes about to merge are flagged near_double on the side where they still exist. Bisected
    on to adjacent floats, the pair meets closer than the 1e-7 rad that makes two solutions one:
    that odd count (a pair merged into one) is flagged too, never a solution silently lost."""
    q, g, a = problems
    nominal = rpsjax.Geometry.nominal()
    along = lambda t: rpsjax.fds_all(q[0] + t * (q[1] - q[0]), nominal)  # noqa: E731
    first = int(along(0.0).count)
    assert first != int(along(1.0).count)

    def bisect(lo, hi, width):  # -> the bracket and what was met in it
        seen = []
        while hi - lo > width and (mid := 0.5 * (lo + hi)) not in (lo, hi):
            seen.append(along(mid))
            lo, hi = (mid, hi) if int(seen[-1].count) == first else (lo, mid)
        return lo, hi, seen

    lo, hi, _ = bisect(0.0, 1.0, 1e-13)
    before, after = along(lo), along(hi)
    assert int(before.count) - int(after.count) == 2
    assert np.asarray(before.near_double).sum() >= 2
    seen = [a, before, after] + bisect(lo, hi, 0.0)[2]
    odd = [int(s.count) % 2 == 1 for s in seen[1:]]
    assert any(odd), "no merged pair met at adjacent floats: the check below would be vacuous"
    for s in seen:
        count, near = np.asarray(s.count), np.asarray(s.near_double)
        assert np.all(near[count % 2 == 1].any(-1))


def test_batch_equals_one_by_one(problems):
    q, g, a = problems
    for k in (1, 12, 26):
        one = rpsjax.fds_all(q[k][None], rpsjax.Geometry(**testing.numpy_geometry(g, k)))
        n = int(a.count[k])
        assert int(one.count[0]) == n
        single, batched = np.asarray(one.pose[0, :n]), np.asarray(a.pose[k, :n])
        np.testing.assert_allclose(single[:, :3], batched[:, :3], atol=1e-12, rtol=0)
        # the angles as angles: a mode with phi at pi may come out as -pi when rounding differs
        assert _gap(single[:, 3:], batched[:, 3:]) <= 1e-12
        assert int(one.working[0]) == int(a.working[k])


def test_modes_merging_at_a_singularity_are_flagged(problems):
    """Along a line of leg lengths where the count drops from 12 to 16, bisect to the point where
    two pairs of modes appear: just past it the new modes are close and flagged, not doubled."""
    _, g, _ = problems
    nominal = rpsjax.Geometry(
        **{f: np.broadcast_to(np.asarray(getattr(rpsjax.Geometry.nominal(), f)), (N, 3)) for f in rpsjax.FIELDS}
    )
    lo, hi = 1.75, 2.15
    for _ in range(5):
        s = np.linspace(lo, hi, N)
        a = rpsjax.fds_all(np.stack([np.full(N, 1.8), s, np.full(N, 2.1)], -1), nominal)
        count = np.asarray(a.count)
        j = int(np.argmax(count > count[0]))
        assert count[0] == 12 and count[j] > 12
        lo, hi = s[j - 1], s[j]
    assert hi - lo < 1e-7
    near = np.asarray(a.near_double[j])
    assert near.sum() >= 2
    lam = np.asarray(a.lam[j, :16])
    flagged = lam[near[:16]]
    assert all(_gap(x, y) > 1e-6 for i, x in enumerate(flagged) for y in flagged[:i])


def test_cli_fds_all_writes_one_row_per_mode(tmp_path, problems):
    q, _, a = problems
    src = tmp_path / "q.csv"
    src.write_text("id,q1,q2,q3\nleft,1.95,1.95,2.1\n")
    out = tmp_path / "all.csv"
    assert cli.main(["fds", "--all", "--input", str(src), "--output", str(out)]) == 0
    rows = list(csv.DictReader(io.StringIO(out.read_text())))
    assert [r["mode"] for r in rows] == [str(m) for m in range(16)]
    assert all(r["id"] == "left" for r in rows)
    assert sum(r["working"] == "1" for r in rows) == 1
    k = 11  # the same legs in the batch
    np.testing.assert_allclose([float(r["z"]) for r in rows], np.asarray(a.pose[k, :16, 2]), atol=1e-12)
