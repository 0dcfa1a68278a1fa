"""The lazy k-shortest walks of sts (formulations/walks.py): cost order against brute force, and the exact
order of the eager best-first search it replaces, ties included."""

from itertools import islice

import numpy as np
import pytest

from formulations.walks import WalkSearch
from paamp_bench.graph import mode_graph
from paamp_bench.library import default_library_path, load_library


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


def _eager_walks(succ, starts, goals, l_min, max_len, precondition=None):
    """The eager best-first search the lazy WalkSearch replaces: every child pushed at its parent's pop,
    ties broken by push order. Its output order is the reference."""
    import heapq
    import itertools
    # exact cost-to-go by Bellman-Ford relaxation (a different algorithm from WalkSearch's Dijkstra)
    h = {v: (l_min if v in goals else np.inf) for v in range(len(succ))}
    for _ in range(len(succ)):
        for i, out in enumerate(succ):
            for j, c in out:
                h[i] = min(h[i], c + h[j])
    count, heap = itertools.count(), []
    for s in starts:
        if np.isfinite(h[s]):
            heapq.heappush(heap, (l_min + h[s], next(count), l_min, [int(s)], False))
    while heap:
        f, _, g, walk, complete = heapq.heappop(heap)
        if complete:
            yield walk, f
            continue
        if precondition is not None and len(walk) > 1 and not precondition(walk):
            continue
        if walk[-1] in goals:
            heapq.heappush(heap, (g + l_min, next(count), g + l_min, walk, True))
        if len(walk) < max_len:
            for w, c in succ[walk[-1]]:
                if np.isfinite(h[w]):
                    heapq.heappush(heap, ((g + c) + h[w], next(count), g + c, walk + [w], False))


@pytest.mark.parametrize("seed", range(6))
def test_lazy_walks_match_the_eager_search_order_with_ties(seed):
    """Integer costs make ties everywhere: the lazy search must emit the eager search's walks in the
    eager search's order (the same first admissible plan and k), with fewer pushes."""
    rng = np.random.default_rng(seed)
    m = 9
    succ = [[(j, float(rng.integers(1, 3))) for j in range(m) if rng.random() < 0.5] for _ in range(m)]
    starts, goals = np.array([0, 3, 1]), np.array([5, 2, 7])
    ref = list(_eager_walks(succ, [0, 3, 1], {5, 2, 7}, 1.0, 6))
    search = WalkSearch(succ, starts, goals, 1.0, 6)
    got = list(search)
    assert len(ref) > 100 and got == ref
    assert search.stats["pushed"] < sum(len(o) for o in succ) * len(ref)

    def pre(prefix):  # reject every prefix through vertex 4 after vertex 0
        return not (0 in prefix and 4 in prefix)

    assert list(WalkSearch(succ, starts, goals, 1.0, 6, precondition=pre)) == list(_eager_walks(
        succ, [0, 3, 1], {5, 2, 7}, 1.0, 6, precondition=pre))


@pytest.mark.parametrize("system, l_max", [(2, 300.0), (1, 9.0)])
def test_lazy_walks_match_the_eager_search_on_the_swing_up(system, l_max):
    """The committed library's mode graph, the swing-up's boundary edges, the paper's costs: the first
    600 walks of both searches agree, walk by walk and cost by cost."""
    graph = mode_graph(load_library(default_library_path(system), system))
    edges, costs, _ = graph.edge_costs(l_max, 1.0, 2.0, True, "root")
    succ = [[] for _ in range(graph.m)]
    for (i, j), c in zip(edges, costs):
        succ[i].append((int(j), float(c)))
    x0, xf = [0.0, 0.0], [np.pi, 0.0]
    starts, goals = graph.starts(x0), graph.goals(xf)
    search = WalkSearch(succ, starts, goals, 1.0, 12)
    got = list(islice(search, 600))
    assert got == list(islice(_eager_walks(succ, [int(s) for s in starts], set(map(int, goals)), 1.0, 12), 600))
    assert search.stats["pushed"] < 3 * search.stats["pops"]


def test_precondition_prunes_extensions():
    succ = [[(1, 1.0), (2, 1.0)], [(3, 1.0)], [(3, 1.0)], []]
    seen = []

    def pre(prefix):
        seen.append(tuple(prefix))
        return 1 not in prefix

    walks = [w for w, _ in WalkSearch(succ, np.array([0]), np.array([3]), 1.0, 4, precondition=pre)]
    assert walks == [[0, 2, 3]]
    assert (0, 1) in seen
