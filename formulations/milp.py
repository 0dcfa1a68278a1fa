"""Monolithic MILPs (paper eq. (7) with pi free): big-M and convex hull, in HiGHS and OR-Tools.

The arrays come from the one builder (`paamp_bench.builder`); the backends
only load them. The paper's problem has no fixed horizon, so each method
solves l = 1, 2, ... up to `max_horizon` and reports the first feasible l:
the minimal horizon on this library, proved by the infeasibility of every
shorter one. t_solve is the solvers' time summed over the horizons tried (each
horizon is also listed in per_horizon), and the time limit is a budget for it;
t_build is the library compile (support ranges, per-row M) plus the model builds
and loads. Every solver runs
single-threaded so that the methods compete on equal terms.

Methods:
- bigm-highs, hull-highs: highspy (HiGHS MIP);
- bigm-graph-highs, hull-graph-highs: the same with the mode-graph rows
  z_{s+1,j} <= sum_{i in pred(j)} z_si;
- bigm-scip, hull-scip: OR-Tools model_builder with its bundled SCIP;
- bigm-ortools-highs: OR-Tools model_builder with its own bundled HiGHS.
CP-SAT is not offered: it cannot take continuous variables.

Options: max_horizon (12); min_horizon (1: the sweep's start; min = max solves one fixed horizon);
objective, feasibility (the paper's CSP) or effort
(min sum |c_{k+1} - c_k|, solved at the minimal horizon only, with a zero gap);
support_rows (big-M only, default true: the aggregated support rows of
`paamp_bench.builder`; false gives the textbook big-M).
"""

from __future__ import annotations

from abc import abstractmethod
from dataclasses import dataclass

import highspy
import numpy as np

from paamp_bench.builder import OBJECTIVES, ModelArrays, effort
from paamp_bench.errors import InputError
from paamp_bench.lp import new_highs, pass_arrays, quiet_stdout

from .base import Formulation, Option, Problem, Stopwatch, register

MAX_HORIZON = Option("max_horizon", "int", 12, "largest horizon l swept (segments)", minimum=1)
MIN_HORIZON = Option("min_horizon", "int", 1, "first horizon l swept; > 1 skips the shorter ones, so the answer is "
                     "not proved minimal (min = max: one fixed horizon, the horizon scaling family)", minimum=1)
OBJECTIVE = Option("objective", "str", "feasibility",
                   "feasibility: the paper's CSP; effort: min sum |c_{k+1} - c_k| at the minimal horizon",
                   choices=OBJECTIVES)
SUPPORT_ROWS = Option("support_rows", "bool", True, "big-M: add the aggregated support rows (false: textbook)")


def check_horizons(method: str, opts: dict) -> None:
    """min_horizon <= max_horizon (InputError otherwise)."""
    if opts.get("min_horizon", 1) > opts["max_horizon"]:
        raise InputError(f"{method} option min_horizon = {opts['min_horizon']} exceeds max_horizon = "
                         f"{opts['max_horizon']}")


def horizons_words(first: int, last: int) -> str:
    """'l <= last' for a sweep from 1, else 'first <= l <= last' (or 'l = first')."""
    if first == 1:
        return f"l <= {last}"
    return f"l = {first}" if first == last else f"{first} <= l <= {last}"


@dataclass
class HorizonOutcome:
    """One horizon's solve: status in {feasible, infeasible, timeout, error}, the solver's time, its model load
    time, nodes (where the backend reports them), the solution x (feasible only), whether its objective is
    proved optimal, and the backend's message."""

    status: str
    t_solve_ms: float
    load_ms: float = 0.0
    nodes: int | None = None
    x: np.ndarray | None = None
    proved_optimal: bool = True
    message: str = ""


