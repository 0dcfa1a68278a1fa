"""The field's peers: graphs of convex sets (GCS, Marcucci et al.) on the same library and queries.

The model of a horizon L is the layered graph of convex sets of the minimal-horizon question:

- a vertex (s, i) for each layer s = 1..L and polytope i that lies on a start-to-goal walk of
  at most L segments of the mode graph (i reached in exactly s - 1 steps from a polytope with
  x0 in X_0(S_i), and within L - s steps of one with xf in X_f(S_i)); its convex set is S_i,
  over omega (n numbers). The pruning is graph reachability only, on the mode graph every
  method reads;
- a source point {x0} and a target point {xf};
- edges source -> (1, i) with H(0) omega = x0; (s, i) -> (s + 1, j) for mode-graph edges
  i -> j with continuity H(T) omega_u = H(0) omega_v (paper eq. (7)); (s, i) -> target for
  goal polytopes with H(T) omega = xf;
- every polytope vertex costs 1, so a path costs its number of segments, and the shortest
  path is a plan of the fewest segments among plans of at most L.

Each method sweeps L = 1, 2, ... up to max_horizon, as the MILPs do:

- gcs-drake (track "first plan"): Drake's GraphOfConvexSets; the convex relaxation solved by
  Clarabel, then Drake's rounding (up to `paths` paths sampled from the relaxed flows, each
  path's convex restriction solved, the cheapest kept). A relaxation reported infeasible proves
  that no plan of at most L segments exists; a feasible relaxation's cost, rounded up, is a
  lower bound on the segments of any plan of at most L (settings.search_stats.lower_bound).
  Rounding proves nothing: when no sampled path is feasible the sweep goes on to L + 1.
- gcs-gcsopt (track "first plan"): gcsopt's GraphOfConvexSets, its relaxation through cvxpy
  and Clarabel, its randomised depth-first rounding (numpy's global generator, seeded here and
  restored after), same sweep and bound.
- gcs-gcsopt-milp (track "minimal horizon"): gcsopt's exact MILP (binary flows) through cvxpy
  and HiGHS; the first L whose MILP is solved to optimality gives the proved minimal horizon.

t_build is the graph's construction (for gcsopt also its conversion to a conic program, its
"compile"); t_solve the peers' solve calls (for Drake relaxation, sampling and restrictions;
for gcsopt the cvxpy problem assembly and the solver), summed over the horizons tried; the
time limit is a budget for t_solve, passed to the solver as its own time limit (a solve stopped
by it is a timeout; gcsopt's rounding restrictions share what the relaxation left, as Drake's
rounding stops sampling paths when it is spent).
Install the peers with `pip install 'paamp-bench[peers]'`; without them the methods are
listed but every run is an error record that says what is missing.
"""

from __future__ import annotations

import logging
import math
import time
from abc import abstractmethod
from dataclasses import dataclass

import numpy as np

from paamp_bench.lp import quiet_stdout

from .base import FIRST_PLAN, MINIMAL_HORIZON, Formulation, Option, Problem, Stopwatch, register

MAX_LAYERS = Option("max_horizon", "int", 12, "largest horizon L swept (layers of the graph)", minimum=1)
PATHS = Option("paths", "int", 10, "rounding: paths sampled from the relaxed flows per horizon", minimum=1)
SEED = Option("seed", "int", 0, "rounding: seed of the path sampler", minimum=0)
USER_LIMIT = "the solver stopped at its time limit (cvxpy status user_limit)"
PEERS_HINT = "install the peers: pip install 'paamp-bench[peers]'"


