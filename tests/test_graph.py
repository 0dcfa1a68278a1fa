"""Mode graph: exact projections and their 2-D hull, edges, volume estimator, k-shortest walks, the cache."""

import numpy as np
import pytest
from scipy.spatial import ConvexHull, HalfspaceIntersection
from scipy.stats import spearmanr

import handbuilt
from paamp_bench.graph import ModeGraph, WalkSearch, _convex_hull_2d, estimate_volume, mode_graph, project_polygon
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
    from itertools import islice

    from paamp_bench.graph import mode_graph
    from paamp_bench.library import default_library_path, load_library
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


# ---- the 2-D hull behind the projections -------------------------------------------------------
def _signed_area(poly):
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def test_convex_hull_2d_matches_qhull(rng):
    """CCW, starting at the lexicographically smallest vertex, no closing repeat, no collinear or
    interior points: Qhull's vertex set of the same points."""
    for trial in range(200):
        k = int(rng.integers(3, 40))
        pts = rng.standard_normal((k, 2)) * rng.uniform(0.1, 10.0)
        if trial % 2:  # integer grids: many duplicates and collinear points on the hull's edges
            pts = rng.integers(-3, 4, (k, 2)).astype(float)
            pts = np.vstack([pts, [[-3, -3], [3, -3], [3, 3], [0, 3]]])  # never all collinear
        pts = np.round(pts, 13)  # what the hull sees: coordinates rounded to 13 decimals
        hull = _convex_hull_2d(pts)
        ref = ConvexHull(pts)
        assert {tuple(p) for p in hull} == {tuple(p) for p in pts[ref.vertices]}
        assert len(hull) == len(ref.vertices)  # each vertex once: no closing repeat
        assert _signed_area(hull) == pytest.approx(ref.volume)  # positive: counter-clockwise
        assert tuple(hull[0]) == min(map(tuple, hull))
        e = np.roll(hull, -1, axis=0) - hull
        turn = e[:, 0] * np.roll(e, -1, axis=0)[:, 1] - e[:, 1] * np.roll(e, -1, axis=0)[:, 0]
        assert np.all(turn > 0)  # strictly convex at every vertex: collinear points dropped


