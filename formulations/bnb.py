"""Branch-and-bound over the polytope disjunctions, written for this problem.

For a horizon of l segments a node fixes the polytopes of a *prefix*
pi_1..pi_k (segments are fixed in time order); its children fix segment k+1
to each allowed polytope. The horizon is swept l = 1, 2, ... as in the MILPs;
the first l with a feasible leaf is the minimal horizon, proved by the
exhausted trees of the shorter ones.

Relaxation (rule `relax`): the convex-hull (perspective) MILP of the shared
builder, loaded once per horizon into highspy as an LP (binaries relaxed to
[0, 1]). A node only changes the bounds of the z columns: fixed segments get
z_{s,pi_s} = 1 and every other z_{s,i} = 0, so their omegas are exactly in
S_{pi_s}; undecided segments keep z in [0, 1] on their allowed polytopes, so
omega_s ranges over the convex hull of their union. HiGHS re-solves from the
previous basis (warm start; the model is never rebuilt). An infeasible
relaxation prunes the node; children are visited in decreasing z_{k+1,j} of
the parent's relaxation (depth-first).

Structure the general solvers cannot see, each switchable:
- `graph`: pi_{k+1} must be a successor of pi_k in the mode graph G (edge i->j
  iff X_f(S_i) and X_0(S_j) intersect: necessary for continuity), pi_1 must
  have x0 in X_0, pi_l must have xf in X_f. Undecided segments are restricted
  to the polytopes reachable in the right number of steps.
- `distance`: prune when k + (graph distance from pi_k to a goal polytope) > l
  (needs `graph`).
- `prefix`: prune when the prefix alone is inadmissible, i.e. its forward
  reachable set from x0 is empty (one small LP, the sequence LP without xf).
All three are sound: each removes only prefixes that no feasible plan of
length l extends (see tests/test_bnb.py for a case that an unsound rule would cut).

Leaves (k = l) are decided by the exact sequence LP, which also returns the omegas.
Options: graph, distance, prefix (True), relax (False: measured on systems 3, 4,
7, 8 it cuts nodes by 2-3x but each warm-started hull LP costs about 100-400 ms
against about 0.5 ms for a prefix LP, so it is 40-140x slower overall),
max_horizon (12).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import highspy
import numpy as np

from paamp_bench.builder import FormulationBuilder, SequenceLP
from paamp_bench.errors import InputError
from paamp_bench.lp import new_highs, pass_arrays

from .base import Formulation, Option, Problem, Stopwatch, register



class _Timeout(Exception):
    pass


@dataclass
class SearchGraph:
    """What the graph rules read: successor matrix adj[i, j], start and goal masks, and dist[j], the fewest
    further segments from j to a goal polytope. Without the graph rule every transition is allowed."""

    adj: np.ndarray
    starts: np.ndarray
    goals: np.ndarray
    dist: np.ndarray

    @classmethod
    def of(cls, problem: Problem, use_graph: bool) -> "SearchGraph":
        m = problem.library.m
        if use_graph:
            g = problem.graph
            adj = np.zeros((m, m), dtype=bool)
            if len(g.edges):
                adj[g.edges[:, 0], g.edges[:, 1]] = True
            starts = np.zeros(m, dtype=bool)
            starts[g.starts(problem.x0)] = True
            goals = np.zeros(m, dtype=bool)
            goals[g.goals(problem.xf)] = True
        else:
            adj, starts, goals = (np.ones((m, m), dtype=bool), np.ones(m, dtype=bool), np.ones(m, dtype=bool))
        # breadth-first on reversed edges
        dist = np.full(m, np.iinfo(np.int32).max, dtype=np.int64)
        dist[goals] = 0
        frontier = goals.copy()
        step = 0
        while frontier.any():
            step += 1
            new = adj[:, frontier].any(axis=1) & (dist > step)
            dist[new] = step
            frontier = new
        return cls(adj, starts, goals, dist)


class HullRelaxation:
    """The hull LP of one horizon on a reused Highs object; nodes change z bounds only."""

    def __init__(self, builder: FormulationBuilder, l: int, x0, xf, threads: int = 1):
        self.model = builder.milp(l, x0, xf, "hull")
        M = self.model
        self.h = new_highs(threads)
        pass_arrays(self.h, M.c, M.A, M.row_lo, M.row_hi, M.col_lo, M.col_hi)  # integrality dropped: an LP
        self.z = M.z_cols.ravel().astype(np.int32)
        self.shape = M.z_cols.shape

    def solve(self, allowed: np.ndarray, fixed: list[int], time_left: float) -> np.ndarray | None:
        """z values (l, m) of the relaxation, or None if it is infeasible."""
        l, m = self.shape
        hi = allowed.astype(float)
        lo = np.zeros((l, m))
        for s, i in enumerate(fixed):
            hi[s] = 0.0
            hi[s, i] = 1.0
            lo[s, i] = 1.0
        self.h.setOptionValue("time_limit", max(time_left, 1e-3))
        self.h.changeColsBounds(len(self.z), self.z, lo.ravel(), hi.ravel())
        self.h.run()
        st = self.h.getModelStatus()
        if st == highspy.HighsModelStatus.kInfeasible:
            return None
        if st == highspy.HighsModelStatus.kTimeLimit:
            raise _Timeout
        if st != highspy.HighsModelStatus.kOptimal:
            raise RuntimeError(f"relaxation LP ended with {self.h.modelStatusToString(st)}")
        x = np.asarray(self.h.getSolution().col_value)
        return x[self.model.z_cols]


@register
class BranchAndBound(Formulation):
    name = "bnb"
    description = "branch-and-bound on the disjunctions: prefix order, mode graph, hull LP warm starts (highspy)"
    solver = "highs"
    options = (
        Option("graph", "bool", True, "children of pi_k are its mode-graph successors; ends in the boundary sets"),
        Option("distance", "bool", True, "prune when k + graph distance to a goal polytope > l (needs graph)"),
        Option("prefix", "bool", True, "prune a prefix whose forward reachable set from x0 is empty (one LP)"),
        Option("relax", "bool", False, "prune by the warm-started hull relaxation LP at every node"),
        Option("max_horizon", "int", 12, "largest horizon l swept (segments)", minimum=1),
    )

    @classmethod
    def check_options(cls, opts: dict) -> None:
        if opts["distance"] and not opts["graph"]:
            raise InputError("bnb option distance=true needs graph=true (distances are measured in the mode "
                             "graph): set distance=false too")

    def solve(self, problem: Problem):
        opts = self.resolve_options(problem.options)
        settings = dict(opts, time_limit=problem.time_limit)
        build = Stopwatch()
        lib = problem.library
        builder = self.compiled(lib)
        builder.big_m  # bounding boxes, as for the MILPs: the library compile
        sg = SearchGraph.of(problem, opts["graph"])
        t_build = build.ms

        seq_lp = SequenceLP(builder)
        stats = {"nodes": 0, "relaxation_lps": 0, "prefix_lps": 0, "leaf_lps": 0, "pruned_distance": 0,
                 "pruned_prefix": 0, "pruned_relaxation": 0}
        deadline = time.perf_counter() + problem.time_limit
        per_horizon = []
        clock = Stopwatch()
        status, message, solution = "infeasible", "", None
        for l in range(1, opts["max_horizon"] + 1):
            hc = Stopwatch()
            nodes_before = stats["nodes"]
            relax = None
            if opts["relax"]:
                bc = Stopwatch()
                relax = HullRelaxation(builder, l, problem.x0, problem.xf)
                t_build += bc.ms
            try:
                solution = self._search(l, sg, opts, relax, seq_lp, problem, deadline, stats)
            except _Timeout:
                per_horizon.append({"l": l, "status": "timeout", "t_solve_ms": hc.ms,
                                    "nodes": stats["nodes"] - nodes_before})
                status = "timeout"
                message = f"time limit {problem.time_limit:g} s reached in horizon l = {l}" + \
                          (f"; infeasible proved for l <= {l - 1}" if l > 1 else "")
                break
            per_horizon.append({"l": l, "status": "feasible" if solution else "infeasible", "t_solve_ms": hc.ms,
                                "nodes": stats["nodes"] - nodes_before})
            if solution is not None:
                status = "solved"
                break
        else:
            message = f"every tree for l <= {opts['max_horizon']} exhausted: proved infeasible on this library"
        t_solve = clock.ms
        lps = stats["relaxation_lps"] + stats["prefix_lps"] + stats["leaf_lps"]
        res = self.base_result(problem, status, settings, t_solve_ms=t_solve, t_build_ms=t_build,
                               nodes=stats["nodes"], lps=lps, message=message, per_horizon=per_horizon)
        res.settings["search_stats"] = stats
        if solution is not None:
            seq, W = solution
            res.sequence = [int(i) for i in seq]
            res.omegas = W.tolist()
            res.l = len(seq)
            res.lT = len(seq) * float(lib.system.T)
        return res

    @staticmethod
    def _allowed(l: int, prefix: list[int], sg: "SearchGraph", opts: dict) -> np.ndarray:
        """(l, m) mask of the polytopes each segment may still use, given the prefix."""
        adj, starts, goals, dist = sg.adj, sg.starts, sg.goals, sg.dist
        m = len(starts)
        allowed = np.zeros((l, m), dtype=bool)
        k = len(prefix)
        for s, i in enumerate(prefix):
            allowed[s, i] = True
        if k == 0:
            frontier = starts.copy()
        else:
            frontier = adj[prefix[-1]].copy() if opts["graph"] else np.ones(m, dtype=bool)
        for s in range(k, l):
            mask = frontier.copy()
            if opts["distance"]:
                mask &= dist <= (l - 1 - s)
            if s == l - 1:
                mask &= goals
            allowed[s] = mask
            frontier = adj[mask].any(axis=0) if opts["graph"] else np.ones(m, dtype=bool)
        return allowed

    def _search(self, l: int, sg: "SearchGraph", opts: dict, relax, seq_lp, problem: Problem, deadline: float,
                stats: dict):
        """Depth-first over prefixes of length <= l; the first feasible leaf's (sequence, omegas), or None."""
        x0, xf, dist = problem.x0, problem.xf, sg.dist
        stack: list[list[int]] = [[]]
        while stack:
            if time.perf_counter() >= deadline:
                raise _Timeout
            prefix = stack.pop()
            stats["nodes"] += 1
            k = len(prefix)
            if k == l:
                stats["leaf_lps"] += 1
                ok, W = seq_lp.solve(prefix, x0, xf)
                if ok:
                    return prefix, W
                continue
            if k > 0 and opts["distance"] and k - 1 + dist[prefix[-1]] > l - 1:
                stats["pruned_distance"] += 1
                continue
            if k > 0 and opts["prefix"]:
                stats["prefix_lps"] += 1
                if not seq_lp.solve(prefix, x0, None)[0]:
                    stats["pruned_prefix"] += 1
                    continue
            allowed = self._allowed(l, prefix, sg, opts)
            children = np.flatnonzero(allowed[k])
            if len(children) == 0:
                continue
            if relax is not None:
                stats["relaxation_lps"] += 1
                z = relax.solve(allowed, prefix, deadline - time.perf_counter())
                if z is None:
                    stats["pruned_relaxation"] += 1
                    continue
                # depth-first: push the most promising child last so it is popped first
                children = children[np.argsort(z[k, children], kind="stable")]
            else:
                children = children[::-1]
            for j in children:
                stack.append(prefix + [int(j)])
        return None
