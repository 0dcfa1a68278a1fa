"""The exact counter-example oracle: max/min of the torque over a polytope, attained and never exceeded."""

import numpy as np
import pytest

from paamp_bench.certify import _chain, chain_extreme, exact_torque_range, worst_point
from paamp_bench.library import sample_polytope
from paamp_bench.lp import chebyshev_ball


def test_chain_extreme_against_dense_evaluation(rng):
    inertia, gravity = 0.1, 0.981
    for _ in range(50):
        x = np.sort(rng.uniform(-8, 8, rng.integers(1, 6)))
        y = rng.normal(0, 20, len(x))
        chain = _chain(np.column_stack([x, y]), True)
        th = np.union1d(np.linspace(chain[0, 0], chain[-1, 0], 50_001), chain[:, 0])  # the kinks too
        F = np.interp(th, chain[:, 0], chain[:, 1])
        dense = inertia * F + gravity * np.sin(th)
        val, theta = chain_extreme(chain, inertia, gravity, True)
        assert val >= dense.max() - 1e-12
        assert val <= dense.max() + 1e-7  # between kinks f'' <= gravity: the grid misses at most 6e-8
        assert np.isclose(inertia * np.interp(theta, chain[:, 0], chain[:, 1]) + gravity * np.sin(theta), val)


def test_upper_chain_is_concave_and_on_top(rng):
    pts = rng.normal(size=(40, 2))
    up, lo = _chain(pts, True), _chain(pts, False)
    assert np.all(np.diff(up[:, 0]) > 0) and np.all(np.diff(np.diff(up[:, 1]) / np.diff(up[:, 0])) < 1e-12)
    assert np.all(np.diff(np.diff(lo[:, 1]) / np.diff(lo[:, 0])) > -1e-12)
    for p in pts:
        assert np.interp(p[0], up[:, 0], up[:, 1]) >= p[1] - 1e-12 >= np.interp(p[0], lo[:, 0], lo[:, 1]) - 2e-12


@pytest.mark.parametrize("system_id", [1, 8])
def test_oracle_bounds_samples_is_attained_and_below_the_certificate(libraries, system_id, rng):
    lib = libraries[system_id]
    s = lib.system
    for i in rng.choice(lib.m, 3, replace=False):
        A, b = lib.polytope(int(i))
        rng_ = exact_torque_range(s, A, b)
        centre, _ = chebyshev_ball(A, b)
        pts = sample_polytope(A, b, 4000, rng, centre)
        u = np.array([s.segment.torque(w) for w in pts])  # (points, d)
        assert np.all(u.max(axis=0) <= rng_.u_hi + 1e-7) and np.all(u.min(axis=0) >= rng_.u_lo - 1e-7)
        assert rng_.worst <= lib.certificates[i] + 1e-7  # the band certificate is a (looser) upper bound
        for k in range(s.d):
            w = worst_point(s, A, b, s.segment.sample_times[k], rng_.theta_hi[k])
            assert w is not None and np.all(A @ w <= b + 1e-7)
            assert s.segment.torque(w)[k] == pytest.approx(rng_.u_hi[k], abs=1e-6)


def test_torque_audit_agrees_with_the_oracle_and_the_certificates(libraries):
    from paamp_bench.certify import torque_audit
    from paamp_bench.library import PolytopeLibrary

    lib = libraries[3]
    k = 4  # the first polytopes, as a library of their own
    sub = PolytopeLibrary(lib.system, lib.A[:lib.row_start[k]], lib.b[:lib.row_start[k]], lib.row_start[:k + 1],
                          lib.meta, certificates=lib.certificates[:k])
    audit = torque_audit(sub, points_per_segment=11, workers=1)  # 11 even points: the sample times themselves
    exact = max(exact_torque_range(lib.system, *lib.polytope(i)).worst for i in range(k))
    assert audit["exact_sample_worst"] == pytest.approx(exact, abs=1e-8)  # the branch-and-bound oracle
    assert audit["exact_dense_worst"] == pytest.approx(exact, abs=1e-8)  # same times, same answer
    assert audit["exact_sample_worst"] <= audit["certificate_max"] + 1e-9 <= lib.system.u_max + 1e-9
    assert audit["polytopes_over_limit_at_samples"] == 0


