"""Branch-and-bound over the polytope disjunctions, written for this problem.

For a horizon of l segments a node fixes the polytopes of a *prefix*
pi_1..pi_k (segments are fixed in time order); its children fix segment k+1
to each allowed polytope. The horizon is swept l = 1, 2, ... as in the MILPs;
the first l with a feasible leaf is the minimal horizon, proved by the
exhausted trees (or the `forward` rule's empty segments) of the shorter ones.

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
- `forward` (meet in the middle before each horizon's tree): F_k(j), an outer polygon of the end
  states of k-segment prefixes from x0 ending in S_j, by support functions in `forward_directions`
  (32) unit directions, F_k(j) from the union of its predecessors' F_{k-1} (`BackwardHull.forward`;
  kept for the solve: F does not depend on l). For horizon l, segment k is met where k - 1 <= depth
  and l - k <= backward: polytope j survives iff {omega in S_j : H(0) omega in the predecessors'
  F_{k-1} union, H(T) omega in the successors' B_{l-k} union} is feasible (one LP); elsewhere a
  polytope survives iff its own F_k or B_{l-k+1} is not empty. The tree uses only surviving polytopes
  at each segment, and a segment with none proves the horizon infeasible without a tree. Buying
  polygons only when a tree is large (each step restarts the horizon's tree, its prefixes already
  proved dead skipped): a solve starts with no meet, and its first tree to solve more LPs than the
  library has polytopes starts it; the depth is then at least max(1, l - backward - 1) (one segment
  where both meet) and is deepened by one segment, up to `forward` (6), when a tree has solved a
  quarter as many LPs as the next layer of forward polygons costs at most (its candidate polytopes
  times the directions). Measured on the default libraries (swing-up, this machine, another
  benchmark process beside it): system 1 29.8 s -> 1.7 s (71 599 nodes in horizon 5 -> 1457 and a
  proof by the meet), system 2 1.2 s -> 0.8 s, systems 3-8 0.3-1.0 s; over system 1's query set
  the shifted geometric mean fell from 384 to 333 ms and two queries no longer time out at 10 s.
  F's union of predecessors is an outer polygon of the exact union, so by induction each F_k(j)
  contains the exact set, as B_r(j) does.
- `child_directions` (with backward >= 2): the union test of a prefix r >= 2 segments short passes
  when its end-state set E meets the hull of its children's B_r, which is loose: measured on system 1's
  default library, 1019 of the 1020 children of the prefixes that passed it could not start a
  completion. So a passing prefix takes E's support values in 16 of the 64 directions (one LP each on
  the prefix model, the objective changed in place) and drops every child j that a direction separates
  from B_r(j) (h_E(d) + h_{r,j}(-d) < 0: `BackwardHull.filter_children`); nodes fell 2591 -> 1634 there,
  and 1582 -> 505 on system 5.
- `dominance` (16 directions; once the meet has started, so small trees pay nothing): a prefix with
  r >= 2 segments left whose end-state set E lies inside the end-state set of a prefix already proved
  dead with r segments left is dead too, since a completion depends only on the state it starts from
  (`Dominance`: E's support values and maximisers in 16 directions, one LP each; containment proved by
  weak duality against the dead prefix's inner hull, no LP per pair; dead prefixes are kept for every
  horizon of the solve). Its support values also serve the child filter, which `filter_beyond` then
  runs one segment further out (r = backward + 1, against B_3) at no LP more. Measured on the swing-up
  (node and LP counts, deterministic): on the `paper` libraries system 1 4287 -> 387 nodes and 4613 ->
  3332 LPs, system 2 8360 -> 514 and 6842 -> 4551, system 7 5531 -> 2408 and 17 924 -> 14 255; on the
  default libraries nodes fall (system 1 1634 -> 453) but LPs stay or grow by up to 20 % (system 2
  1210 -> 1455): the 16 support LPs of a node cost what the subtrees they prune would have.
All eight are sound: each removes only prefixes that no feasible plan of
length l extends (tests/test_formulations.py: a case that an unsound rule would cut,
the `backward` and `forward` rules' polygons against exact projections, the proved plan inside
every meet mask).

Children are visited in decreasing volume of the mode graph's edge X_f(S_pi_k) & X_0(S_j) (the
graph's Monte-Carlo estimate), a heuristic that only orders the search: on system 1's default
library (forward polygons 3 deep) the feasible horizon's tree fell from 4011 to 827 nodes against index order.

Leaves (k = l) are decided by the exact sequence LP, which also returns the omegas. Every LP of a
node (prefix, backward, leaf) is solved on one Highs object edited in place as the search moves
(`PrefixModel`: a child appends its segment's rows, backtracking deletes them, each solve warm-starts
from the last basis): on system 1's default library bnb visits 2.3-2.8x the nodes per second of
loading each LP afresh (20 s runs, old and new code alternating beside another benchmark process).
The backward and forward sets' support values stop at the first solve that proves the set empty. The
first direction of a set is one HiGHS solve; every later one is reached from the last optimal vertex by
simplex pivots in numpy (`BackwardHull._walk`: leave the active row whose multiplier is negative, ratio
test; about 3 pivots per walk), and a vertex answers every direction for which its active rows give
a dual certificate (lambda = A_N^{-T} c >= 0; the value stored is lambda . b_N, a proved bound however the
vertex was found). HiGHS solves a direction only where a walk fails (a singular active set, an unbounded edge, cycling,
or a certificate that fails its checks).
Measured on system 1's default library (swing-up, same tree): support solves 2115 -> 432 HiGHS runs
(5242 pivots), t_solve 1.45-1.55 -> 1.18-1.25 s (single runs); a warm HiGHS support re-solve costs about 70 microseconds even
at one iteration. After a change of costs only, the previous basis stays primal feasible, so HiGHS's
re-solves use the primal simplex (measured on system 5: 5.1 simplex iterations per support LP against
7.1 with the dual simplex).
Options: graph, distance, prefix (True), backward (2), directions (64), child_directions (16), forward (6),
forward_directions (32),
relax (False: measured on systems 3, 4, 7, 8 it cuts nodes by 2-3x but each warm-started hull LP costs about
100-400 ms against about 0.5 ms for a prefix LP, so it is 40-140x slower overall),
max_horizon (12), min_horizon (1; min = max searches one fixed horizon). Prefix LP results are kept across the horizons of one solve
(a prefix's forward reachability does not depend on l).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import highspy
import numpy as np
from scipy.spatial import ConvexHull, QhullError

from paamp_bench.builder import FormulationBuilder
from paamp_bench.errors import InputError
from paamp_bench.lp import INF, new_highs, pass_arrays

from .base import Formulation, Option, Problem, Stopwatch, register
from .milp import MIN_HORIZON, check_horizons, horizons_words


# HiGHS simplex_strategy values: the dual simplex (HiGHS's default) for solves after rows or bounds change,
# the primal simplex for re-solves after a change of costs only (the basis is still primal feasible)
DUAL_SIMPLEX, PRIMAL_SIMPLEX = 1, 4
# `BackwardHull._walk` gives up after this many pivots per column (then HiGHS solves)
WALK_PIVOTS = 4


class _DenseRows:
    """A dense matrix in the CSR attributes `lp.pass_arrays` reads (shape, nnz, indptr, indices, data),
    built by numpy: scipy's csr_matrix costs about 50 microseconds per small polytope (measured), and
    the support and meet LPs load about 800 of them per swing-up on system 1."""

    def __init__(self, A: np.ndarray) -> None:
        nonzero = A != 0.0
        self.shape = A.shape
        self.indptr = np.concatenate([[0], np.cumsum(nonzero.sum(axis=1))]).astype(np.int32)
        self.indices = np.nonzero(nonzero)[1].astype(np.int32)
        self.data = A[nonzero]
        self.nnz = len(self.data)


class _Timeout(Exception):
    pass


class _Budget(Exception):
    """A horizon's tree solved its budget of LPs before the forward polygons reached their deepest."""


