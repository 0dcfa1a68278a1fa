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
- `backward` (meeting in the middle, R = 2 by default): B_r(j), the states
  from which r segments starting in S_j reach xf, kept as an outer polygon
  (support values in `directions` unit directions of the (q, qd) plane, 64 by
  default, one LP each, computed lazily per query: `BackwardHull`). A prefix
  r <= R segments short of l is pruned when its end state cannot lie in the
  outer polygon of the union of its children's B_r: its sequence LP without xf
  plus one row per direction, one LP that also does the `prefix` test's work.
  Measured on the default libraries (swing-up): with R = 1 and 16 directions
  bnb took 17-81 s on systems 2, 5, 6 and did not finish system 1 in 120 s;
  with R = 2 and 64 directions 1.2-2.9 s and 94 s (system 1, l = 6 proved):
  nodes drop 11-16x (system 6: 12 939 -> 1156; 128 directions prune no more,
  R = 3 prunes little more for 3x the support LPs). On systems 3, 4, 7, 8,
  whose trees are small, the support LPs of B_2 cost more than they save:
  0.5-2.4 s against 0.06-1.8 s (the grid's bnb ablation rows measure both).
All four are sound: each removes only prefixes that no feasible plan of
length l extends (tests/test_formulations.py: a case that an unsound rule would cut,
and the `backward` rule's polygons against exact projections).

Leaves (k = l) are decided by the exact sequence LP, which also returns the omegas.
Options: graph, distance, prefix (True), backward (2), directions (64), relax (False: measured on systems 3, 4,
7, 8 it cuts nodes by 2-3x but each warm-started hull LP costs about 100-400 ms
against about 0.5 ms for a prefix LP, so it is 40-140x slower overall),
max_horizon (12), min_horizon (1; min = max searches one fixed horizon). Prefix LP results are kept across the horizons of one solve
(a prefix's forward reachability does not depend on l).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import highspy
import numpy as np
import scipy.sparse as sp

from paamp_bench.builder import FormulationBuilder, SequenceLP
from paamp_bench.errors import InputError
from paamp_bench.lp import PolytopeLP, new_highs, pass_arrays

from .base import Formulation, Option, Problem, Stopwatch, register
from .milp import MIN_HORIZON, check_horizons, horizons_words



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


class BackwardHull:
    """The `backward` rule (module docstring): outer polygons of the backward reachable sets, by support
    functions in `directions` (that many unit vectors of the (q, qd) plane), computed lazily and kept for
    the solve.

    B_1(j) = H_0 {omega in S_j : H_T omega = xf} for a goal polytope j; B_r(j) = H_0 {omega in S_j :
    H_T omega in P_{r-1}(j)}, where P_{r-1}(j) = {x : d . x <= max_i h_{r-1,i}(d)} over the successors i
    of j that can still reach a goal in r - 2 further segments. h_{r,j}(d) = max d . x over B_r(j) is one LP
    per direction; -inf marks an empty set. Each P is a superset of the exact union of the B_{r-1}(i)
    (the support function of a union's hull is the max of the supports), so every B_r(j) here contains
    the exact one, and a prefix whose end state misses P_r(children) has no completion: pruning is sound."""

    def __init__(self, builder: FormulationBuilder, sg: "SearchGraph", xf, stats: dict, directions: int = 64):
        self.builder, self.sg, self.stats = builder, sg, stats
        angles = np.linspace(0, 2 * np.pi, directions, endpoint=False)
        self.directions = np.column_stack([np.cos(angles), np.sin(angles)])
        self.xf = np.asarray(xf, float)
        seg = builder.library.system.segment
        self.C0, self.CT = self.directions @ seg.H0, self.directions @ seg.HT
        self.memo: dict[tuple[int, int], np.ndarray] = {}
        self.h = new_highs()
        self.h.setOptionValue("presolve", "off")

    def support(self, r: int, j: int) -> np.ndarray:
        """h_{r,j} in `directions` (all -inf if B_r(j) is empty)."""
        key = (r, j)
        if key not in self.memo:
            sg, seg = self.sg, self.builder.library.system.segment
            A, b = self.builder.library.polytope(j)
            empty = np.full(len(self.directions), -np.inf)
            if r == 1:
                extra = (np.vstack([seg.HT, -seg.HT]), np.concatenate([self.xf + 1e-9, -self.xf + 1e-9])) \
                    if sg.goals[j] else None
            else:
                nxt = np.flatnonzero(sg.adj[j] & (sg.dist <= r - 2))
                c = self.union(r - 1, nxt)
                extra = None if c is None else (self.CT, c + 1e-9)
            if extra is None:
                self.memo[key] = empty
            else:
                lp = PolytopeLP(np.vstack([A, extra[0]]), np.concatenate([b, extra[1]]))
                h = lp.support(self.C0)
                self.stats["backward_lps"] += len(h)
                self.memo[key] = h if np.all(np.isfinite(h)) else empty
        return self.memo[key]

    def union(self, r: int, polytopes: np.ndarray) -> np.ndarray | None:
        """max_i h_{r,i} over the polytopes (the outer polygon of their union), None if all are empty."""
        if not len(polytopes):
            return None
        c = np.max([self.support(r, int(i)) for i in polytopes], axis=0)
        return None if np.all(c == -np.inf) else c

    def may_complete(self, prefix: list[int], children: np.ndarray, r: int, x0) -> bool:
        """Whether the prefix (feasible from x0) can end in P_r(children) (one LP); False proves that no
        completion by r more segments through the children exists."""
        c = self.union(r, children)
        if c is None:
            return False
        model = self.builder.sequence_lp(prefix, x0, None)
        n, k = self.builder.n, len(prefix)
        T = np.zeros((len(c), k * n))
        T[:, (k - 1) * n:] = self.CT
        A = sp.vstack([model.A, sp.csr_matrix(T)]).tocsr()
        pass_arrays(self.h, model.c, A, np.concatenate([model.row_lo, np.full(len(c), -np.inf)]),
                    np.concatenate([model.row_hi, c + 1e-7]), model.col_lo, model.col_hi)
        self.h.run()
        self.stats["backward_node_lps"] += 1
        return self.h.getModelStatus() != highspy.HighsModelStatus.kInfeasible


@register
class BranchAndBound(Formulation):
    name = "bnb"
    description = "branch-and-bound on the disjunctions: prefix order, mode graph, hull LP warm starts (highspy)"
    solver = "highs"
    options = (
        Option("graph", "bool", True, "children of pi_k are its mode-graph successors; ends in the boundary sets"),
        Option("distance", "bool", True, "prune when k + graph distance to a goal polytope > l (needs graph)"),
        Option("prefix", "bool", True, "prune a prefix whose forward reachable set from x0 is empty (one LP)"),
        Option("backward", "int", 2, "prune a prefix r <= backward segments short whose end state misses the "
                                        "outer polygon of the states that reach xf in r segments (0: off; needs "
                                        "graph)", minimum=0),
        Option("directions", "int", 64, "backward: support directions of each outer polygon", minimum=3),
        Option("relax", "bool", False, "prune by the warm-started hull relaxation LP at every node"),
        Option("max_horizon", "int", 12, "largest horizon l swept (segments)", minimum=1),
        MIN_HORIZON,
    )

    @classmethod
    def check_options(cls, opts: dict) -> None:
        check_horizons(cls.name, opts)
        if opts["distance"] and not opts["graph"]:
            raise InputError("bnb option distance=true needs graph=true (distances are measured in the mode "
                             "graph): set distance=false too")
        if opts["backward"] > 0 and not opts["graph"]:
            raise InputError("bnb option backward > 0 needs graph=true (backward sets follow the mode graph's "
                             "edges to its goal polytopes): set backward=0 too")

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
                 "pruned_prefix": 0, "pruned_relaxation": 0, "backward_lps": 0, "backward_node_lps": 0,
                 "pruned_backward": 0}
        deadline = time.perf_counter() + problem.time_limit
        clock = Stopwatch()
        backward = BackwardHull(builder, sg, problem.xf, stats, opts["directions"]) if opts["backward"] > 0 else None
        # a prefix's forward reachability from x0 depends on neither l nor xf: shared by the horizons of
        # this solve, and by later queries from the same x0 when a planner keeps the memory
        prefix_ok = problem.recall(self.name).setdefault("prefix_ok", {}).setdefault(
            tuple(float(v) for v in problem.x0), {})
        per_horizon = []
        status, message, solution = "infeasible", "", None
        first = opts["min_horizon"]
        for l in range(first, opts["max_horizon"] + 1):
            hc = Stopwatch()
            nodes_before = stats["nodes"]
            relax = None
            if opts["relax"]:
                bc = Stopwatch()
                relax = HullRelaxation(builder, l, problem.x0, problem.xf)
                t_build += bc.ms
            try:
                solution = self._search(l, sg, opts, relax, seq_lp, problem, deadline, stats, prefix_ok, backward)
            except _Timeout:
                per_horizon.append({"l": l, "status": "timeout", "t_solve_ms": hc.ms,
                                    "nodes": stats["nodes"] - nodes_before})
                status = "timeout"
                message = f"time limit {problem.time_limit:g} s reached in horizon l = {l}" + \
                          (f"; infeasible proved for {horizons_words(first, l - 1)}" if l > first else "")
                break
            per_horizon.append({"l": l, "status": "feasible" if solution else "infeasible", "t_solve_ms": hc.ms,
                                "nodes": stats["nodes"] - nodes_before})
            if solution is not None:
                status = "solved"
                break
        else:
            message = (f"every tree for {horizons_words(first, opts['max_horizon'])} exhausted: proved infeasible "
                       "on this library")
        t_solve = clock.ms
        lps = stats["relaxation_lps"] + stats["prefix_lps"] + stats["leaf_lps"] + stats["backward_lps"] \
            + stats["backward_node_lps"]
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
                stats: dict, prefix_ok: dict, backward: "BackwardHull | None" = None):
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
            near_end = backward is not None and l - k <= opts["backward"]
            if k > 0 and opts["prefix"] and not near_end:  # the backward LP below implies the prefix LP
                key = tuple(prefix)
                if key not in prefix_ok:  # a prefix's forward reachability does not depend on l
                    stats["prefix_lps"] += 1
                    prefix_ok[key] = seq_lp.solve(prefix, x0, None)[0]
                if not prefix_ok[key]:
                    stats["pruned_prefix"] += 1
                    continue
            allowed = self._allowed(l, prefix, sg, opts)
            children = np.flatnonzero(allowed[k])
            if len(children) == 0:
                continue
            if near_end and k > 0 and not backward.may_complete(prefix, children, l - k, x0):
                stats["pruned_backward"] += 1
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
