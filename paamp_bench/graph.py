"""The mode adjacency graph (paper Sec. IV-A, IV-B, V-C).

- Vertices: the library's polytopes. Edge i -> j iff S_i x_c S_j is non-empty,
  i.e. iff the 2-D polygons X_f(S_i) and X_0(S_j) intersect. The projections
  are computed exactly (to LP tolerance) by support-function refinement: the
  polygon's edges are pushed outward until every edge normal is supported.
- Volumes: Lambda_ij = {lambda : blkdiag(A_i, A_j) N lambda <= [b_i; b_j]},
  N = null(H_c) (paper eq. (10)), dimension 2n - 2. Estimator `box-mc`:
  the axis-aligned bounding box of Lambda_ij (2 (2n - 2) LPs) times the
  fraction of 4000 uniform box samples inside Lambda_ij, floored at the volume
  of its Chebyshev ball (so an unlucky sample count never reports zero).
  `ball` (the Chebyshev radius raised to the dimension, scaled by the unit
  ball) is the cheaper alternative.
- Costs (Sec. V-C): fit (mu, sigma) to the edge volumes; l(i,j) = l_max at
  vol = mu, l_min at vol >= mu + k_max sigma, linear between; edges with
  vol < mu pruned (switchable). Edges from v_x0 and to v_xf cost l_min.
"""

from __future__ import annotations

import heapq
import itertools
import json
import math
import time
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np
from scipy.linalg import null_space
from shapely import STRtree
from shapely.geometry import MultiPoint, Point, Polygon
from shapely.geometry.polygon import orient

from .fsutil import atomic_write
from .library import LIBRARY_DIR, PolytopeLibrary
from .lp import PolytopeLP, chebyshev_ball

CACHE_VERSION = 1
CACHE_DIR = LIBRARY_DIR.parent / "cache"


def project_polygon(A: np.ndarray, b: np.ndarray, M: np.ndarray, tol: float = 1e-9,
                    lp: PolytopeLP | None = None) -> np.ndarray:
    """Vertices (CCW) of the exact projection {M x : A x <= b} for a 2 x n map M."""
    lp = lp or PolytopeLP(A, b)

    def support_point(direction: np.ndarray) -> np.ndarray:
        status, _, x = lp.maximise(M.T @ direction)
        if status != "optimal":
            raise ValueError(f"projection LP {status}")
        return M @ x

    dirs = [np.array([np.cos(a), np.sin(a)]) for a in np.linspace(0, 2 * np.pi, 8, endpoint=False)]
    pts = [support_point(d) for d in dirs]
    # refine: for each edge of the current hull, check its outward normal's support
    confirmed: set[tuple] = set()
    for _ in range(200):
        hull = _convex_hull_2d(np.array(pts))
        grew = False
        for a, c in zip(hull, np.roll(hull, -1, axis=0)):
            key = (round(a[0], 12), round(a[1], 12), round(c[0], 12), round(c[1], 12))
            if key in confirmed:
                continue
            e = c - a
            normal = np.array([e[1], -e[0]])
            norm = np.linalg.norm(normal)
            if norm < 1e-12:
                continue
            normal /= norm
            p = support_point(normal)
            if normal @ p > normal @ a + tol:
                pts.append(p)
                grew = True
            else:
                confirmed.add(key)
        if not grew:
            return hull
    return _convex_hull_2d(np.array(pts))


def _convex_hull_2d(points: np.ndarray) -> np.ndarray:
    """Vertices of the convex hull, CCW from the lexicographically smallest, no closing repeat.

    Points are rounded to 13 decimals and de-duplicated first; collinear
    points are dropped (GEOS, through shapely). Degenerate input: the distinct
    points themselves, sorted, if there are at most two; the two ends of the
    segment, sorted, if all are collinear.
    """
    pts = np.unique(np.round(np.asarray(points, dtype=float).reshape(-1, 2), 13), axis=0)
    if len(pts) <= 2:
        return pts
    hull = MultiPoint(pts).convex_hull
    if not isinstance(hull, Polygon):  # all collinear: a LineString through the two extremes
        return np.unique(np.asarray(hull.coords, dtype=float), axis=0)
    ring = np.asarray(orient(hull, sign=1.0).exterior.coords, dtype=float)[:-1]
    first = np.lexsort((ring[:, 1], ring[:, 0]))[0]
    return np.roll(ring, -first, axis=0)