class MilpFormulation(Formulation):
    """Horizon sweep over a MILP backend; subclasses choose the form and the backend."""

    form: str = "bigm"
    graph_aware: bool = False
    options = (MAX_HORIZON, MIN_HORIZON, OBJECTIVE)  # big-M forms of the builder add SUPPORT_ROWS (see _make)

    @classmethod
    def check_options(cls, opts: dict) -> None:
        check_horizons(cls.name, opts)

    @abstractmethod
    def solve_arrays(self, model: ModelArrays, time_limit: float, problem: Problem) -> HorizonOutcome:
        """Solve one horizon's model within time_limit seconds."""

    def solve_horizon(self, build, objective: str, remaining: float, problem: Problem) -> tuple[HorizonOutcome, ...]:
        """(outcome, model, build ms) of one horizon: the feasibility solve, then the objective at the first
        feasible l (a shorter horizon is only a feasibility question)."""
        bc = Stopwatch()
        model = build("feasibility")
        build_ms = bc.ms
        out = self.solve_arrays(model, remaining, problem)
        if out.status != "feasible" or objective == "feasibility":
            return out, model, build_ms
        first = out
        bc = Stopwatch()
        model = build(objective)
        build_ms += bc.ms
        out = self.solve_arrays(model, max(remaining - first.t_solve_ms / 1e3, 1e-3), problem)
        out.t_solve_ms += first.t_solve_ms
        out.load_ms += first.load_ms
        if first.nodes is not None:
            out.nodes = first.nodes + (out.nodes or 0)
        if out.status != "feasible":  # the feasible point of the first solve still stands, unproved
            first.proved_optimal, first.t_solve_ms, first.load_ms = False, out.t_solve_ms, out.load_ms
            out = first
        return out, model, build_ms

    def solve(self, problem: Problem):
        opts = self.resolve_options(problem.options)
        settings = dict(opts, time_limit=problem.time_limit, form=self.form, graph_aware=self.graph_aware)
        compile_clock = Stopwatch()
        builder = self.compiled(problem.library)
        builder.big_m  # bounding boxes and M: the library compile, timed as build
        pred = problem.graph.predecessors if self.graph_aware else None
        t_build = compile_clock.ms
        per_horizon = []
        total_solve = 0.0
        # the limit is a budget for t_solve (the solvers' time), the quantity that is compared; model
        # builds are apart, so a slow builder (Pyomo) does not eat its solver's budget
        status, message, solution, size = "not_found", "", None, {}
        first = opts.get("min_horizon", 1)
        for l in range(first, opts["max_horizon"] + 1):
            remaining = problem.time_limit - total_solve / 1e3
            if remaining <= 0:
                status = "timeout"
                message = f"solve-time budget {problem.time_limit:g} s spent before horizon l = {l}"
                break

            def build(objective: str, l=l) -> ModelArrays:
                return builder.milp(l, problem.x0, problem.xf, self.form, predecessors=pred,
                                    objective=objective, support_rows=opts.get("support_rows", False))

            out, model, build_ms = self.solve_horizon(build, opts["objective"], remaining, problem)
            t_build += build_ms + out.load_ms
            total_solve += out.t_solve_ms
            size = model.shape
            per_horizon.append({"l": l, "status": out.status, "t_solve_ms": out.t_solve_ms,
                                "t_build_ms": build_ms + out.load_ms, "nodes": out.nodes, **model.shape})
            if out.status == "feasible":
                status, solution = "solved", (l, model, out)
                break
            if out.status == "infeasible":
                continue
            status = "timeout" if out.status == "timeout" else "error"
            proved = f"; infeasible proved for {horizons_words(first, l - 1)}" if l > first else ""
            message = f"horizon l = {l}: {out.status}" + (f" ({out.message})" if out.message else "") + proved
            break
        else:
            status = "infeasible"
            message = f"proved infeasible for every horizon {horizons_words(first, opts['max_horizon'])} on this library"
        nodes = [h["nodes"] for h in per_horizon if h.get("nodes") is not None]
        res = self.base_result(problem, status, settings, t_solve_ms=total_solve, t_build_ms=t_build,
                               nodes=int(sum(nodes)) if nodes else None, message=message,
                               per_horizon=per_horizon, model_size=size)
        if solution is not None:
            self.read_solution(res, *solution, opts["objective"], problem)
        return res

    @staticmethod
    def read_solution(res, l: int, model: ModelArrays, out: HorizonOutcome, objective: str, problem: Problem) -> None:
        """The plan from the solution vector; for the effort objective, the solver's value checked against it."""
        x = out.x
        z = x[model.z_cols]
        res.sequence = [int(i) for i in z.argmax(axis=1)]
        res.omegas = x[model.omega_cols].tolist()
        res.l = l
        res.lT = l * float(problem.library.system.T)
        if objective == "effort":
            # at a proved optimum every e_sk is tight, so the solver's value must be the plan's effort
            res.objective = float(model.c @ x) if out.proved_optimal else effort(res.omegas)
            if not np.isclose(res.objective, effort(res.omegas), rtol=1e-6, atol=1e-6):
                res.status = "error"
                res.message = (f"objective {res.objective:.9g} is not the plan's effort "
                               f"{effort(res.omegas):.9g}: the linearisation is wrong")
            elif not out.proved_optimal:
                res.message = "effort objective: best plan found, optimality not proved within the time limit"
        if np.any(np.abs(z.max(axis=1) - 1) > 1e-5):
            res.message = "binary values not integral to 1e-5"


