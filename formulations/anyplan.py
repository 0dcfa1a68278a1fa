"""bnb in any-plan mode: depth-first over the disjunctions, the first admissible plan of at most L segments.

The tree is bnb's (prefixes pi_1..pi_k fixed in time order, children the mode-graph
successors of pi_k, `formulations.bnb`), but there is no horizon sweep: one depth-first
search over prefixes of length <= L = max_horizon, and every node whose polytope may hold
xf at its end (a goal polytope of the graph) is a candidate leaf, decided by the exact
sequence LP with xf. The first feasible one is the answer: a plan of at most L segments,
not proved minimal (track "first plan"). Children are visited in increasing graph distance
to a goal polytope (ties by index), so the search dives toward xf.

Rules, as in bnb: `prefix` (prune a prefix whose forward reachable set from x0 is empty: one
LP, kept in the planner's memory per x0) and `distance` (prune when k + distance > L). A
search that exhausts the tree proves that no plan of at most L segments exists on the library.
"""

from __future__ import annotations

import time

import numpy as np

from .base import FIRST_PLAN, Option, Problem, Stopwatch, register
from .bnb import BranchAndBound, PrefixModel, SearchGraph, _Timeout


@register
class BnbAnyPlan(BranchAndBound):
    name = "bnb-any"
    track = FIRST_PLAN
    description = "bnb's tree depth-first, no horizon sweep: the first admissible plan of at most L segments"
    options = (
        Option("distance", "bool", True, "prune when k + graph distance to a goal polytope > L"),
        Option("prefix", "bool", True, "prune a prefix whose forward reachable set from x0 is empty (one LP)"),
        Option("max_horizon", "int", 12, "most segments L of a plan", minimum=1),
    )

    @classmethod
    def check_options(cls, opts: dict) -> None:
        """Every option combination is valid (the graph rule is always on)."""

    def solve(self, problem: Problem):
        opts = self.resolve_options(problem.options)
        settings = dict(opts, time_limit=problem.time_limit, graph=True)
        build = Stopwatch()
        builder = self.compiled(problem.library)
        builder.big_m
        sg = SearchGraph.of(problem, True)
        t_build = build.ms
        prefixes = PrefixModel(builder, problem.x0)  # prefix and leaf LPs, edited in place (bnb's)
        stats = {"nodes": 0, "prefix_lps": 0, "leaf_lps": 0, "pruned_distance": 0, "pruned_prefix": 0}
        prefix_ok = problem.recall(self.name).setdefault("prefix_ok", {}).setdefault(
            tuple(float(v) for v in problem.x0), {})
        deadline = time.perf_counter() + problem.time_limit
        clock = Stopwatch()
        L = opts["max_horizon"]
        try:
            found = self._dive(L, sg, opts, prefixes, problem, deadline, stats, prefix_ok)
            status = "solved" if found else "infeasible"
            message = ("first plan depth-first (length not proved minimal)" if found else
                       f"tree exhausted: proved that no plan of at most {L} segments exists on this library")
        except _Timeout:
            found, status, message = None, "timeout", f"time limit {problem.time_limit:g} s reached"
        res = self.base_result(problem, status, settings, t_solve_ms=clock.ms, t_build_ms=t_build,
                               nodes=stats["nodes"], lps=stats["prefix_lps"] + stats["leaf_lps"], message=message)
        res.settings["search_stats"] = stats
        if found:
            seq, W = found
            res.sequence, res.omegas, res.l = [int(i) for i in seq], W.tolist(), len(seq)
        return res

    @staticmethod
    def _dive(L: int, sg: SearchGraph, opts: dict, prefixes: PrefixModel, problem: Problem, deadline: float,
              stats: dict, prefix_ok: dict):
        """Depth-first over prefixes of length <= L; the first (sequence, omegas) whose LP with xf is feasible."""
        xf = problem.xf
        order = np.lexsort((np.arange(len(sg.dist)), sg.dist))  # closest to a goal first
        rank = np.empty_like(order)
        rank[order] = np.arange(len(order))
        stack: list[list[int]] = [[int(j)] for j in np.flatnonzero(sg.starts)[::-1]]
        stack.sort(key=lambda p: -rank[p[0]])
        while stack:
            if time.perf_counter() >= deadline:
                raise _Timeout
            prefix = stack.pop()
            stats["nodes"] += 1
            k, last = len(prefix), prefix[-1]
            if opts["distance"] and k + sg.dist[last] > L:
                stats["pruned_distance"] += 1
                continue
            if opts["prefix"]:
                key = tuple(prefix)
                if key not in prefix_ok:
                    stats["prefix_lps"] += 1
                    prefix_ok[key] = prefixes.feasible(prefix)
                if not prefix_ok[key]:
                    stats["pruned_prefix"] += 1
                    continue
            if sg.goals[last]:
                stats["leaf_lps"] += 1
                W = prefixes.plan(prefix, xf)
                if W is not None:
                    return prefix, W
            if k < L:
                children = np.flatnonzero(sg.adj[last])
                children = children[np.argsort(-rank[children], kind="stable")]  # best popped first
                stack.extend(prefix + [int(j)] for j in children)
        return None