@dataclass
class Layers:
    """The vertices kept at each layer (bool (L, m)), the mode graph's successor matrix and the goal mask."""

    kept: np.ndarray
    adj: np.ndarray
    goals: np.ndarray

    @classmethod
    def of(cls, problem: Problem, L: int) -> "Layers":
        g = problem.graph
        m = problem.library.m
        adj = np.zeros((m, m), dtype=bool)
        if len(g.edges):
            adj[g.edges[:, 0], g.edges[:, 1]] = True
        starts = np.zeros(m, dtype=bool)
        starts[g.starts(problem.x0)] = True
        goals = np.zeros(m, dtype=bool)
        goals[g.goals(problem.xf)] = True
        return cls.build(adj, starts, goals, L)

    @classmethod
    def build(cls, adj: np.ndarray, starts: np.ndarray, goals: np.ndarray, L: int) -> "Layers":
        """Keep (s, i) iff some walk start -> ... -> i of s steps (s = 0-based layer) continues to a goal
        polytope within L - 1 - s further steps: exactly the vertices of start-to-goal walks of <= L segments."""
        m = len(starts)
        to_goal = np.full(m, L + 1)  # fewest further segments to a goal polytope (L + 1: none within L)
        to_goal[goals] = 0
        frontier = goals.copy()
        for step in range(1, L):
            frontier = adj[:, frontier].any(axis=1) & (to_goal > step)
            to_goal[frontier] = step
        kept = np.zeros((L, m), dtype=bool)
        reach = starts.copy()
        for s in range(L):
            kept[s] = reach & (to_goal <= L - 1 - s)
            reach = adj[kept[s]].any(axis=0)  # entered from a kept vertex only
        return cls(kept, adj, goals)

    def inner_edges(self, s: int) -> list[tuple[int, int]]:
        """Mode-graph edges (i, j) from kept (s, i) to kept (s + 1, j)."""
        sub = self.adj & self.kept[s][:, None] & self.kept[s + 1][None, :]
        return [(int(i), int(j)) for i, j in zip(*np.nonzero(sub))]

    @property
    def empty(self) -> bool:
        return not (self.kept & self.goals[None, :]).any()

    def size(self) -> dict:
        inner = sum(len(self.inner_edges(s)) for s in range(len(self.kept) - 1))
        vertices = int(self.kept.sum())
        ends = int(self.kept[0].sum()) + int((self.kept & self.goals).sum())
        return {"vertices": vertices + 2, "edges": inner + ends}


@dataclass
class HorizonAnswer:
    """One horizon's outcome: status in {solved, infeasible, unrounded, timeout, error}; the plan (polytope
    sequence and omegas) when solved; the relaxation's lower bound on l where one was solved."""

    status: str
    t_solve_ms: float
    t_build_ms: float
    sequence: list[int] | None = None
    omegas: np.ndarray | None = None
    lower_bound: int | None = None
    solver_ms: float | None = None
    message: str = ""