def test_convex_hull_2d_degenerate_inputs():
    assert _convex_hull_2d(np.zeros((0, 2))).shape == (0, 2)
    np.testing.assert_array_equal(_convex_hull_2d(np.array([[1.0, 2.0]] * 3)), [[1.0, 2.0]])
    np.testing.assert_array_equal(_convex_hull_2d(np.array([[3.0, 0.0], [1.0, 2.0], [3.0, 0.0]])),
                                  [[1.0, 2.0], [3.0, 0.0]])
    # collinear points: the segment's two ends, sorted
    line = np.array([[2.0, 2.0], [0.0, 0.0], [1.0, 1.0], [3.0, 3.0], [1.5, 1.5]])
    np.testing.assert_array_equal(_convex_hull_2d(line), [[0.0, 0.0], [3.0, 3.0]])
    vertical = np.array([[0.0, 1.0], [0.0, -2.0], [0.0, 0.5]])
    np.testing.assert_array_equal(_convex_hull_2d(vertical), [[0.0, -2.0], [0.0, 1.0]])
    # points equal after rounding to 13 decimals are one point
    np.testing.assert_array_equal(_convex_hull_2d(np.array([[0.0, 0.0], [1e-15, -1e-15]])), [[0.0, 0.0]])
    square = np.array([[1.0, 1.0], [0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [0.5, 0.0], [0.5, 0.5], [1.0, 1.0]])
    np.testing.assert_array_equal(_convex_hull_2d(square), [[0, 0], [1, 0], [1, 1], [0, 1]])


# ---- the graph cache ---------------------------------------------------------------------------
@pytest.fixture
def cache_dir(tmp_path, monkeypatch):
    """mode_graph's cache in a fresh folder, and a count of real builds."""
    import paamp_bench.graph as graph

    monkeypatch.setattr(graph, "CACHE_DIR", tmp_path / "cache")
    builds = []
    real_build = ModeGraph.build.__func__

    def counting_build(cls, library, *a, **k):
        builds.append(library.sha256)
        return real_build(cls, library, *a, **k)

    monkeypatch.setattr(ModeGraph, "build", classmethod(counting_build))
    return tmp_path / "cache", builds


def _same_graph(g, h):
    return (np.array_equal(g.edges, h.edges) and np.array_equal(g.volumes, h.volumes)
            and all(np.array_equal(a, b) for a, b in zip(g.X0 + g.Xf, h.X0 + h.Xf))
            and len(g.X0) == len(h.X0))


def _cache_file(folder, lib, estimator="box-mc"):
    files = list(folder.glob(f"graph-{lib.sha256[:16]}-{estimator}.npz"))
    assert len(files) == 1, sorted(p.name for p in folder.iterdir())
    return files[0]


def test_graph_cache_is_reused_for_its_library_only(cache_dir):
    """The cache is keyed by the library's sha256 (file name and the hash stored inside): a second call
    on the same library loads it; another library (other sha) never gets the first library's graph,
    not even when the first one's file sits under the other's name."""
    folder, builds = cache_dir
    lib_a = handbuilt.two_step()[0]
    lib_b = handbuilt.loop_needed()[0]
    lib_c = handbuilt.two_step()[0]
    lib_c.b = lib_c.b.copy()
    lib_c.b[0] += 0.05  # the same shapes, one offset moved: a different library
    assert len({lib_a.sha256, lib_b.sha256, lib_c.sha256}) == 3

    g_a = mode_graph(lib_a)
    assert builds == [lib_a.sha256]
    file_a = _cache_file(folder, lib_a)
    again = mode_graph(handbuilt.two_step()[0])  # an equal library, another object: same sha, loaded
    assert builds == [lib_a.sha256] and _same_graph(again, g_a)

    for lib in (lib_b, lib_c):
        g = mode_graph(lib)
        assert builds[-1] == lib.sha256
        assert _same_graph(g, ModeGraph.build(lib)) and not _same_graph(g, g_a)
        assert g.library is lib
    assert len(list(folder.glob("graph-*.npz"))) == 3

    # library a's cache under the name of c (the same shapes; as if the 16-character prefixes collided):
    # the full hash stored inside refuses it
    file_c = _cache_file(folder, lib_c)
    file_c.write_bytes(file_a.read_bytes())
    n = len(builds)
    g_c = mode_graph(lib_c)
    assert len(builds) == n + 1 and _same_graph(g_c, ModeGraph.build(lib_c)) and not _same_graph(g_c, g_a)
    assert ModeGraph.load(lib_c, file_c, "box-mc") is not None  # the rebuilt graph replaced the stray file
    assert ModeGraph.load(lib_a, file_c, "box-mc") is None

    # another estimator is another cache entry, and a file for one estimator is not read as another's
    ball_path = file_a.with_name(file_a.name.replace("box-mc", "ball"))
    ball_path.write_bytes(file_a.read_bytes())
    g_ball = mode_graph(lib_a, "ball")
    assert builds[-1] == lib_a.sha256 and g_ball.estimator == "ball"
    assert not np.array_equal(g_ball.volumes, g_a.volumes)


def test_graph_cache_of_another_version_is_rebuilt(cache_dir, monkeypatch):
    import paamp_bench.graph as graph

    folder, builds = cache_dir
    lib = handbuilt.two_step()[0]
    mode_graph(lib)
    monkeypatch.setattr(graph, "CACHE_VERSION", graph.CACHE_VERSION + 1)
    mode_graph(lib)
    assert builds == [lib.sha256] * 2
    mode_graph(lib)  # the rebuilt file carries the new version
    assert builds == [lib.sha256] * 2


def _damage(path, how):
    data = path.read_bytes()
    if how == "truncated":
        path.write_bytes(data[: len(data) // 2])
    elif how == "empty":
        path.write_bytes(b"")
    elif how == "garbage":
        path.write_bytes(b"not a cache at all")
    elif how == "zip-header-only":
        path.write_bytes(b"PK\x03\x04" + bytes(60))
    else:
        with np.load(path, allow_pickle=False) as d:
            arrays = {k: d[k] for k in d.files}
        if how == "missing-array":
            del arrays["volumes"]
        elif how == "bad-meta":
            arrays["meta"] = np.array("{not json")
        elif how == "meta-not-a-dict":
            arrays["meta"] = np.array("[1, 2]")
        elif how == "inconsistent-lengths":
            arrays["lens0"] = arrays["lens0"][:-1]
        elif how == "edges-out-of-range":
            arrays["edges"] = arrays["edges"] + 100
        with open(path, "wb") as f:
            np.savez_compressed(f, **arrays)


@pytest.mark.parametrize("how", ["truncated", "empty", "garbage", "zip-header-only",
                                 "missing-array", "bad-meta", "meta-not-a-dict", "inconsistent-lengths",
                                 "edges-out-of-range"])
def test_damaged_graph_cache_is_rebuilt(cache_dir, how):
    folder, builds = cache_dir
    lib = handbuilt.loop_needed()[0]
    good = mode_graph(lib)
    path = _cache_file(folder, lib)
    _damage(path, how)
    assert ModeGraph.load(lib, path, "box-mc") is None
    g = mode_graph(lib)
    assert builds == [lib.sha256] * 2 and _same_graph(g, good)
    # the damaged file was replaced by a whole, loadable one, and no temporary file is left behind
    assert _same_graph(ModeGraph.load(lib, path, "box-mc"), good)
    assert [p.name for p in folder.iterdir()] == [path.name]


def test_every_single_byte_corruption_is_refused_or_harmless(cache_dir):
    """Flip each byte of a cache file in turn: load never raises, and returns None or the same graph
    (a flip in, say, a zip timestamp is harmless; one in the data fails the zip's CRC)."""
    folder, _ = cache_dir
    lib = handbuilt.two_step()[0]
    good = mode_graph(lib)
    path = _cache_file(folder, lib)
    data = path.read_bytes()
    refused = 0
    for k in range(len(data)):
        path.write_bytes(data[:k] + bytes([data[k] ^ 0xFF]) + data[k + 1:])
        g = ModeGraph.load(lib, path, "box-mc")
        assert g is None or _same_graph(g, good), k
        refused += g is None
    assert refused > len(data) // 2


def test_two_writers_of_one_cold_cache_leave_a_whole_file(tmp_path, monkeypatch):
    """Two workers save the same cache at once: the second writes its whole file while the first is half
    way through. The result is one whole, loadable file (either writer's), no exception, no stray temp."""
    import dataclasses
    import io

    lib = handbuilt.two_step()[0]
    first = ModeGraph.build(lib)
    second = dataclasses.replace(first, build_seconds=first.build_seconds + 123.0)  # other bytes
    path = tmp_path / "graph.npz"
    real = np.savez_compressed
    interleaved = []

    def half_then_the_other_writer(file, **arrays):
        buf = io.BytesIO()
        real(buf, **arrays)
        data = buf.getvalue()
        if interleaved:  # the second writer: straight through
            return real(file, **arrays)
        interleaved.append(True)
        f = open(file, "wb") if isinstance(file, (str, bytes, type(path))) else file
        try:
            f.write(data[: len(data) // 2])
            f.flush()
            second.save(path)
            f.write(data[len(data) // 2:])
        finally:
            if f is not file:
                f.close()

    monkeypatch.setattr(np, "savez_compressed", half_then_the_other_writer)
    first.save(path)
    assert interleaved
    monkeypatch.undo()
    loaded = ModeGraph.load(lib, path, "box-mc")
    assert loaded is not None and _same_graph(loaded, first)
    assert loaded.build_seconds in (first.build_seconds, second.build_seconds)
    assert [p.name for p in tmp_path.iterdir()] == ["graph.npz"]
