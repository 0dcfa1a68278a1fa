"""Mode graph: exact projections and their 2-D hull, edges, volume estimator, k-shortest walks, the cache."""

import numpy as np
import pytest
from scipy.spatial import ConvexHull, HalfspaceIntersection
from scipy.stats import spearmanr

import handbuilt
from paamp_bench.graph import ModeGraph, _convex_hull_2d, estimate_volume, mode_graph, project_polygon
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