class GcsSweep(Formulation):
    """Horizon sweep over a layered graph of convex sets; subclasses build and solve one horizon."""

    options = (MAX_LAYERS, PATHS, SEED)
    relaxation = True  # False: the exact MILP (binary flows)

    @abstractmethod
    def solve_layers(self, problem: Problem, layers: Layers, opts: dict, remaining: float) -> HorizonAnswer:
        """Build and solve the graph of one horizon within `remaining` seconds of solver time."""

    def solve(self, problem: Problem):
        opts = self.resolve_options(problem.options)
        settings = dict(opts, time_limit=problem.time_limit, relaxation=self.relaxation)
        builder = self.compiled(problem.library)  # H(0), H(T): the same segment model as every method
        self._H0, self._HT = builder.H0, builder.HT
        per_horizon, total_solve, total_build = [], 0.0, 0.0
        status, message, answer, bound, size = "not_found", "", None, 1, {}
        for L in range(1, opts["max_horizon"] + 1):
            remaining = problem.time_limit - total_solve / 1e3
            if remaining <= 0:
                status, message = "timeout", f"solve-time budget {problem.time_limit:g} s spent before L = {L}"
                break
            clock = Stopwatch()
            layers = Layers.of(problem, L)
            size = layers.size()
            if layers.empty:
                out = HorizonAnswer("infeasible", 0.0, clock.ms, message="no start-to-goal walk of <= L segments")
            else:
                out = self.solve_layers(problem, layers, opts, remaining)
                out.t_build_ms = clock.ms - out.t_solve_ms  # the graph's reachability counts as build
            total_solve += out.t_solve_ms
            total_build += out.t_build_ms
            if out.status == "infeasible":
                bound = L + 1
            elif out.lower_bound is not None:
                bound = max(bound, out.lower_bound)
            per_horizon.append({"l": L, "status": out.status, "t_solve_ms": out.t_solve_ms,
                                "t_build_ms": out.t_build_ms, "solver_ms": out.solver_ms,
                                "lower_bound": out.lower_bound, **size})
            if out.status == "solved":
                answer = out
                break
            if out.status in ("timeout", "error"):
                detail = f" ({out.message})" if out.message else ""
                status, message = out.status, f"horizon L = {L}: {out.status}{detail}"
                break
        else:
            proved = bound > opts["max_horizon"]
            status = "infeasible" if proved else "not_found"
            message = (f"proved: no plan of at most {opts['max_horizon']} segments (every relaxation infeasible)"
                       if proved else f"no rounded path up to L = {opts['max_horizon']} (not a proof); "
                                      f"lower bound l >= {bound}")
        res = self.base_result(problem, status if answer is None else "solved", settings, t_solve_ms=total_solve,
                               t_build_ms=total_build, message=message, per_horizon=per_horizon, model_size=size)
        res.settings["search_stats"] = {"lower_bound": int(bound), "horizons": len(per_horizon)}
        if answer is not None:
            res.sequence, res.omegas = answer.sequence, np.asarray(answer.omegas).tolist()
            res.l = len(answer.sequence)
            res.lT = res.l * float(problem.library.system.T)
            res.objective = float(res.l)
            res.message = self.solved_message(res.l, bound)
        return res

    def solved_message(self, l: int, bound: int) -> str:
        if not self.relaxation:
            return "fewest segments, proved by the MILP at a zero gap (shorter horizons infeasible)"
        proved = "; minimal, since the bound meets it" if bound >= l else ""
        return f"rounded path of l = {l} segments; the relaxations prove l >= {bound}{proved}"