@dataclass
class SearchGraph:
    """What the graph rules read: successor matrix adj[i, j], start and goal masks, and dist[j], the fewest
    further segments from j to a goal polytope. Without the graph rule every transition is allowed."""

    adj: np.ndarray
    starts: np.ndarray
    goals: np.ndarray
    dist: np.ndarray
    overlap: np.ndarray  # the mode graph's edge volumes (0 off the edges), the children's visiting order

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
        overlap = np.zeros((m, m))
        if use_graph and len(g.edges):
            overlap[g.edges[:, 0], g.edges[:, 1]] = g.volumes
        return cls(adj, starts, goals, dist, overlap)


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

    def end_supports(self, prefix: list[int], C: np.ndarray, points: bool = False):
        """max of c . omega_k over the prefix's LP for every row c of C (d . H(T): support values of the
        prefix's exact end-state set in directions d), +inf where a solve is not optimal (nothing may be
        pruned by it). With `points`, also the maximisers' end states H(T) omega_k (len(C), 2), points of
        the end-state set (nan where a solve is not optimal). The costs change in place and are zeroed
        again after (every other solve is a feasibility LP), so each solve starts from the previous one's
        basis."""
        self._sync(prefix)
        k, n = len(prefix) - 1, self.n
        cols = np.arange(k * n, (k + 1) * n, dtype=np.int32)
        self.h.changeObjectiveSense(highspy.ObjSense.kMaximize)
        self.h.setOptionValue("simplex_strategy", PRIMAL_SIMPLEX)  # only the costs change
        values = np.full(len(C), np.inf)
        ends = np.full((len(C), 2), np.nan)
        try:
            for d, c in enumerate(C):
                self.h.changeColsCost(n, cols, c)
                self.h.run()
                self.count += 1
                if self.h.getModelStatus() != highspy.HighsModelStatus.kOptimal:  # the dual simplex, once
                    self.h.setOptionValue("simplex_strategy", DUAL_SIMPLEX)
                    self.h.clearSolver()
                    self.h.run()
                    self.count += 1
                    self.h.setOptionValue("simplex_strategy", PRIMAL_SIMPLEX)
                if self.h.getModelStatus() == highspy.HighsModelStatus.kOptimal:
                    values[d] = self.h.getInfo().objective_function_value
                    if points:
                        ends[d] = self.builder.HT @ np.asarray(self.h.getSolution().col_value)[k * n:]
        finally:
            self.h.setOptionValue("simplex_strategy", DUAL_SIMPLEX)
            self.h.changeColsCost(n, cols, self._zeros)
            self.h.changeObjectiveSense(highspy.ObjSense.kMinimize)
        return (values, ends) if points else values

    def plan(self, prefix: list[int], xf) -> np.ndarray | None:
        """The omegas (k, n) of the prefix's LP with H(T) omega_k = xf when it is solved to optimality
        (the leaf test: the full sequence LP), else None."""
        xf = np.asarray(xf, dtype=float)
        self.feasible(prefix, self.builder.HT, xf, xf)
        if self.status != highspy.HighsModelStatus.kOptimal:
            return None
        return np.asarray(self.h.getSolution().col_value).reshape(len(prefix), self.n)


