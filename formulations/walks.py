"""Lazy k-shortest walks from v_x0 to v_xf in G_full, for sequence-then-solve (paper Algorithm 1).

The walk generator of `sts`: best-first search over partial walks of the mode graph with the exact
cost-to-go as heuristic, so that complete walks come out in non-decreasing cost order. It supersedes
`paamp_bench.graph.WalkSearch` (the eager search, which pushes every successor of a popped walk; kept
there unchanged until the next full re-measurement, since graph.py is part of every method's code).
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass, field

import numpy as np


@dataclass
class WalkSearch:
    """Lazy k-shortest walks from v_x0 to v_xf in G_full, in non-decreasing cost order.

    Best-first search over partial walks keyed by f = cost so far + exact
    cost-to-go (Dijkstra on the reversed graph). The heuristic is exact, so
    complete walks are popped in cost order; vertices may repeat (walks, not
    Yen's simple paths). Walks longer than `max_segments` are not extended.
    If `precondition` is given, a popped partial walk whose prefix it rejects
    is dropped with all its extensions (paper Sec. IV-A's runtime pre-condition).

    Lazy successors: a popped walk pushes only its best child; popping a child
    pushes its next sibling. Children are ranked by (f, position in `succ`), and
    every heap key is (f, pop index of the parent, rank), which is the order an
    eager search (push every child at its parent's pop, ties by push order)
    pops in: both emit the same walks in the same order, with about 2 pushes per
    pop instead of one per successor (tests/test_graph.py holds the eager one).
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
        self.goal_set = set(int(g) for g in self.goals)
        self.cost_to_go = self._cost_to_go(m)
        h = self.cost_to_go
        # successors that can still reach v_xf, in `succ` order (their rank among siblings)
        self._succ_w, self._succ_c = [], []
        for out in self.succ:
            keep = [(int(w), float(c)) for w, c in out if np.isfinite(h[int(w)])]
            self._succ_w.append(np.array([w for w, _ in keep], dtype=np.int64))
            self._succ_c.append(np.array([c for _, c in keep], dtype=float))
        self._nodes: list[tuple[int, int]] = []  # (vertex, parent); vertex -1 marks the closing edge to v_xf
        self._sib: list[tuple[int, int]] = []  # (parent node, position among its ranked children) or (-1, -1)
        self._children: dict[int, tuple] = {}  # parent node -> (w, g, f, rank) of its children, ranked
        self._heap: list = []
        self._pops = 0
        for rank, s in enumerate(int(s) for s in self.starts):
            if np.isfinite(h[s]):
                self._push(self.l_min, s, 1, -1, key=(self.l_min + h[s], -1, rank))

    def _cost_to_go(self, m: int) -> np.ndarray:
        """Exact cost-to-go to v_xf: Dijkstra on the reversed edges, seeded at the goals with cost l_min."""
        pred: list[list[tuple[int, float]]] = [[] for _ in range(m)]
        for i, out in enumerate(self.succ):
            for j, c in out:
                pred[j].append((i, c))
        dist = np.full(m, np.inf)
        heap = []
        for g in self.goal_set:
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
        return dist

    def _push(self, g: float, v: int, length: int, parent: int, complete: bool = False, key: tuple = (),
              sibling: tuple[int, int] = (-1, -1)) -> bool:
        """Push one node; `key` = (f, parent's pop index, rank). Returns whether it was pushed (a subclass
        may refuse)."""
        node = len(self._nodes)
        self._nodes.append((-1 if complete else v, parent))
        self._sib.append(sibling)
        heapq.heappush(self._heap, (*key, g, v, length, node, complete))
        self.stats["pushed"] += 1
        return True

    def _push_child(self, parent: int, position: int, length: int) -> None:
        """Push the parent's child at `position` in rank order, or the first after it that is pushed."""
        w, g, f, rank, pop = self._children[parent]
        while position < len(w):
            if self._push(float(g[position]), int(w[position]), length, parent,
                          key=(float(f[position]), pop, int(rank[position])), sibling=(parent, position)):
                return
            position += 1

    def _expand(self, node: int, v: int, g: float, length: int) -> None:
        """Rank the children of a popped walk ending at v (f = (g + c) + h, as an eager push computes it)
        and push the best."""
        w = self._succ_w[v]
        if len(w) == 0:
            return
        gc = g + self._succ_c[v]
        f = gc + self.cost_to_go[w]
        order = np.lexsort((np.arange(len(w)), f))
        self._children[node] = (w[order], gc[order], f[order], order, self._pops)
        self._push_child(node, 0, length + 1)

    def walk(self, node: int) -> list[int]:
        out = []
        while node >= 0:
            v, node = self._nodes[node]
            if v >= 0:
                out.append(v)
        return out[::-1]

    def __iter__(self):
        return self

    def __next__(self) -> tuple[list[int], float]:
        while self._heap:
            f, _, _, g, v, length, node, complete = heapq.heappop(self._heap)
            self._pops += 1
            self.stats["pops"] += 1
            parent, position = self._sib[node]
            if parent >= 0:  # the next sibling enters the heap now, whatever becomes of this walk
                self._push_child(parent, position + 1, length)
            if complete:
                return self.walk(node), f
            if self.precondition is not None and length > 1:
                self.stats["precondition_lps"] += 1
                if not self.precondition(self.walk(node)):
                    self.stats["precondition_rejects"] += 1
                    continue
            if v in self.goal_set:
                # the walk may end here: the edge to v_xf costs l_min; ranked before the walk's children
                self._push(g + self.l_min, v, length, node, complete=True,
                           key=(g + self.l_min, self._pops, -1))
            if length < self.max_segments:
                self._expand(node, v, g, length)
        raise StopIteration