@register
class DrakeGcs(GcsSweep):
    name = "gcs-drake"
    track = FIRST_PLAN
    solver = "drake-clarabel"
    description = "Drake GraphOfConvexSets: convex relaxation (Clarabel) + rounding on the layered graph (peer)"

    def solver_version(self) -> str:
        try:
            from importlib.metadata import version

            return f"drake {version('drake')}"
        except Exception:
            return "not installed"

    def solve_layers(self, problem: Problem, layers: Layers, opts: dict, remaining: float) -> HorizonAnswer:
        try:
            from pydrake.geometry.optimization import (GraphOfConvexSets, GraphOfConvexSetsOptions, HPolyhedron,
                                                       Point)
            from pydrake.solvers import (Binding, ClarabelSolver, Constraint, Cost, LinearCost,
                                         LinearEqualityConstraint, SolutionResult, SolverOptions)
        except ImportError as exc:
            raise RuntimeError(f"Drake is not installed ({exc}): {PEERS_HINT}") from exc
        logging.getLogger("drake").setLevel(logging.WARNING)  # Drake logs every solve at info level
        build = Stopwatch()
        H0, HT, n = self._H0, self._HT, problem.library.n
        gcs = GraphOfConvexSets()
        source, target = gcs.AddVertex(Point(problem.x0), "source"), gcs.AddVertex(Point(problem.xf), "target")
        joins = {"start": LinearEqualityConstraint(np.hstack([-np.eye(2), H0]), np.zeros(2)),
                 "link": LinearEqualityConstraint(np.hstack([HT, -H0]), np.zeros(2)),
                 "goal": LinearEqualityConstraint(np.hstack([HT, -np.eye(2)]), np.zeros(2))}
        unit = LinearCost(np.zeros(n), 1.0)
        sets = {}
        vertex = {}
        for s, i in zip(*np.nonzero(layers.kept)):
            if i not in sets:
                sets[i] = HPolyhedron(*problem.library.polytope(int(i)))
            vertex[s, i] = gcs.AddVertex(sets[i], f"{s}:{i}")

        def join(u, v, kind: str, cost: bool) -> None:
            e = gcs.AddEdge(u, v)
            e.AddConstraint(Binding[Constraint](joins[kind], np.concatenate([e.xu(), e.xv()])))
            if cost:
                e.AddCost(Binding[Cost](unit, e.xv()))

        for i in np.flatnonzero(layers.kept[0]):
            join(source, vertex[0, i], "start", True)
        for s in range(len(layers.kept) - 1):
            for i, j in layers.inner_edges(s):
                join(vertex[s, i], vertex[s + 1, j], "link", True)
        for s, i in zip(*np.nonzero(layers.kept & layers.goals[None, :])):
            join(vertex[s, i], target, "goal", False)
        options = GraphOfConvexSetsOptions()
        options.convex_relaxation = True
        options.max_rounded_paths = 0
        options.solver = ClarabelSolver()
        options.restriction_solver = ClarabelSolver()
        limit = SolverOptions()
        limit.SetOption(ClarabelSolver().solver_id(), "time_limit", float(remaining))
        limit.SetOption(ClarabelSolver().solver_id(), "max_threads", 1)  # every method runs single-threaded
        options.solver_options = limit
        options.restriction_solver_options = limit
        options.rounding_seed = int(opts["seed"])
        options.max_rounded_paths = int(opts["paths"])
        options.max_rounding_trials = 10 * int(opts["paths"])
        t_build = build.ms
        clock = Stopwatch()
        options.max_rounded_paths = 0
        relaxed = gcs.SolveShortestPath(source, target, options)
        relax_ms = clock.ms
        outcome = relaxed.get_solution_result()
        if outcome in (SolutionResult.kInfeasibleConstraints, SolutionResult.kInfeasibleOrUnbounded):
            return HorizonAnswer("infeasible", clock.ms, t_build, solver_ms=relax_ms)
        if not relaxed.is_success():
            late = relax_ms >= 0.95 * remaining * 1e3
            return HorizonAnswer("timeout" if late else "error", clock.ms, t_build, solver_ms=relax_ms,
                                 message=f"relaxation: {outcome}")
        bound = math.ceil(relaxed.get_optimal_cost() - 1e-6)
        options.max_rounded_paths = int(opts["paths"])
        best = None
        for path in gcs.SamplePaths(source, target, relaxed, options):
            if clock.ms >= remaining * 1e3:
                break
            restricted = gcs.SolveConvexRestriction(path, options)
            if restricted.is_success() and (best is None or restricted.get_optimal_cost() < best[0] - 1e-9):
                best = (restricted.get_optimal_cost(), path, restricted)
        t_solve = clock.ms
        if best is None:
            late = t_solve >= remaining * 1e3
            return HorizonAnswer("timeout" if late else "unrounded", t_solve, t_build, lower_bound=bound,
                                 solver_ms=relax_ms, message="no sampled path is feasible")
        path, restricted = best[1], best[2]
        heads = [e.v() for e in path if e.v().id() != target.id()]
        sequence = [int(v.name().split(":")[1]) for v in heads]
        omegas = np.array([restricted.GetSolution(v.x()) for v in heads])
        return HorizonAnswer("solved", t_solve, t_build, sequence, omegas, lower_bound=bound, solver_ms=relax_ms)