class HighsMilp(MilpFormulation):
    solver = "highs"

    def solve_arrays(self, model: ModelArrays, time_limit: float, problem: Problem) -> HorizonOutcome:
        h = new_highs()
        h.setOptionValue("time_limit", float(time_limit))
        h.setOptionValue("mip_rel_gap", 0.0)
        lc = Stopwatch()
        pass_arrays(h, model.c, model.A, model.row_lo, model.row_hi, model.col_lo, model.col_hi, model.integrality)
        load_ms = lc.ms
        sc = Stopwatch()
        h.run()
        t = sc.ms
        st = h.getModelStatus()
        info = h.getInfo()
        nodes = int(info.mip_node_count) if info.mip_node_count >= 0 else None
        if st == highspy.HighsModelStatus.kOptimal:
            return HorizonOutcome(status="feasible", t_solve_ms=t, nodes=nodes, load_ms=load_ms,
                                  x=np.asarray(h.getSolution().col_value))
        if st == highspy.HighsModelStatus.kInfeasible:
            return HorizonOutcome(status="infeasible", t_solve_ms=t, nodes=nodes, load_ms=load_ms)
        if st == highspy.HighsModelStatus.kTimeLimit:
            if h.getInfo().primal_solution_status == 2:  # a feasible point is all a CSP needs
                return HorizonOutcome(status="feasible", t_solve_ms=t, nodes=nodes, load_ms=load_ms,
                                      x=np.asarray(h.getSolution().col_value), proved_optimal=False)
            return HorizonOutcome(status="timeout", t_solve_ms=t, nodes=nodes, load_ms=load_ms)
        return HorizonOutcome(status="error", t_solve_ms=t, nodes=nodes, load_ms=load_ms,
                              message=f"HiGHS status {h.modelStatusToString(st)}")


class OrtoolsMilp(MilpFormulation):
    backend = "scip"

    def solver_version(self) -> str:
        import ortools

        return f"ortools {ortools.__version__} ({self.backend} bundled)"

    def solve_arrays(self, model: ModelArrays, time_limit: float, problem: Problem) -> HorizonOutcome:
        from ortools.linear_solver.python import model_builder as mb

        lc = Stopwatch()
        m = mb.Model()
        inf = np.inf
        row_lo = np.where(np.isfinite(model.row_lo), model.row_lo, -inf)
        row_hi = np.where(np.isfinite(model.row_hi), model.row_hi, inf)
        m.helper.fill_model_from_sparse_data(model.col_lo, model.col_hi, model.c, row_lo, row_hi, model.A)
        for j in np.flatnonzero(model.integrality):
            m.helper.set_var_integrality(int(j), True)
        solver = mb.Solver(self.backend)
        if not solver.solver_is_supported():
            return HorizonOutcome(status="error", t_solve_ms=0.0, message=f"OR-Tools has no {self.backend}")
        solver.set_time_limit_in_seconds(float(time_limit))
        if self.backend == "scip":
            solver.set_solver_specific_parameters("parallel/maxnthreads = 1\n")
        elif self.backend == "highs":
            solver.set_solver_specific_parameters("threads=1")
        load_ms = lc.ms
        sc = Stopwatch()
        with quiet_stdout():  # OR-Tools' HiGHS prints its banner and warnings to stdout
            status = solver.solve(m)
        t = sc.ms
        if status in (mb.SolveStatus.OPTIMAL, mb.SolveStatus.FEASIBLE):
            x = np.asarray(solver.values(m.get_variables()).to_numpy(), dtype=float)
            return HorizonOutcome(status="feasible", t_solve_ms=t, load_ms=load_ms, x=x,
                                  proved_optimal=status == mb.SolveStatus.OPTIMAL)
        if status == mb.SolveStatus.INFEASIBLE:
            return HorizonOutcome(status="infeasible", t_solve_ms=t, load_ms=load_ms)
        if status == mb.SolveStatus.NOT_SOLVED or t >= 0.98 * time_limit * 1e3:
            return HorizonOutcome(status="timeout", t_solve_ms=t, load_ms=load_ms)
        return HorizonOutcome(status="error", t_solve_ms=t, load_ms=load_ms,
                              message=f"OR-Tools status {status.name}: {solver.status_string}")


def _make(name: str, base: type, form: str, graph_aware: bool = False, backend: str | None = None,
          description: str = "") -> type:
    attrs = {"name": name, "form": form, "graph_aware": graph_aware, "description": description,
             "options": (MAX_HORIZON, MIN_HORIZON, OBJECTIVE) + ((SUPPORT_ROWS,) if form == "bigm" else ())}
    if backend is not None:
        attrs["backend"] = backend
        attrs["solver"] = f"ortools-{backend}"
    cls = type(name.replace("-", "_").title().replace("_", ""), (base,), attrs)
    return register(cls)


_make("bigm-highs", HighsMilp, "bigm", description="big-M MILP, tight per-row M, horizon sweep (highspy)")
_make("hull-highs", HighsMilp, "hull", description="convex-hull (perspective) MILP, horizon sweep (highspy)")
_make("bigm-graph-highs", HighsMilp, "bigm", True, description="big-M + mode-graph transition rows (highspy)")
_make("hull-graph-highs", HighsMilp, "hull", True, description="hull + mode-graph transition rows (highspy)")
_make("bigm-scip", OrtoolsMilp, "bigm", backend="scip", description="big-M MILP via OR-Tools, bundled SCIP")
_make("hull-scip", OrtoolsMilp, "hull", backend="scip", description="hull MILP via OR-Tools, bundled SCIP")
_make("bigm-ortools-highs", OrtoolsMilp, "bigm", backend="highs",
      description="big-M MILP via OR-Tools, its own bundled HiGHS")
