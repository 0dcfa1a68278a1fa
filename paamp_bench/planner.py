"""A planner: one method bound to one library, answering many queries (the paper's future work: reuse).

`Planner(library, "sts", {"learn": True, "generalise": True}).plan(x0, xf)` keeps in memory, across
calls:

- the library compiled by the shared builder (per-polytope CSR blocks, boxes, big-M values) and the
  method's reusable solver objects (the method instance is kept);
- the mode graph G (projections, edges, volumes), built once;
- what the method learned that stays true on this library (`Problem.memory`, one dictionary per
  method): for sts with `learn`, the query-independent nogoods (polytope sequences no admissible walk
  contains, whatever x0 and xf are), the infeasible prefixes and feasible prefixes from each x0 met so
  far and the suffixes to each xf; for bnb, the forward reachability of prefixes from each x0.

Every fact in the memory is proved by an LP with a Farkas margin (conflicts.py) or is an LP's answer
for the very same boundary state, so a warm planner returns the same answer (status, l, sequence) as a
cold one: it only skips candidates proved infeasible. `forget()` returns it to cold (compiled, graph
built, nothing learned). The grid's cells each start from a fresh planner; a replanning cell runs a
whole query sequence through one (`harness.run_sequence`).
"""

from __future__ import annotations

import numpy as np

from formulations import Problem, get_method
from formulations.base import DEFAULT_TIME_LIMIT, Formulation

from .library import PolytopeLibrary
from .records import Result


class Planner:
    """One method on one library with its options fixed; `plan` answers a query, verified."""

    def __init__(self, library: PolytopeLibrary, method: str | Formulation, options: dict | None = None,
                 graph_estimator: str = "box-mc", graph_cache: bool = True) -> None:
        self.library = library
        self.method = get_method(method) if isinstance(method, str) else method
        self.options = self.method.resolve_options(dict(options or {}))  # bad options refused here, once
        self.graph_estimator, self.graph_cache = graph_estimator, graph_cache
        self._graph = None
        self.memory: dict = {}
        self.queries = 0

    def problem(self, x0, xf, time_limit: float = DEFAULT_TIME_LIMIT, max_candidates: int | None = None,
                remember: bool = True) -> Problem:
        """The query as a Problem sharing this planner's graph and (if `remember`) its memory."""
        problem = Problem(self.library, np.asarray(x0, float), np.asarray(xf, float), time_limit=time_limit,
                          max_candidates=max_candidates, options=self.options,
                          graph_estimator=self.graph_estimator, graph_cache=self.graph_cache,
                          memory=self.memory if remember else None, prebuilt_graph=self._graph)
        return problem

    def plan(self, x0, xf, time_limit: float = DEFAULT_TIME_LIMIT, max_candidates: int | None = None,
             remember: bool = True) -> Result:
        """Solve and verify one query (`Formulation.run`); with `remember`, learn into and from the memory."""
        problem = self.problem(x0, xf, time_limit, max_candidates, remember)
        result = self.method.run(problem)
        if self._graph is None and "graph" in problem.__dict__:
            self._graph = problem.__dict__["graph"]  # built (or loaded) by the first query that needed it
        self.queries += 1
        result.settings["planner"] = {"queries_before": self.queries - 1, "remembered": bool(remember),
                                      "memory": self.memory_size()}
        return result

    def forget(self) -> None:
        """Drop everything learned: the planner is cold again (compile and graph kept, query count 0)."""
        self.memory = {}
        self.queries = 0

    def memory_size(self) -> dict:
        """How many facts the memory holds, per method and kind (counts of set elements)."""
        def count(v) -> int:
            if isinstance(v, (set, frozenset)) or hasattr(v, "__len__") and not isinstance(v, (dict, str)):
                return len(v)
            if isinstance(v, dict):
                return sum(count(x) for x in v.values()) if v and not all(isinstance(x, bool) for x in
                                                                           v.values()) else len(v)
            return 0

        return {owner: {kind: count(v) for kind, v in facts.items()}
                for owner, facts in self.memory.items() if isinstance(facts, dict)}


def cold_and_warm(library: PolytopeLibrary, method: str, options: dict | None, queries: list[dict],
                  time_limit: float = 10.0, progress=None) -> list[dict]:
    """Each query answered twice in this process, alternately: by a planner that forgets every query
    (cold) and by one that keeps what it learned (warm, the queries in order). One row per query:
    both statuses, l, k, LPs and t_solve, and whether the answers (status, l, sequence) agree."""
    cold, warm = Planner(library, method, options), Planner(library, method, options)
    rows = []
    for q in queries:
        a = cold.plan(q["x0"], q["xf"], time_limit=time_limit, remember=False)
        b = warm.plan(q["x0"], q["xf"], time_limit=time_limit)
        rows.append({"query": q.get("id", len(rows)), "kind": q.get("kind", ""),
                     "same": (a.status, a.l, a.sequence) == (b.status, b.l, b.sequence),
                     **{f"{name}_{side}": getattr(r, name) for side, r in (("cold", a), ("warm", b))
                        for name in ("status", "l", "k", "lps", "t_solve_ms")}})
        if progress is not None:
            progress(rows[-1])
    return rows
