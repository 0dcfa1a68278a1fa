"""Mode graph: exact projections, edges, volume estimator, k-shortest walks."""

import heapq
import itertools

import numpy as np
import pytest
from scipy.spatial import ConvexHull, HalfspaceIntersection
from scipy.stats import spearmanr

from paamp_bench.graph import WalkSearch, estimate_volume, project_polygon
from paamp_bench.lp import chebyshev_ball


def test_projection_of_a_cube_is_exact():
    n = 4
    A = np.vstack([np.eye(n), -np.eye(n)])
    b = np.ones(2 * n)
    M = np.array([[1.0, 1.0, 0, 0], [0, 0, 1.0, -1.0]])
    poly = project_polygon(A, b, M)
    assert len(poly) == 4
    assert {tuple(np.round(p, 9)) for p in poly} == {(2, 2), (2, -2), (-2, 2), (-2, -2)}


def test_projection_matches_vertex_enumeration(rng):
    """Random 5-D polytopes: the support-refined polygon equals the hull of projected vertices."""
    for _ in range(5):
        A = rng.standard_normal((14, 5))
        b = np.ones(14)
        A = np.vstack([A, np.eye(5), -np.eye(5)])
        b = np.concatenate([b, 3 * np.ones(10)])
        M = rng.standard_normal((2, 5))
        poly = project_polygon(A, b, M)
        centre, _ = chebyshev_ball(A, b)
        verts = HalfspaceIntersection(np.hstack([A, -b[:, None]]), centre).intersections
        hull = ConvexHull(verts @ M.T)
        assert ConvexHull(poly).volume == pytest.approx(hull.volume, rel=1e-7)


def _random_polytope(rng, dim):
    """A random polytope with varied size and elongation (like the Lambda_ij of a library)."""
    k = 3 * dim
    A = rng.standard_normal((k, dim)) * rng.uniform(0.3, 3.0, size=dim)
    b = rng.uniform(0.2, 2.0, size=k) * rng.uniform(0.2, 2.0)
    box = rng.uniform(0.5, 4.0)
    return np.vstack([A, np.eye(dim), -np.eye(dim)]), np.concatenate([b, np.full(2 * dim, box)])


def _exact_volume(A, b):
    centre, _ = chebyshev_ball(A, b)
    verts = HalfspaceIntersection(np.hstack([A, -b[:, None]]), centre).intersections
    return ConvexHull(verts).volume


@pytest.mark.parametrize("dim", [4, 6])
def test_volume_estimator_ranks_like_exact_volume(dim):
    """Measured Spearman correlation with exact (Qhull) volumes: box-mc 0.999 (dim 4) and 0.994 (dim 6),
    the ball proxy 0.965 and 0.894. Asserted: box-mc >= 0.9 and at least as good as the ball proxy."""
    rng = np.random.default_rng(dim)
    polys = [_random_polytope(rng, dim) for _ in range(40)]
    exact = [_exact_volume(A, b) for A, b in polys]
    mc = [estimate_volume(A, b, "box-mc", rng=np.random.default_rng(i)) for i, (A, b) in enumerate(polys)]
    ball = [estimate_volume(A, b, "ball") for A, b in polys]
    rho_mc = spearmanr(exact, mc).statistic
    rho_ball = spearmanr(exact, ball).statistic
    assert rho_mc >= 0.9
    assert rho_mc >= rho_ball - 0.02


def _brute_force_walks(succ, starts, goals, l_min, max_len):
    """All walks up to max_len with their costs, sorted: the reference for WalkSearch."""
    out = []
    stack = [([s], l_min) for s in starts]
    while stack:
        walk, cost = stack.pop()
        if walk[-1] in goals:
            out.append((cost + l_min, walk))
        if len(walk) < max_len:
            for w, c in succ[walk[-1]]:
                stack.append((walk + [w], cost + c))
    return sorted(out, key=lambda t: t[0])


def test_k_shortest_walks_in_cost_order_with_repeats(rng):
    m = 7
    succ = [[] for _ in range(m)]
    for i in range(m):
        for j in range(m):
            if rng.random() < 0.4:
                succ[i].append((j, float(rng.integers(1, 5))))
    succ[2].append((2, 1.0))  # a self-loop: walks may repeat vertices
    starts, goals = np.array([0, 2]), np.array([5, 2])
    ref = _brute_force_walks(succ, [0, 2], {5, 2}, 1.0, 5)
    got = list(WalkSearch(succ, starts, goals, 1.0, 5))
    assert [c for _, c in got] == [c for c, _ in ref]
    assert sorted(map(tuple, (w for w, _ in got))) == sorted(tuple(w) for _, w in ref)
    assert any(len(set(w)) < len(w) for w, _ in got)


def test_precondition_prunes_extensions():
    succ = [[(1, 1.0), (2, 1.0)], [(3, 1.0)], [(3, 1.0)], []]
    seen = []

    def pre(prefix):
        seen.append(tuple(prefix))
        return 1 not in prefix

    walks = [w for w, _ in WalkSearch(succ, np.array([0]), np.array([3]), 1.0, 4, precondition=pre)]
    assert walks == [[0, 2, 3]]
    assert (0, 1) in seen