def _unit_ball_volume(dim: int) -> float:
    return math.pi ** (dim / 2) / math.gamma(dim / 2 + 1)


def lambda_polytope(library: PolytopeLibrary, i: int, j: int, N: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """H-representation of Lambda_ij in null-space coordinates (paper eq. (10))."""
    Ai, bi = library.polytope(i)
    Aj, bj = library.polytope(j)
    n = library.n
    G = np.vstack([Ai @ N[:n], Aj @ N[n:]])
    return G, np.concatenate([bi, bj])


def estimate_volume(G: np.ndarray, h: np.ndarray, method: str = "box-mc", samples: int = 4000,
                    rng: np.random.Generator | None = None) -> float:
    """Volume estimate of {lambda : G lambda <= h} (see module docstring)."""
    dim = G.shape[1]
    centre, radius = chebyshev_ball(G, h)
    if centre is None or radius <= 0:
        return 0.0
    ball = _unit_ball_volume(dim) * radius**dim
    if method == "ball":
        return ball
    if method != "box-mc":
        raise ValueError(f"unknown volume estimator {method!r}")
    lp = PolytopeLP(G, h)
    lo, hi = lp.ranges(np.eye(dim))
    rng = rng or np.random.default_rng(0)
    pts = lo + (hi - lo) * rng.random((samples, dim))
    inside = np.all(pts @ G.T <= h, axis=1).mean()
    return float(max(inside * np.prod(hi - lo), ball))


@dataclass
class ModeGraph:
    """Polytope adjacency with edge volumes; built once per library and cached by its hash."""

    library: PolytopeLibrary
    X0: list[np.ndarray]
    Xf: list[np.ndarray]
    edges: np.ndarray  # (E, 2) int
    volumes: np.ndarray  # (E,)
    estimator: str = "box-mc"
    build_seconds: float = 0.0

    @property
    def m(self) -> int:
        return self.library.m

    @cached_property
    def x0_polygons(self) -> list[Polygon]:
        return [Polygon(p) for p in self.X0]

    @cached_property
    def xf_polygons(self) -> list[Polygon]:
        return [Polygon(p) for p in self.Xf]

    @cached_property
    def predecessors(self) -> list[np.ndarray]:
        pred = [[] for _ in range(self.m)]
        for i, j in self.edges:
            pred[j].append(i)
        return [np.array(sorted(p), dtype=int) for p in pred]

    def starts(self, x0, tol: float = 1e-9) -> np.ndarray:
        """Polytopes j with x0 in X_0(S_j) (edges v_x0 -> j)."""
        p = Point(float(x0[0]), float(x0[1]))
        return np.array([j for j, poly in enumerate(self.x0_polygons) if poly.distance(p) <= tol], dtype=int)

    def goals(self, xf, tol: float = 1e-9) -> np.ndarray:
        """Polytopes j with xf in X_f(S_j) (edges j -> v_xf)."""
        p = Point(float(xf[0]), float(xf[1]))
        return np.array([j for j, poly in enumerate(self.xf_polygons) if poly.distance(p) <= tol], dtype=int)

    def edge_costs(self, l_max: float, l_min: float = 1.0, k_max: float = 2.0,
                   prune: bool = True, scale: str = "root") -> tuple[np.ndarray, np.ndarray, dict]:
        """(edges kept, their costs l(i,j), fit info) of paper Sec. V-C.

        `scale` is what the normal is fitted to: "raw" volumes (the paper's
        words), "root" = vol^(1/dim) (the side of the cube of equal volume) or
        "log" volumes. Raw volumes of 8-10-dimensional sets span tens of orders
        of magnitude, so a normal fitted to them is set by a few edges (see README).
        """
        dim = 2 * self.library.n - 2
        if scale == "raw":
            vol = self.volumes
        elif scale == "root":
            vol = self.volumes ** (1.0 / dim)
        elif scale == "log":
            vol = np.log(np.maximum(self.volumes, 1e-300))
        else:
            raise ValueError(f"unknown volume scale {scale!r}: raw, root or log")
        mu, sigma = (float(vol.mean()), float(vol.std())) if len(vol) else (0.0, 0.0)
        top = mu + k_max * sigma
        frac = np.clip((vol - mu) / (top - mu), 0.0, 1.0) if top > mu else np.ones_like(vol)
        cost = l_max + (l_min - l_max) * frac
        keep = vol >= mu if prune else np.ones(len(vol), dtype=bool)
        return self.edges[keep], cost[keep], {"mu": mu, "sigma": sigma, "kept": int(keep.sum()),
                                              "total": int(len(vol))}

    # ---- construction and cache ------------------------------------------------------------
    @classmethod
    def build(cls, library: PolytopeLibrary, estimator: str = "box-mc", progress: bool | None = None) -> "ModeGraph":
        from .progress import progress_bar

        t0 = time.perf_counter()
        seg = library.system.segment
        X0, Xf = [], []
        for Ai, bi in library.polytopes():
            lp = PolytopeLP(Ai, bi)
            X0.append(project_polygon(Ai, bi, seg.H0, lp=lp))
            Xf.append(project_polygon(Ai, bi, seg.HT, lp=lp))
        p0 = [Polygon(p) for p in X0]
        tree = STRtree(p0)
        edges = []
        for i, pf in enumerate(Polygon(p) for p in Xf):
            for j in sorted(tree.query(pf, predicate="intersects")):
                edges.append((i, int(j)))
        edges = np.array(edges, dtype=int).reshape(-1, 2)
        N = null_space(np.hstack([seg.HT, -seg.H0]))
        vols = np.empty(len(edges))
        for e, (i, j) in enumerate(progress_bar(edges, desc="edge volumes", enable=progress)):
            G, h = lambda_polytope(library, i, j, N)
            vols[e] = estimate_volume(G, h, estimator, rng=np.random.default_rng([i, j]))
        return cls(library, X0, Xf, edges, vols, estimator, time.perf_counter() - t0)

    def save(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        meta = {"cache_version": CACHE_VERSION, "library_sha256": self.library.sha256,
                "estimator": self.estimator, "build_seconds": self.build_seconds}
        lens0 = np.array([len(p) for p in self.X0])
        lensf = np.array([len(p) for p in self.Xf])
        # a unique temporary name per writer, renamed over `path`: two workers building one cold cache
        # each publish a whole file, and a reader never sees half of one
        atomic_write(path, lambda f: np.savez_compressed(
            f, meta=np.array(json.dumps(meta)), edges=self.edges, volumes=self.volumes,
            X0=np.vstack(self.X0), Xf=np.vstack(self.Xf), lens0=lens0, lensf=lensf))

    @classmethod
    def load(cls, library: PolytopeLibrary, path: Path, estimator: str) -> "ModeGraph | None":
        """The cached graph at `path`, or None if it is for another library, estimator or cache
        version, or cannot be read (damaged, truncated, not a cache): the caller then rebuilds it."""
        try:
            with np.load(path, allow_pickle=False) as d:
                meta = json.loads(str(d["meta"][()]))
                if meta.get("cache_version") != CACHE_VERSION or meta.get("library_sha256") != library.sha256 \
                        or meta.get("estimator") != estimator:
                    return None
                lens0, lensf, X0, Xf = d["lens0"], d["lensf"], d["X0"], d["Xf"]
                edges, volumes = d["edges"], d["volumes"]
                m = library.m
                if not (lens0.shape == lensf.shape == (m,) and X0.shape == (int(lens0.sum()), 2)
                        and Xf.shape == (int(lensf.sum()), 2) and edges.ndim == 2 and edges.shape[1] == 2
                        and volumes.shape == (len(edges),) and np.all((edges >= 0) & (edges < m))):
                    return None
                return cls(library, np.split(X0, np.cumsum(lens0)[:-1]), np.split(Xf, np.cumsum(lensf)[:-1]),
                           edges.astype(int), volumes, estimator, float(meta.get("build_seconds", 0.0)))
        except Exception:  # noqa: BLE001 - a cache that cannot be read for any reason (bad zip, bad CRC,
            return None    # zlib error, EOF, missing keys, wrong JSON) is rebuilt, never fatal


def mode_graph(library: PolytopeLibrary, estimator: str = "box-mc", cache: bool = True,
               progress: bool | None = None) -> ModeGraph:
    """The mode graph of a library, from the cache (keyed by the library hash) when present."""
    path = CACHE_DIR / f"graph-{library.sha256[:16]}-{estimator}.npz"
    if cache and path.is_file():
        g = ModeGraph.load(library, path, estimator)
        if g is not None:
            return g
    g = ModeGraph.build(library, estimator, progress=progress)
    if cache:
        try:
            g.save(path)
        except OSError:
            pass  # a read-only checkout still works, it just rebuilds next time
    return g


# ---- k shortest walks ------------------------------------------------------------------------
@dataclass
class WalkSearch:
    """Lazy k-shortest walks from v_x0 to v_xf in G_full, in non-decreasing cost order.

    Best-first search over partial walks keyed by cost so far + exact
    cost-to-go (Dijkstra on the reversed graph). The heuristic is exact, so
    complete walks are popped in cost order; vertices may repeat (walks, not
    Yen's simple paths). Walks longer than `max_segments` are not extended.
    If `precondition` is given, a popped partial walk whose prefix it rejects
    is dropped with all its extensions (paper Sec. IV-A's runtime pre-condition).
    """

    succ: list[list[tuple[int, float]]]
    starts: np.ndarray
    goals: np.ndarray
    l_min: float
    max_segments: int
    precondition: object = None
    stats: dict = field(default_factory=lambda: {"pops": 0, "pushed": 0, "precondition_lps": 0,
                                                 "precondition_rejects": 0})

    def __post_init__(self) -> None:
        m = len(self.succ)
        goal_set = set(int(g) for g in self.goals)
        # exact cost-to-go to v_xf: Dijkstra on reversed edges, seeded at goals with cost l_min
        pred: list[list[tuple[int, float]]] = [[] for _ in range(m)]
        for i, out in enumerate(self.succ):
            for j, c in out:
                pred[j].append((i, c))
        dist = np.full(m, np.inf)
        heap = []
        for g in goal_set:
            dist[g] = self.l_min
            heap.append((self.l_min, g))
        heapq.heapify(heap)
        while heap:
            d, v = heapq.heappop(heap)
            if d > dist[v]:
                continue
            for u, c in pred[v]:
                if d + c < dist[u]:
                    dist[u] = d + c
                    heapq.heappush(heap, (d + c, u))
        self.cost_to_go = dist
        self.goal_set = goal_set
        self._counter = itertools.count()
        # nodes: (f, tiebreak, g, vertex, length, parent_node_id); complete walks flagged by vertex -1
        self._nodes: list[tuple[int, int]] = []  # (vertex, parent)
        self._heap: list = []
        for s in self.starts:
            s = int(s)
            if np.isfinite(dist[s]):
                self._push(self.l_min, s, 1, -1)

    def _push(self, g: float, v: int, length: int, parent: int, complete: bool = False) -> None:
        node = len(self._nodes)
        self._nodes.append((v, parent))
        h = 0.0 if complete else self.cost_to_go[v]
        heapq.heappush(self._heap, (g + h, next(self._counter), g, v, length, node, complete))
        self.stats["pushed"] += 1

    def walk(self, node: int) -> list[int]:
        out = []
        while node >= 0:
            v, node = self._nodes[node]
            if v >= 0:  # -1 marks the closing edge to v_xf
                out.append(v)
        return out[::-1]

    def __iter__(self):
        return self

    def __next__(self) -> tuple[list[int], float]:
        while self._heap:
            f, _, g, v, length, node, complete = heapq.heappop(self._heap)
            self.stats["pops"] += 1
            if complete:
                return self.walk(node), f
            if self.precondition is not None and length > 1:
                self.stats["precondition_lps"] += 1
                if not self.precondition(self.walk(node)):
                    self.stats["precondition_rejects"] += 1
                    continue
            if v in self.goal_set:
                # the walk may end here: the edge to v_xf costs l_min (a zero-cost marker node)
                self._push(g + self.l_min, v, length, node, complete=True)
                # the marker re-uses the vertex id but is a distinct node whose parent is `node`
                self._nodes[-1] = (-1, node)
            if length < self.max_segments:
                for w, c in self.succ[v]:
                    if np.isfinite(self.cost_to_go[w]):
                        self._push(g + c, w, length + 1, node)
        raise StopIteration