@pytest.mark.parametrize("system_id", [2, 5, 7])
def test_branch_and_bound_oracle_equals_the_shadow_oracle_with_fewer_lps(libraries, system_id, rng):
    from paamp_bench.certify import fast_torque_range

    lib = libraries[system_id]
    s = lib.system
    times = np.concatenate([s.segment.sample_times, rng.uniform(0, s.T, 5)])
    for i in rng.choice(lib.m, 4, replace=False):
        A, b = lib.polytope(int(i))
        exact = exact_torque_range(s, A, b, times)
        fast, lps = fast_torque_range(s, A, b, times)
        assert np.allclose(fast.u_hi, exact.u_hi, atol=1e-8) and np.allclose(fast.u_lo, exact.u_lo, atol=1e-8)
        # the argmax is a real maximiser: a witness there attains the value
        k = int(np.argmax(fast.u_hi))
        w = worst_point(s, A, b, times[k], fast.theta_hi[k])
        assert s.segment.torque(w, times[k:k + 1])[0] == pytest.approx(fast.u_hi[k], abs=1e-6)
        assert lps < 30 * len(times)


@pytest.mark.parametrize("system_id", [1, 6])
def test_torque_within_answers_as_the_full_range_on_grown_polytopes(libraries, system_id, rng):
    """The early-stopping test used by the band regions' row pruning decides as the full oracle does,
    on the library's polytopes and on the same polytopes with a row dropped (often over the limit)."""
    from paamp_bench.certify import fast_torque_range, torque_within

    lib = libraries[system_id]
    s = lib.system
    over = 0
    for i in rng.choice(lib.m, 4, replace=False):
        A, b = lib.polytope(int(i))
        for drop in rng.choice(len(b), 3, replace=False):
            keep = np.arange(len(b)) != drop
            worst = fast_torque_range(s, A[keep], b[keep])[0].worst
            over += worst > s.u_max
            for limit in (worst - 1e-7, worst, worst + 1e-7, s.u_max):
                assert torque_within(s, A[keep], b[keep], limit) == (worst <= limit)
    assert over > 0  # some dropped rows do break the limit, so both answers are exercised


def test_oracle_refuses_an_unbounded_polytope_and_pruning_keeps_the_row():
    """A polytope unbounded in q(t_k) has no finite torque range: the oracle says so with a ValueError
    (it failed with a KeyError on a NaN range end), and prune_rows keeps a row whose removal would
    leave the polytope unbounded, while it still drops a row that is not needed (a loose copy)."""
    import numpy as np
    import pytest

    from paamp_bench.certify import torque_within
    from paamp_bench.iris import prune_rows
    from paamp_bench.systems import SYSTEMS

    s = SYSTEMS[1]
    n = s.n
    # a small box around rest at the bottom (feasible: |u| is about m g l |sin q| + inertia |qdd|, small)
    A = np.vstack([np.eye(n), -np.eye(n), np.eye(n)[:1]])
    b = np.concatenate([np.full(n, 0.01), np.full(n, 0.01), [0.5]])  # the last row: q0 <= 0.5, loose
    assert torque_within(s, A, b, s.u_max)
    with pytest.raises(ValueError, match="unbounded"):
        torque_within(s, A[1:-1], b[1:-1], s.u_max)  # no upper bound on q0
    A2, b2 = prune_rows(s, A, b, np.array([2 * n, 0]), s.u_max)
    assert len(b2) == 2 * n and np.allclose(A2, A[:2 * n])  # row 0 kept (needed), the loose copy dropped


def test_a_range_lp_that_fails_warm_is_solved_again_cold(monkeypatch):
    """The oracle's q ranges come from one warm-started LP object; where one of them ends in a solver error
    (NaN; seen on 1 of 191 polytopes of a continuous build, where the cold LP is optimal) that range is
    solved again on a fresh LP, and the torque range is the one the oracle gives without the failure."""
    from paamp_bench.certify import fast_torque_range
    from paamp_bench.library import library_path, load_library
    from paamp_bench.lp import PolytopeLP

    lib = load_library(library_path(8), 8)
    s, (A, b) = lib.system, lib.polytope(3)
    times = np.linspace(0.0, s.T, 21)
    expect = fast_torque_range(s, A, b, times)[0]
    plain = PolytopeLP.ranges

    def failing(self, C):
        lo, hi = plain(self, C)
        if len(C) == len(times):  # the oracle's range call: two of its LPs fail
            lo[4], hi[9] = np.nan, np.nan
        return lo, hi

    monkeypatch.setattr(PolytopeLP, "ranges", failing)
    got = fast_torque_range(s, A, b, times)[0]
    assert got.worst == pytest.approx(expect.worst, abs=1e-12)
    assert np.allclose(got.u_hi, expect.u_hi, atol=1e-12) and np.allclose(got.u_lo, expect.u_lo, atol=1e-12)