class GcsoptSweep(GcsSweep):
    """gcsopt's graph of the same horizon; the relaxation + rounding, or the exact MILP."""

    conic_solver = "CLARABEL"

    def solver_version(self) -> str:
        try:
            from importlib.metadata import version

            return f"gcsopt {version('gcsopt')}, cvxpy {version('cvxpy')}"
        except Exception:
            return "not installed"

    def solve_layers(self, problem: Problem, layers: Layers, opts: dict, remaining: float) -> HorizonAnswer:
        try:
            import cvxpy as cp
            from gcsopt import GraphOfConvexSets
        except ImportError as exc:
            raise RuntimeError(f"gcsopt is not installed ({exc}): {PEERS_HINT}") from exc
        build = Stopwatch()
        H0, HT, n = self._H0, self._HT, problem.library.n
        graph = GraphOfConvexSets()
        source, target = graph.add_vertex("source"), graph.add_vertex("target")
        xs, xt = source.add_variable(2), target.add_variable(2)
        source.add_constraint(xs == problem.x0)
        target.add_constraint(xt == problem.xf)
        vertex, omega = {}, {}
        for s, i in zip(*np.nonzero(layers.kept)):
            v = graph.add_vertex(f"{s}:{i}")
            w = v.add_variable(n)
            A, b = problem.library.polytope(int(i))
            v.add_constraint(A @ w <= b)
            v.add_cost(1)
            vertex[s, i], omega[s, i] = v, w
        for i in np.flatnonzero(layers.kept[0]):
            graph.add_edge(source, vertex[0, i]).add_constraint(H0 @ omega[0, i] == xs)
        for s in range(len(layers.kept) - 1):
            for i, j in layers.inner_edges(s):
                graph.add_edge(vertex[s, i], vertex[s + 1, j]).add_constraint(HT @ omega[s, i] == H0 @ omega[s + 1, j])
        for s, i in zip(*np.nonzero(layers.kept & layers.goals[None, :])):
            graph.add_edge(vertex[s, i], target).add_constraint(HT @ omega[s, i] == xt)
        conic = graph.to_conic()  # gcsopt's compile: cvxpy reductions per vertex and edge
        t_build = build.ms
        clock = Stopwatch()
        solver = self.conic_solver if self.relaxation else "HIGHS"
        # every method runs single-threaded
        single = {"max_threads": 1} if self.relaxation else {"threads": 1}
        try:
            with quiet_stdout():  # cvxpy's HiGHS prints its banner on stdout
                conic.solve_shortest_path(conic.get_vertex("source"), conic.get_vertex("target"),
                                          binary=not self.relaxation, solver=solver, time_limit=float(remaining),
                                          **single)
        except cp.error.SolverError as exc:
            late = clock.ms >= 0.95 * remaining * 1e3
            return HorizonAnswer("timeout" if late else "error", clock.ms, t_build, message=str(exc)[:200])
        except ValueError:
            # gcsopt 0.1.5 reads the values back even when the solver stopped at its time limit (cvxpy
            # status user_limit, set before the values), and the stopped iterate's arrays do not join
            # (reproduced on system 2's first-25 library with a 12 s budget): a stop, not a fault
            if str(getattr(conic, "status", "")) != "user_limit":
                raise
            return HorizonAnswer("timeout", clock.ms, t_build, message=USER_LIMIT)
        if str(conic.status) == "user_limit":  # stopped: its values are an unfinished iterate, not read back
            return HorizonAnswer("timeout", clock.ms, t_build, message=USER_LIMIT)
        graph._set_solution(conic)  # gcsopt's own step of solve_shortest_path, split here to time the compile apart
        solver_ms = 1e3 * float(getattr(graph.solver_stats, "solve_time", None) or 0.0) or None
        status = str(graph.status)
        if status in ("infeasible", "infeasible_inaccurate"):
            return HorizonAnswer("infeasible", clock.ms, t_build, solver_ms=solver_ms)
        if status not in ("optimal", "optimal_inaccurate"):
            late = clock.ms >= 0.95 * remaining * 1e3
            return HorizonAnswer("timeout" if late else "error", clock.ms, t_build, solver_ms=solver_ms,
                                 message=f"cvxpy status {status}")
        bound = math.ceil(float(graph.value) - 1e-6)
        if self.relaxation:
            self._round(graph, source, target, opts, deadline=clock.start + remaining)
        t_solve = clock.ms
        if self.relaxation and str(graph.status) == "timeout":
            return HorizonAnswer("timeout", t_solve, t_build, lower_bound=bound, solver_ms=solver_ms,
                                 message="rounding: the budget ran out before a sampled path's restriction was solved")
        chosen = [(s, i) for (s, i), v in vertex.items() if _is_one(v.binary_variable.value)]
        fractional = any(not (_is_one(v.binary_variable.value) or _is_zero(v.binary_variable.value))
                         for v in vertex.values())
        if not chosen or fractional or str(graph.status) not in ("optimal", "optimal_inaccurate"):
            return HorizonAnswer("unrounded", t_solve, t_build, lower_bound=bound, solver_ms=solver_ms,
                                 message="no sampled path is feasible")
        chosen.sort()
        sequence = [int(i) for _, i in chosen]
        omegas = np.array([omega[key].value for key in chosen])
        return HorizonAnswer("solved", t_solve, t_build, sequence, omegas, lower_bound=bound, solver_ms=solver_ms)


    def _round(self, graph, source, target, opts: dict, deadline: float) -> None:
        """gcsopt's randomised depth-first rounding (`single_dfs` on the relaxed flows, numpy's global generator
        seeded here and restored after), each distinct path's convex restriction solved by Clarabel; the
        cheapest is solved last, so that the graph holds its values. gcsopt's own `randomized_dfs` does the
        same but lets cvxpy pick the restriction's solver (MOSEK when installed, which needs a licence).
        The restrictions share what is left of the horizon's budget (`deadline`, perf_counter seconds), each
        with the rest as Clarabel's time limit; with none solved by then the graph's status is "timeout"."""
        from gcsopt.graph_problems.rounding.shortest_path import single_dfs

        state = np.random.get_state()
        np.random.seed(int(opts["seed"]))
        try:
            paths = []
            for _ in range(10 * int(opts["paths"])):
                path = single_dfs(graph, source, target)
                if path is not None and path not in paths:
                    paths.append(path)
                if len(paths) == int(opts["paths"]):
                    break
        finally:
            np.random.set_state(state)
        best, best_value, late = None, np.inf, False
        for path in paths:
            left = deadline - time.perf_counter()
            if left <= 0:
                late = True
                break
            edges = [graph.get_edge(u.name, v.name) for u, v in zip(path[:-1], path[1:])]
            graph.solve_convex_restriction(path, edges, solver=self.conic_solver, max_threads=1, time_limit=left)
            if graph.value is not None and str(graph.status) == "optimal" and graph.value < best_value - 1e-9:
                best, best_value = (path, edges), graph.value
        if best is not None:  # solved once more, beyond the budget if need be: its values are the plan's
            graph.solve_convex_restriction(*best, solver=self.conic_solver, max_threads=1)
        else:
            graph.status = "timeout" if late or time.perf_counter() >= deadline else "unrounded"


def _is_one(value) -> bool:
    return value is not None and abs(float(value) - 1.0) <= 1e-4


def _is_zero(value) -> bool:
    return value is None or abs(float(value)) <= 1e-4


@register
class GcsoptRelaxation(GcsoptSweep):
    name = "gcs-gcsopt"
    track = FIRST_PLAN
    solver = "gcsopt-clarabel"
    description = "gcsopt GraphOfConvexSets: convex relaxation (cvxpy + Clarabel) + randomised rounding (peer)"


@register
class GcsoptMilp(GcsoptSweep):
    name = "gcs-gcsopt-milp"
    track = MINIMAL_HORIZON
    solver = "gcsopt-highs"
    relaxation = False
    options = (MAX_LAYERS,)
    description = "gcsopt GraphOfConvexSets: the exact MILP (binary flows, cvxpy + HiGHS) on the layered graph (peer)"

    def solve_layers(self, problem: Problem, layers: Layers, opts: dict, remaining: float) -> HorizonAnswer:
        out = super().solve_layers(problem, layers, dict(opts, paths=1, seed=0), remaining)
        if out.status == "unrounded":  # the MILP's optimum is integral: a fractional answer is a solver fault
            out.status, out.message = "error", "the MILP returned fractional flows"
        return out

