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

Leaves (k = l) are decided by the exact sequence LP, which also returns the omegas. Every LP of a
node (prefix, backward, leaf) is solved on one Highs object edited in place as the search moves
(`PrefixModel`: a child appends its segment's rows, backtracking deletes them, each solve warm-starts
from the last basis): on system 1's default library bnb visits 2.3-2.8x the nodes per second of
loading each LP afresh (20 s runs, old and new code alternating beside another benchmark process).
The backward sets' support LPs stop at the first solve that proves the set empty.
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

from paamp_bench.builder import FormulationBuilder
from paamp_bench.errors import InputError
from paamp_bench.lp import INF, new_highs, pass_arrays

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


class PrefixModel:
    """The prefix LP (the sequence LP of pi_1..pi_k from x0 without xf: paper eq. (7), pi fixed) kept in one
    Highs object and edited in place as the depth-first search moves: a child appends its segment (n
    columns, its 2 linking rows and its polytope's rows, all taken from the shared builder's blocks),
    backtracking deletes them, and every solve starts from the basis of the previous one (dual simplex
    warm start) instead of loading a new model. Extra rows for one solve (the `backward` rule's polygon on
    the last end state, the leaf's xf rows) are appended and deleted after it."""

    def __init__(self, builder: FormulationBuilder, x0):
        self.builder, self.n = builder, builder.n
        self.x0 = np.asarray(x0, dtype=float)
        self.h = new_highs()
        # the options of SequenceLP: presolve off, Dantzig pricing, no scaling
        self.h.setOptionValue("presolve", "off")
        self.h.setOptionValue("simplex_dual_edge_weight_strategy", 0)
        self.h.setOptionValue("simplex_scale_strategy", 0)
        self.col_lo, self.col_hi = (np.asarray(v, dtype=float) for v in builder._box)
        self.prefix: list[int] = []
        self.row_ends: list[int] = []  # rows in the model after each segment
        self.count = 0
        self._templates: dict = {}
        self._zeros, self._no_starts = np.zeros(self.n), np.zeros(self.n, dtype=np.int32)
        self._no_index = np.zeros(0, dtype=np.int32)

    def _template(self, j: int, first: bool) -> tuple:
        """The rows a segment in polytope j adds: its 2 linking rows (H(0) omega = x0 for the first segment,
        else continuity with the previous one) and S_j's rows, as CSR pieces with column indices relative
        to the previous segment's first column (the first segment's own), built once per polytope."""
        key = (j, first)
        if key not in self._templates:
            n = self.n
            lens, idx, val = self.builder._linking_csr(1 if first else 2, False)
            skip = 0 if first else int(lens[:2].sum())  # of two segments, the continuity rows are the last two
            p_lens, p_idx, p_val, b = self.builder._blocks[j]
            row_len = np.concatenate([lens[-2:], p_lens])
            starts = np.concatenate([[0], np.cumsum(row_len)[:-1]]).astype(np.int32)
            indices = np.concatenate([idx[skip:], p_idx + (0 if first else n)]).astype(np.int32)
            rhs = self.x0 if first else np.zeros(2)
            self._templates[key] = (starts, indices, np.concatenate([val[skip:], p_val]),
                                    np.concatenate([rhs, np.full(len(b), -INF)]), np.concatenate([rhs, b]))
        return self._templates[key]

    def _push(self, j: int) -> None:
        k, n = len(self.prefix), self.n
        self.h.addCols(n, self._zeros, self.col_lo, self.col_hi, 0, self._no_starts, self._no_index, self._zeros[:0])
        starts, indices, values, lower, upper = self._template(j, k == 0)
        self.h.addRows(len(lower), lower, upper, len(values), starts, indices + (max(k - 1, 0) * n), values)
        self.prefix.append(int(j))
        self.row_ends.append((self.row_ends[-1] if self.row_ends else 0) + len(lower))

    def _pop(self) -> None:
        k, n = len(self.prefix) - 1, self.n
        r0, r1 = (self.row_ends[k - 1] if k else 0), self.row_ends[k]
        self.h.deleteRows(r1 - r0, np.arange(r0, r1, dtype=np.int32))
        self.h.deleteCols(n, np.arange(k * n, (k + 1) * n, dtype=np.int32))
        self.prefix.pop()
        self.row_ends.pop()

    def _sync(self, prefix: list[int]) -> None:
        common = 0
        while common < min(len(prefix), len(self.prefix)) and prefix[common] == self.prefix[common]:
            common += 1
        while len(self.prefix) > common:
            self._pop()
        for j in prefix[common:]:
            self._push(j)

    def feasible(self, prefix: list[int], C: np.ndarray | None = None, upper: np.ndarray | None = None,
                 lower: np.ndarray | None = None) -> bool:
        """Whether the prefix's LP is feasible, with lower <= C x_end <= upper on its end state
        x_end = H(T) omega_k if C is given (lower None: -inf). Anything but a proved infeasibility counts
        as feasible, so that a failed solve never prunes."""
        self._sync(prefix)
        extra = 0
        if C is not None:
            k, n = len(prefix) - 1, self.n
            extra = C.shape[0]
            lo = np.full(extra, -INF) if lower is None else np.asarray(lower, dtype=float)
            self.h.addRows(extra, lo, np.asarray(upper, dtype=float), extra * n,
                           (np.arange(extra) * n).astype(np.int32),
                           np.tile(np.arange(k * n, (k + 1) * n, dtype=np.int32), extra), C.ravel())
        self.h.run()
        self.count += 1
        self.status = self.h.getModelStatus()
        if extra:
            r0 = self.row_ends[-1]
            self.h.deleteRows(extra, np.arange(r0, r0 + extra, dtype=np.int32))
        return self.status != highspy.HighsModelStatus.kInfeasible

    def plan(self, prefix: list[int], xf) -> np.ndarray | None:
        """The omegas (k, n) of the prefix's LP with H(T) omega_k = xf when it is solved to optimality
        (the leaf test: the full sequence LP), else None."""
        xf = np.asarray(xf, dtype=float)
        self.feasible(prefix, self.builder.HT, xf, xf)
        if self.status != highspy.HighsModelStatus.kOptimal:
            return None
        return np.asarray(self.h.getSolution().col_value).reshape(len(prefix), self.n)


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
        self.prefixes: PrefixModel | None = None
        self.unions: dict[tuple[int, bytes], np.ndarray | None] = {}
        self.h = new_highs()
        self.h.setOptionValue("presolve", "off")
        self._cols = np.arange(builder.n, dtype=np.int32)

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
                self.memo[key] = self._supports(np.vstack([A, extra[0]]), np.concatenate([b, extra[1]]))
        return self.memo[key]

    def _supports(self, A: np.ndarray, b: np.ndarray) -> np.ndarray:
        """max over {A omega <= b} of d . H(0) omega for every direction d, on one reused Highs object whose
        costs change per direction (the previous optimum stays a primal feasible start). All -inf as soon
        as a solve proves the set empty (the set does not depend on the direction: measured on system 8's
        default library this skips 19 of every 20 support LPs); +inf, which prunes nothing, for a direction
        whose solve ends otherwise."""
        n = A.shape[1]
        pass_arrays(self.h, np.zeros(n), sp.csr_matrix(A), np.full(len(b), -INF), b, np.full(n, -INF),
                    np.full(n, INF))
        self.h.changeObjectiveSense(highspy.ObjSense.kMaximize)
        values = np.full(len(self.C0), np.inf)
        for d, c in enumerate(self.C0):
            self.h.changeColsCost(n, self._cols, c)
            self.h.run()
            self.stats["backward_lps"] += 1
            status = self.h.getModelStatus()
            if status == highspy.HighsModelStatus.kInfeasible:
                return np.full(len(self.C0), -np.inf)
            if status == highspy.HighsModelStatus.kOptimal:
                values[d] = self.h.getInfo().objective_function_value
        return values

    def union(self, r: int, polytopes: np.ndarray) -> np.ndarray | None:
        """max_i h_{r,i} over the polytopes (the outer polygon of their union), None if all are empty; kept
        per (r, polytope set), which depends on the node's last polytope and r only."""
        key = (r, np.asarray(polytopes, dtype=np.int64).tobytes())
        if key not in self.unions:
            if not len(polytopes):
                self.unions[key] = None
            else:
                c = np.max([self.support(r, int(i)) for i in polytopes], axis=0)
                self.unions[key] = None if np.all(c == -np.inf) else c
        return self.unions[key]

    def may_complete(self, prefix: list[int], children: np.ndarray, r: int, x0,
                     prefixes: PrefixModel | None = None) -> bool:
        """Whether the prefix (feasible from x0) can end in P_r(children) (one LP: the prefix's LP plus a row
        per direction on its end state, in `prefixes` or a model of this x0 kept here); False proves that no
        completion by r more segments through the children exists."""
        c = self.union(r, children)
        if c is None:
            return False
        if prefixes is None:
            if self.prefixes is None or not np.array_equal(self.prefixes.x0, np.asarray(x0, dtype=float)):
                self.prefixes = PrefixModel(self.builder, x0)
            prefixes = self.prefixes
        self.stats["backward_node_lps"] += 1
        return prefixes.feasible(prefix, self.CT, c + 1e-7)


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

        prefixes = PrefixModel(builder, problem.x0)  # the prefix, backward and leaf LPs, edited in place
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
                solution = self._search(l, sg, opts, relax, problem, deadline, stats, prefix_ok, backward, prefixes)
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
    def _next(l: int, prefix: list[int], sg: "SearchGraph", opts: dict) -> np.ndarray:
        """Mask of the polytopes segment k + 1 may use after the prefix (row k of `_allowed`)."""
        k = len(prefix)
        if k == 0:
            mask = sg.starts.copy()
        else:
            mask = sg.adj[prefix[-1]].copy() if opts["graph"] else np.ones(len(sg.starts), dtype=bool)
        if opts["distance"]:
            mask &= sg.dist <= (l - 1 - k)
        if k == l - 1:
            mask &= sg.goals
        return mask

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

    def _search(self, l: int, sg: "SearchGraph", opts: dict, relax, problem: Problem, deadline: float,
                stats: dict, prefix_ok: dict, backward: "BackwardHull | None", prefixes: PrefixModel):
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
                W = prefixes.plan(prefix, xf)
                if W is not None:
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
                    prefix_ok[key] = prefixes.feasible(prefix)
                if not prefix_ok[key]:
                    stats["pruned_prefix"] += 1
                    continue
            # the hull relaxation needs every segment's allowed set; the other rules only the next one's
            allowed = self._allowed(l, prefix, sg, opts) if relax is not None else None
            children = np.flatnonzero(allowed[k] if allowed is not None else self._next(l, prefix, sg, opts))
            if len(children) == 0:
                continue
            if near_end and k > 0 and not backward.may_complete(prefix, children, l - k, x0, prefixes):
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