class BackwardHull:
    """The `backward` and `forward` rules (module docstring): outer polygons of the backward (and forward)
    reachable sets, by support functions in `directions` (`forward_directions`) unit vectors of the (q, qd)
    plane, computed lazily and kept for the solve.

    B_1(j) = H_0 {omega in S_j : H_T omega = xf} for a goal polytope j; B_r(j) = H_0 {omega in S_j :
    H_T omega in P_{r-1}(j)}, where P_{r-1}(j) = {x : d . x <= max_i h_{r-1,i}(d)} over the successors i
    of j that can still reach a goal in r - 2 further segments. h_{r,j}(d) = max d . x over B_r(j) is one LP
    per direction; -inf marks an empty set. Each P is a superset of the exact union of the B_{r-1}(i)
    (the support function of a union's hull is the max of the supports), so every B_r(j) here contains
    the exact one, and a prefix whose end state misses P_r(children) has no completion: pruning is sound."""

    def __init__(self, builder: FormulationBuilder, sg: "SearchGraph", xf, stats: dict, directions: int = 64,
                 x0=None, deadline: float = np.inf, forward_directions: int = 32):
        self.builder, self.sg, self.stats, self.deadline = builder, sg, stats, deadline
        stats.setdefault("support_pivots", 0)
        angles = np.linspace(0, 2 * np.pi, directions, endpoint=False)
        self.directions = np.column_stack([np.cos(angles), np.sin(angles)])
        self.xf = np.asarray(xf, float)
        self.x0 = None if x0 is None else np.asarray(x0, float)
        seg = builder.library.system.segment
        self.C0, self.CT = self.directions @ seg.H0, self.directions @ seg.HT
        angles = np.linspace(0, 2 * np.pi, forward_directions, endpoint=False)
        self.forward_directions = np.column_stack([np.cos(angles), np.sin(angles)])
        self.F0, self.FT = self.forward_directions @ seg.H0, self.forward_directions @ seg.HT
        self.memo: dict[tuple[int, int], np.ndarray] = {}
        self.prefixes: PrefixModel | None = None
        self.unions: dict[tuple[int, bytes], np.ndarray | None] = {}
        self.forward_memo: dict[tuple[int, int], np.ndarray] = {}
        self.forward_unions: dict[tuple[int, bytes], np.ndarray | None] = {}
        self.h = new_highs()
        self.h.setOptionValue("presolve", "off")
        self._cols = np.arange(builder.n, dtype=np.int32)

    def support(self, r: int, j: int) -> np.ndarray:
        """h_{r,j} in `directions` (all -inf if B_r(j) is empty)."""
        key = (r, j)
        if key not in self.memo:
            self.memo[key] = self._hull(j, self._end_rows(r - 1, j), self.C0, "backward_lps")
        return self.memo[key]

    def forward(self, k: int, j: int) -> np.ndarray:
        """f_{k,j} in `directions` (all -inf if empty): support values of F_k(j), an outer polygon of the end
        states of k-segment prefixes from x0 whose last segment is in S_j. F_1(j) = H_T {omega in S_j :
        H_0 omega = x0} for a start polytope j; F_k(j) = H_T {omega in S_j : H_0 omega in Q_{k-1}(j)}, where
        Q_{k-1}(j) = {x : d . x <= max_i f_{k-1,i}(d)} over the predecessors i of j. As for the backward
        polygons, each F_k(j) contains the exact set (by induction on k)."""
        key = (k, j)
        if key not in self.forward_memo:
            self.forward_memo[key] = self._hull(j, self._start_rows(k, j), self.FT, "forward_lps")
        return self.forward_memo[key]

    def _hull(self, j: int, extra: tuple | None, C: np.ndarray, counter: str) -> np.ndarray:
        """Support values in C of S_j cut by the extra rows (all -inf without rows: nothing can enter)."""
        if extra is None:
            return np.full(len(C), -np.inf)
        A, b = self.builder.library.polytope(j)
        return self._supports(np.vstack([A, extra[0]]), np.concatenate([b, extra[1]]), C, counter)

    def _start_rows(self, k: int, j: int) -> tuple | None:
        """Rows (G, g), G omega <= g, on the start state H(0) omega of segment k in S_j: H(0) omega = x0 for
        k = 1 (a start polytope; else None), inside Q_{k-1}(j) for k > 1 (None if no predecessor reaches)."""
        seg = self.builder.library.system.segment
        if k == 1:
            return (np.vstack([seg.H0, -seg.H0]), np.concatenate([self.x0 + 1e-9, -self.x0 + 1e-9])) \
                if self.sg.starts[j] else None
        c = self.forward_union(k - 1, np.flatnonzero(self.sg.adj[:, j]))
        return None if c is None else (self.F0, c + 1e-9)

    def _end_rows(self, r: int, j: int) -> tuple | None:
        """Rows on the end state H(T) omega of a segment in S_j followed by r more: H(T) omega = xf for r = 0
        (a goal polytope; else None), inside P_r of the successors that can still reach a goal for r > 0."""
        seg, sg = self.builder.library.system.segment, self.sg
        if r == 0:
            return (np.vstack([seg.HT, -seg.HT]), np.concatenate([self.xf + 1e-9, -self.xf + 1e-9])) \
                if sg.goals[j] else None
        c = self.union(r, np.flatnonzero(sg.adj[j] & (sg.dist <= r - 1)))
        return None if c is None else (self.CT, c + 1e-9)

    def _supports(self, A: np.ndarray, b: np.ndarray, C: np.ndarray, counter: str) -> np.ndarray:
        """max over {A omega <= b} of c . omega for every row c of C (d . H(0) or d . H(T), d in increasing
        angle), on one reused Highs object (`_directions`: one solve, then numpy pivots from vertex to
        vertex, each value proved by its dual certificate). All -inf as soon as a solve proves the set
        empty (the set does not depend on the direction: measured on system 8's default library this
        skips 19 of every 20 support LPs); +inf, which prunes nothing, for a direction whose solve ends
        otherwise."""
        if time.perf_counter() >= self.deadline:
            raise _Timeout
        n = A.shape[1]
        pass_arrays(self.h, np.zeros(n), _DenseRows(A), np.full(len(b), -INF), b, np.full(n, -INF),
                    np.full(n, INF))
        self.h.changeObjectiveSense(highspy.ObjSense.kMaximize)
        try:
            return self._directions(A, b, C, counter)
        finally:
            self.h.setOptionValue("simplex_strategy", DUAL_SIMPLEX)  # the next model is new: its rows changed

    def _directions(self, A: np.ndarray, b: np.ndarray, C: np.ndarray, counter: str) -> np.ndarray:
        """The loop of `_supports` over the directions, on the loaded model. The first direction is one
        HiGHS solve; each later one not yet answered is reached from the last optimal vertex by simplex
        pivots in numpy (`_walk`), and a HiGHS solve only where the walk fails. Every value a vertex gives
        carries its own dual certificate (`_certified`), so it is a proved bound however it was found."""
        values = np.full(len(C), np.inf)
        todo = np.ones(len(C), dtype=bool)
        vertex = None
        solves = 0
        d = 0
        while d < len(C):
            if not todo[d]:
                d += 1
                continue
            if vertex is not None:
                vertex = self._walk(A, b, C[d], vertex)
            if vertex is None:
                status = self._solve_direction(C[d], counter, warm=solves > 0)
                solves += 1
                if status == highspy.HighsModelStatus.kInfeasible:
                    return np.full(len(C), -np.inf)
                todo[d] = False
                if status != highspy.HighsModelStatus.kOptimal:
                    continue  # +inf: this direction prunes nothing
                values[d] = self.h.getInfo().objective_function_value
                vertex = self._vertex(A, b)
                if vertex is None:
                    continue
            rest = np.flatnonzero(todo)
            bounds = self._certified(A, b, C[rest], vertex)
            answered = ~np.isnan(bounds)
            values[rest[answered]] = bounds[answered]
            todo[rest[answered]] = False
            if todo[d]:  # the walk's last vertex did not pass the certificate's checks: HiGHS for this one
                vertex = None
        return values

    def _solve_direction(self, c: np.ndarray, counter: str, warm: bool) -> "highspy.HighsModelStatus":
        """max c . omega on the loaded model by HiGHS: the primal simplex when an earlier solve left a
        basis (only the costs changed since), else the dual simplex."""
        if warm:
            self.h.setOptionValue("simplex_strategy", PRIMAL_SIMPLEX)
        self.h.changeColsCost(len(c), self._cols, c)
        return self._run_lp(counter)

    def _run_lp(self, counter: str) -> "highspy.HighsModelStatus":
        """Solve and count; a primal simplex that ends neither optimal nor infeasible (HiGHS 1.16 says
        'Unknown' on about 5 % of system 1's forward support LPs) is solved again by the dual simplex."""
        self.h.run()
        self.stats[counter] += 1
        status = self.h.getModelStatus()
        if status not in (highspy.HighsModelStatus.kOptimal, highspy.HighsModelStatus.kInfeasible) \
                and self.h.getOptionValue("simplex_strategy")[1] == PRIMAL_SIMPLEX:
            self.h.setOptionValue("simplex_strategy", DUAL_SIMPLEX)
            self.h.clearSolver()  # from a fresh basis: a warm dual re-solve also ends 'Unknown' here
            self.h.run()
            self.stats[counter] += 1
            status = self.h.getModelStatus()
        return status

    def _vertex(self, A: np.ndarray, b: np.ndarray) -> tuple | None:
        """The HiGHS optimum as a vertex (omega, N, A_N^{-1}): N are the n rows active at omega (slack <=
        1e-9 (1 + |b|); the basis's nonbasic rows when the vertex is degenerate); None without n
        independent active rows (or with a nonbasic column)."""
        n = A.shape[1]
        omega = np.asarray(self.h.getSolution().col_value)
        active = b - A @ omega <= 1e-9 * (1.0 + np.abs(b))
        if active.sum() != n:
            basis = self.h.getBasis()
            if any(s != highspy.HighsBasisStatus.kBasic for s in basis.col_status):
                return None
            active = np.fromiter((s == highspy.HighsBasisStatus.kUpper for s in basis.row_status), dtype=bool,
                                 count=len(A))
            if active.sum() != n:
                return None
        N = np.flatnonzero(active)
        try:
            return omega, N, np.linalg.inv(A[N])
        except np.linalg.LinAlgError:
            return None

    def _walk(self, A: np.ndarray, b: np.ndarray, c: np.ndarray, vertex: tuple) -> tuple | None:
        """The primal simplex for max c . omega over {A omega <= b} in numpy, from a vertex of the set:
        while some multiplier lambda_r of lambda = A_N^{-T} c is negative, leave row N_r along the edge
        delta = -A_N^{-1} e_r (c . delta = -lambda_r > 0) up to the first row it reaches (ratio test), and
        recompute the vertex from its n rows. Returns the vertex where lambda >= 0 (a dual certificate for
        c), or None after `WALK_PIVOTS` n pivots (degenerate cycling), an unbounded edge or a singular A_N:
        HiGHS then solves. One pivot costs an n x n inverse, a few products and a ratio test over the set's
        rows, about 25 microseconds against about 70 for a warm HiGHS run of one iteration (measured)."""
        omega, N, inverse = vertex
        for _ in range(WALK_PIVOTS * len(N)):
            duals = inverse.T @ c
            r = int(np.argmin(duals))
            if duals[r] >= -1e-12:
                return omega, N, inverse
            delta = -inverse[:, r]
            rate = A @ delta
            rate[N] = 0.0
            reach = np.flatnonzero(rate > 1e-12)
            if len(reach) == 0:
                return None
            steps = np.maximum(b[reach] - A[reach] @ omega, 0.0) / rate[reach]
            N = N.copy()
            N[r] = reach[np.argmin(steps)]
            try:
                inverse = np.linalg.inv(A[N])
            except np.linalg.LinAlgError:
                return None
            omega = inverse @ b[N]
            self.stats["support_pivots"] += 1
        return None

    def _certified(self, A: np.ndarray, b: np.ndarray, C: np.ndarray, vertex: tuple) -> np.ndarray:
        """For each objective c (row of C) the vertex (omega, N, A_N^{-1}) is optimal for, the proved bound
        lambda . b_N >= max c . omega over {A omega <= b}; nan for the others. lambda = A_N^{-T} c >= 0 makes
        it a dual certificate (c . omega = lambda . A_N omega <= lambda . b_N on the set), accepted when
        A_N^T lambda = c to 1e-12 and the bound equals c . omega at the vertex to 1e-9 (relative): an
        ill-conditioned A_N gives a large lambda whose bound is sound but loose by lambda times the active
        rows' slack."""
        out = np.full(len(C), np.nan)
        if len(C) == 0:
            return out
        omega, N, inverse = vertex
        duals = inverse.T @ C.T
        bound, at_vertex = duals.T @ b[N], C @ omega
        residual = np.abs(A[N].T @ duals - C.T).max(axis=0)
        # a certificate whose bound is not the vertex's value (an ill-conditioned A_N: a large lambda times the
        # active rows' slack) is sound but loose: that direction takes its own LP
        here = np.all(duals >= -1e-12, axis=0) & (residual <= 1e-12 * (1.0 + np.abs(C).max(axis=1))) \
            & (np.abs(bound - at_vertex) <= 1e-9 * (1.0 + np.abs(at_vertex)))
        out[here] = bound[here]
        return out

    def union(self, r: int, polytopes: np.ndarray) -> np.ndarray | None:
        """max_i h_{r,i} over the polytopes (the outer polygon of their union), None if all are empty; kept
        per (r, polytope set), which depends on the node's last polytope and r only."""
        return self._union(self.unions, self.support, r, polytopes)

    def forward_union(self, k: int, polytopes: np.ndarray) -> np.ndarray | None:
        """max_i f_{k,i} over the polytopes, None if all are empty (kept per (k, polytope set))."""
        return self._union(self.forward_unions, self.forward, k, polytopes)

    @staticmethod
    def _union(memo: dict, hull, r: int, polytopes: np.ndarray) -> np.ndarray | None:
        key = (r, np.asarray(polytopes, dtype=np.int64).tobytes())
        if key not in memo:
            c = np.max([hull(r, int(i)) for i in polytopes], axis=0) if len(polytopes) else None
            memo[key] = None if c is None or np.all(c == -np.inf) else c
        return memo[key]

    def meet(self, l: int, k: int, forward: int, backward: int, candidates: np.ndarray) -> np.ndarray | None:
        """Mask of the polytopes segment k (1-based) of an l-segment plan may use, from the polygons known
        for it: the forward ones when k - 1 <= forward, the backward ones when l - k <= backward (None if
        neither). With both, the j whose LP {omega in S_j : start rows of segment k, end rows with l - k
        segments after it} is feasible (one LP each); with one, the j whose polygon F_k(j) or B_{l-k+1}(j) is
        not empty (no LP where it is already known). Only the candidate polytopes are tested (the others are
        out of the mask). Every plan of l segments uses a polytope of the mask at segment k (its omega_k
        satisfies the rows, since the polygons are outer), so an empty mask proves that no plan of l
        segments exists."""
        has_start, has_end = k - 1 <= forward, l - k <= backward
        if not (has_start or has_end):
            return None
        mask = np.zeros(self.builder.library.m, dtype=bool)
        if not has_end and k <= forward:
            for j in np.flatnonzero(candidates):
                mask[j] = np.any(self.forward(k, int(j)) > -np.inf)
            return mask
        if not has_start and l - k + 1 <= backward:
            for j in np.flatnonzero(candidates):
                mask[j] = np.any(self.support(l - k + 1, int(j)) > -np.inf)
            return mask
        for j in map(int, np.flatnonzero(candidates)):
            rows = [self._start_rows(k, j) if has_start else (), self._end_rows(l - k, j) if has_end else ()]
            if any(r is None for r in rows):
                continue
            rows = [r for r in rows if len(r)]
            A, b = self.builder.library.polytope(j)
            mask[j] = self._feasible(np.vstack([A] + [r[0] for r in rows]), np.concatenate([b] + [r[1] for r in rows]))
        return mask

    def deepen_cost(self, depth: int) -> int:
        """Support LPs that F_{depth+1} may take: one per forward direction for each polytope with a
        predecessor in a non-empty F_depth (fewer where a set is empty: its first LP says so)."""
        m = self.builder.library.m
        reached = np.array([np.any(self.forward(depth, i) > -np.inf) for i in range(m)])
        return int(self.sg.adj[reached].any(axis=0).sum()) * len(self.FT)

    def _feasible(self, A: np.ndarray, b: np.ndarray) -> bool:
        """Whether {A omega <= b} is not proved empty (one LP, counted as a meet LP)."""
        if time.perf_counter() >= self.deadline:
            raise _Timeout
        n = A.shape[1]
        pass_arrays(self.h, np.zeros(n), _DenseRows(A), np.full(len(b), -INF), b, np.full(n, -INF),
                    np.full(n, INF))
        self.h.run()
        self.stats["meet_lps"] += 1
        return self.h.getModelStatus() != highspy.HighsModelStatus.kInfeasible

    def filter_children(self, prefix: list[int], children: np.ndarray, r: int, prefixes: PrefixModel,
                        count: int, known: tuple | None = None) -> np.ndarray:
        """The children j whose B_r(j) the prefix's end-state set E may meet (the others cannot start a
        completion of r segments). E's support values are taken in `count` of the (even number of) backward
        directions, evenly spread (`PrefixModel.end_supports`, one LP each), and j goes when some direction
        d separates them: h_E(d) + h_{r,j}(-d) < 0, since a state x in both has d . x <= h_E(d) and
        -d . x <= h_{r,j}(-d). Both are outer (E's values are LP optima, B_r's outer polygons), so the test is
        sound. Measured on the default libraries (swing-up): after the union test of `may_complete` passes,
        this test removes 1012 of 1020 children on system 1 with 16 directions (1019 with 64, as many as
        one LP per child against its own B_2(j)). `known` = (C, values): E's support values already taken
        for the objective rows C (the `dominance` rule's), used when C is exactly the rows needed here."""
        D = len(self.directions)
        picked = np.unique(np.arange(min(count, D)) * D // min(count, D))
        if known is not None and np.array_equal(known[0], self.CT[picked]):
            h_end = known[1]
        else:
            h_end = prefixes.end_supports(prefix, self.CT[picked])
            self.stats["child_lps"] += len(picked)
        opposite = (picked + D // 2) % D
        keep = [not np.any(h_end + self.support(r, int(j))[opposite] < -1e-7) for j in children]
        return children[np.asarray(keep, dtype=bool)]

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


class Dominance:
    """The `dominance` rule: a prefix whose end-state set lies inside the end-state set of a prefix already
    proved to have no completion by the same number r of further segments has none either.

    Completions depend on the end state alone. If pi' . c were a plan (c: r segments from the state x that
    pi' ends at) and x lay in E(pi), the end-state set of a dead prefix pi of k segments, then pi . c would
    be a plan of k + r segments: c starts at x, which pi can end at; the mode-graph edge pi_k -> c_1 exists
    since x is in X_f(S_pi_k) and in X_0(S_c_1); the distance rule and the meet's masks hold for every plan
    of k + r segments. So E(pi') inside E(pi) proves pi' dead, in any horizon of the solve (the same xf).
    A prefix is dead here when its subtree is exhausted with every leaf proved infeasible.

    Containment is proved without an LP per pair. E(pi) contains I, the hull of the maximisers p_d of
    d . x over E(pi) in `count` evenly spread unit directions d (LP optima: points of E(pi)), kept as its
    facets a . x <= b. E(pi') lies in {x : d . x <= h_d} for its support values h_d in the same directions.
    A facet normal a between neighbouring directions d_i, d_i+1 is alpha d_i + beta d_i+1 with alpha,
    beta >= 0, so max over E(pi') of a . x <= alpha h_i + beta h_i+1 (weak duality); E(pi') is inside I
    when that is at most b - MARGIN (1 + |b|) on every facet of I. Both sides come from LP optima, feasible
    to HiGHS's primal tolerance (1e-7 on the rows); MARGIN = 1e-6 covers it. The facets of every dead
    prefix with r segments left sit in one array, so a node's test is a few vectorised products."""

    MARGIN = 1e-6

    def __init__(self, HT: np.ndarray, count: int):
        self.step = 2 * np.pi / count
        angles = np.linspace(0, 2 * np.pi, count, endpoint=False)  # as BackwardHull's: its values are shared
        self.directions = np.column_stack([np.cos(angles), np.sin(angles)])
        self.C = self.directions @ HT
        self.facets: dict[int, tuple] = {}  # r -> (rows used, [i, alpha, beta, b, owner] arrays, owners)
        self.owners: dict[int, list] = {}  # r -> the dead prefixes whose hulls are kept, by owner index

    def supports(self, prefix: list[int], prefixes: PrefixModel) -> tuple[np.ndarray, np.ndarray]:
        """The prefix's end-state support values and maximisers in the directions (one LP each)."""
        return prefixes.end_supports(prefix, self.C, points=True)

    def dominated(self, r: int, h: np.ndarray):
        """The first kept dead prefix with r segments left whose inner hull is proved to hold
        {x : d . x <= h_d}, or None."""
        if r not in self.facets or not np.all(np.isfinite(h)):
            return None
        used, (i, alpha, beta, b, owner), owners = self.facets[r]
        i, alpha, beta, b, owner = i[:used], alpha[:used], beta[:used], b[:used], owner[:used]
        outside = alpha * h[i] + beta * h[(i + 1) % len(h)] > b - self.MARGIN * (1.0 + np.abs(b))
        inside = np.flatnonzero(np.bincount(owner[outside], minlength=owners) == 0)
        return self.owners[r][inside[0]] if len(inside) else None

    def add(self, r: int, points: np.ndarray, prefix=()) -> bool:
        """Keep a dead prefix's inner hull I (from its maximisers) for prefixes with r segments left; False
        when the points span no area (a degenerate hull: nothing is kept)."""
        if not np.all(np.isfinite(points)):
            return False
        try:
            hull = ConvexHull(points)
        except QhullError:
            return False
        a, b = hull.equations[:, :2], -hull.equations[:, 2]
        phi = np.mod(np.arctan2(a[:, 1], a[:, 0]), 2 * np.pi)
        i = np.floor(phi / self.step).astype(np.int64) % len(self.directions)
        d0, d1 = self.directions[i], self.directions[(i + 1) % len(self.directions)]
        det = np.sin(self.step)  # d0 x d1
        alpha = (a[:, 0] * d1[:, 1] - a[:, 1] * d1[:, 0]) / det
        beta = (d0[:, 0] * a[:, 1] - d0[:, 1] * a[:, 0]) / det
        used, arrays, owners = self.facets.get(r, (0, [np.zeros(0, dtype=np.int64)] + [np.zeros(0)] * 3
                                                    + [np.zeros(0, dtype=np.int64)], 0))
        new = (i, alpha, beta, b, np.full(len(b), owners, dtype=np.int64))
        if used + len(b) > len(arrays[0]):  # grow by doubling: a node's test reads a prefix of each array
            size = max(2 * len(arrays[0]), used + len(b), 256)
            arrays = [np.concatenate([x[:used], np.zeros(size - used, dtype=x.dtype)]) for x in arrays]
        for x, y in zip(arrays, new):
            x[used:used + len(b)] = y
        self.facets[r] = (used + len(b), arrays, owners + 1)
        self.owners.setdefault(r, []).append(tuple(prefix))
        return True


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
        Option("forward", "int", 6, "meet in the middle before each horizon's tree: outer polygons of the states "
                                    "reached from x0 in up to this many segments, met per polytope with the "
                                    "backward ones; a polytope that fails at a segment is removed there, a "
                                    "horizon with none left is proved infeasible without a tree. The meet "
                                    "starts once a tree solves more LPs than the library has polytopes, and "
                                    "the polygons are deepened by one segment when a tree has solved a "
                                    "quarter as many LPs as the deeper layer may cost (0: off; needs graph)",
               minimum=0),
        Option("directions", "int", 64, "backward: support directions of each outer polygon", minimum=3),
        Option("child_directions", "int", 16, "backward >= 2: a prefix that passes its test with r >= 2 segments "
                                              "left keeps only the children j whose B_r(j) its end-state set may "
                                              "meet, separated in this many of the directions (its support "
                                              "values, one LP each; 0 or an odd directions count: off)",
               minimum=0),
        Option("filter_beyond", "bool", True, "with dominance and child_directions: filter the children of a "
                                              "prefix backward + 1 segments short too, against their B_r, on "
                                              "the end-state values the dominance rule took (no LP more)"),
        Option("forward_directions", "int", 32, "forward: support directions of each outer polygon", minimum=3),
        Option("dominance", "int", 16, "once the meet has started, prune a prefix (r >= 2 segments left) whose "
                                       "end-state set lies inside that of a prefix proved dead with r left: "
                                       "support values and maximisers in this many directions, one LP each "
                                       "(0: off)", minimum=0),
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
        if opts["dominance"] in (1, 2):
            raise InputError(f"bnb option dominance={opts['dominance']}: a polygon needs at least 3 directions "
                             "(0 turns the rule off)")
        if opts["forward"] > 0 and not opts["graph"]:
            raise InputError("bnb option forward > 0 needs graph=true (forward sets follow the mode graph's "
                             "edges from its start polytopes): set forward=0 too")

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
                 "pruned_backward": 0, "forward_lps": 0, "meet_lps": 0, "meet_removed": 0, "horizons_by_meet": 0,
                 "deepened": 0, "pruned_dead": 0, "leaf_unproved": 0, "child_lps": 0,
                 "pruned_children": 0, "support_pivots": 0, "dominance_lps": 0, "pruned_dominance": 0,
                 "dead_kept": 0}
        deadline = time.perf_counter() + problem.time_limit
        clock = Stopwatch()
        hulls = BackwardHull(builder, sg, problem.xf, stats, opts["directions"], problem.x0, deadline,
                             opts["forward_directions"]) if opts["backward"] > 0 or opts["forward"] > 0 else None
        depth = 0  # forward polygons in use (0: none met yet), deepened on demand and shared by the horizons
        # dead prefixes' end-state hulls, per segments left: valid in every horizon of this solve (same xf)
        dominance = Dominance(builder.HT, opts["dominance"]) if opts["dominance"] >= 3 else None
        backward = hulls if opts["backward"] > 0 else None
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
            dead: set[tuple[int, ...]] = set()  # this horizon's prefixes proved without completion
            relax = None
            if opts["relax"]:
                bc = Stopwatch()
                relax = HullRelaxation(builder, l, problem.x0, problem.xf)
                t_build += bc.ms
            try:
                while True:
                    if depth == 0:  # no meet yet: a small tree may finish before the polygons would pay
                        alive, budget = {}, (lib.m if opts["forward"] > 0 else None)
                    else:  # deep enough for one segment where forward and backward polygons meet
                        depth = max(depth, min(opts["forward"], l - opts["backward"] - 1))
                        alive = self._meet(l, depth, hulls, opts, stats)
                        if alive is None:
                            break
                        # buy the next forward layer once the tree has spent a quarter of its price in LPs
                        budget = hulls.deepen_cost(depth) // 4 if depth < min(opts["forward"], l - 1) else None
                    try:
                        solution = self._search(l, sg, opts, relax, problem, deadline, stats, prefix_ok, backward,
                                                prefixes, alive, budget, dead, dominance if depth else None)
                        break
                    except _Budget:  # a large tree: deepen the forward polygons, then search again
                        depth += 1
                        stats["deepened"] += 1
                if alive is None:
                    per_horizon.append({"l": l, "status": "infeasible", "t_solve_ms": hc.ms,
                                        "nodes": stats["nodes"] - nodes_before, "proof": "meet",
                                        "forward_depth": depth})
                    continue
            except _Timeout:
                per_horizon.append({"l": l, "status": "timeout", "t_solve_ms": hc.ms,
                                    "nodes": stats["nodes"] - nodes_before})
                status = "timeout"
                message = f"time limit {problem.time_limit:g} s reached in horizon l = {l}" + \
                          (f"; infeasible proved for {horizons_words(first, l - 1)}" if l > first else "")
                break
            per_horizon.append({"l": l, "status": "feasible" if solution else "infeasible", "t_solve_ms": hc.ms,
                                "nodes": stats["nodes"] - nodes_before, "proof": "tree", "forward_depth": depth})
            if solution is not None:
                status = "solved"
                break
        else:
            message = (f"every horizon of {horizons_words(first, opts['max_horizon'])} proved infeasible on this "
                       "library (its tree exhausted, or a segment left without polytopes by the meet)")
        if stats["leaf_unproved"]:
            message = "; ".join(filter(None, [message, f"{stats['leaf_unproved']} leaf LPs ended neither optimal nor "
                                              "infeasible: the horizons called infeasible are not proved"]))
        t_solve = clock.ms
        lps = stats["relaxation_lps"] + stats["prefix_lps"] + stats["leaf_lps"] + stats["backward_lps"] \
            + stats["backward_node_lps"] + stats["forward_lps"] + stats["meet_lps"] + stats["child_lps"] \
            + stats["dominance_lps"]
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
    def _meet(l: int, depth: int, hulls: BackwardHull, opts: dict, stats: dict) -> dict[int, np.ndarray] | None:
        """The `forward` rule for horizon l with forward polygons `depth` segments deep: {segment index
        (0-based): mask of the polytopes it may use} for every segment k that some polygon bounds
        (`BackwardHull.meet`), first the segments where forward and backward polygons meet (most likely to be
        empty), then the others; None as soon as one mask is empty (no plan of l segments exists)."""
        both = range(max(1, l - opts["backward"]), min(depth + 1, l) + 1)
        sg = hulls.sg
        alive = {}
        for k in [*reversed(both), *(k for k in range(1, l + 1) if k not in both)]:
            # a polytope at segment k follows one that may be at segment k - 1 (no LP)
            candidates = sg.starts if k == 1 else \
                sg.adj[alive[k - 2]].any(axis=0) if k - 2 in alive else np.ones(len(sg.starts), dtype=bool)
            mask = hulls.meet(l, k, depth, opts["backward"], candidates & (sg.dist <= l - k))
            if mask is None:
                continue
            stats["meet_removed"] += int(len(mask) - mask.sum())
            if not mask.any():
                stats["horizons_by_meet"] += 1
                return None
            alive[k - 1] = mask
        return alive

    @staticmethod
    def _next(l: int, prefix: list[int], sg: "SearchGraph", opts: dict,
              alive: dict[int, np.ndarray] | None = None) -> np.ndarray:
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
        if alive and k in alive:
            mask &= alive[k]
        return mask

    @staticmethod
    def _allowed(l: int, prefix: list[int], sg: "SearchGraph", opts: dict,
                 alive: dict[int, np.ndarray] | None = None) -> np.ndarray:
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
            if alive and s in alive:
                mask &= alive[s]
            allowed[s] = mask
            frontier = adj[mask].any(axis=0) if opts["graph"] else np.ones(m, dtype=bool)
        return allowed

    def _search(self, l: int, sg: "SearchGraph", opts: dict, relax, problem: Problem, deadline: float,
                stats: dict, prefix_ok: dict, backward: "BackwardHull | None", prefixes: PrefixModel,
                alive: dict[int, np.ndarray] | None = None, budget: int | None = None,
                dead: set | None = None, dominance: Dominance | None = None):
        """Depth-first over prefixes of length <= l, segment k restricted to alive[k] where the `forward` rule
        gave one; the first feasible leaf's (sequence, omegas), or None. _Budget once the search has solved
        `budget` LPs. `dead` keeps the prefixes of this horizon proved to have no completion of l segments:
        every restriction the proof used (graph, distance, the masks, each a superset of what a plan of l
        segments uses) is necessary, so the proof holds whatever masks a restart after deepening has. With
        `dominance`, a node with r >= 2 segments left that passes its tests leaves a marker under its
        children; the marker is popped once its subtree is exhausted, and the prefix is then dead (kept
        unless a leaf below it ended unproved)."""
        x0, xf, dist = problem.x0, problem.xf, sg.dist
        stack: list[list[int]] = [[]]
        dead = set() if dead is None else dead
        def tree_lps() -> int:
            return stats["prefix_lps"] + stats["leaf_lps"] + stats["backward_node_lps"] + stats["child_lps"] \
                + stats["dominance_lps"]

        lps_before = tree_lps()
        while stack:
            if time.perf_counter() >= deadline:
                raise _Timeout
            if budget is not None and tree_lps() - lps_before >= budget:
                raise _Budget
            prefix = stack.pop()
            if isinstance(prefix, tuple):  # a marker: the subtree of prefix[0] is exhausted
                key, points, unproved = prefix
                dead.add(key)
                if stats["leaf_unproved"] == unproved and dominance.add(l - len(key), points, key):
                    stats["dead_kept"] += 1
                continue
            stats["nodes"] += 1
            if tuple(prefix) in dead:
                stats["pruned_dead"] += 1
                continue
            k = len(prefix)
            if k == l:
                stats["leaf_lps"] += 1
                W = prefixes.plan(prefix, xf)
                if W is not None:
                    return prefix, W
                if prefixes.status == highspy.HighsModelStatus.kInfeasible:
                    dead.add(tuple(prefix))
                else:  # neither a plan nor a proof: the horizon's infeasibility is then not proved
                    stats["leaf_unproved"] += 1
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
            allowed = self._allowed(l, prefix, sg, opts, alive) if relax is not None else None
            children = np.flatnonzero(allowed[k] if allowed is not None else self._next(l, prefix, sg, opts, alive))
            if len(children) == 0:
                continue
            if near_end and k > 0 and not backward.may_complete(prefix, children, l - k, x0, prefixes):
                stats["pruned_backward"] += 1
                dead.add(tuple(prefix))
                continue
            known = marker = None
            if dominance is not None and k > 0 and l - k >= 2:
                h_end, points = dominance.supports(prefix, prefixes)
                stats["dominance_lps"] += len(h_end)
                if dominance.dominated(l - k, h_end) is not None:
                    stats["pruned_dominance"] += 1
                    dead.add(tuple(prefix))
                    continue
                known, marker = (dominance.C, h_end), (tuple(prefix), points, stats["leaf_unproved"])
            # one segment beyond the backward rule the dominance rule's values filter the children for free
            beyond = known is not None and opts["filter_beyond"] and l - k == opts["backward"] + 1
            if (near_end or beyond) and k > 0 and l - k >= 2 and opts["child_directions"] and opts["directions"] % 2 == 0:
                # the prefix may end in the hull of its children's B_r but miss each of them
                kept = backward.filter_children(prefix, children, l - k, prefixes, opts["child_directions"], known)
                stats["pruned_children"] += len(children) - len(kept)
                children = kept
                if len(children) == 0:
                    dead.add(tuple(prefix))
                    if marker is not None and dominance.add(l - k, marker[1], marker[0]):
                        stats["dead_kept"] += 1
                    continue
            if relax is not None:
                stats["relaxation_lps"] += 1
                z = relax.solve(allowed, prefix, deadline - time.perf_counter())
                if z is None:
                    stats["pruned_relaxation"] += 1
                    continue
                # depth-first: push the most promising child last so it is popped first
                children = children[np.argsort(z[k, children], kind="stable")]
            elif k > 0:  # the largest overlap X_f(S_pi_k) & X_0(S_j) popped first
                children = children[np.argsort(sg.overlap[prefix[-1], children], kind="stable")]
            else:
                children = children[::-1]
            if marker is not None:
                stack.append(marker)
            for j in children:
                stack.append(prefix + [int(j)])
        return None
