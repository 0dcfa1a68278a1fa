"""One MILP over L layers instead of a horizon sweep: the plan may end at any layer.

The layered model is the big-M + mode-graph MILP of `bigm-graph-highs` (support rows on)
over L = max_horizon layers, with one more disjunct per layer, "ended" (`free_end` of
`paamp_bench.builder.FormulationBuilder.milp`): the ended layers are a suffix, each starts
at xf and carries no polytope rows, so the used layers are a plan of at most L segments.

- layered-any-highs (track "first plan"): feasibility objective, the first incumbent HiGHS
  finds is the answer; its length is whatever the incumbent has (not proved minimal).
- layered-min-highs (track "minimal horizon"): min sum_s (1 - e_s), the number of used
  segments; solved to a zero gap it proves the minimal horizon in one MILP. On the time
  limit its incumbent, if any, is kept in the record (status timeout: the question the
  track asks is not answered).

t_solve is the one solve; t_build the library compile and the model build and load.
"""

from __future__ import annotations

import numpy as np

from .base import FIRST_PLAN, MINIMAL_HORIZON, Option, Problem, Stopwatch, register
from .milp import HighsMilp

LAYERS = Option("max_horizon", "int", 12, "layers L of the one model: plans of at most L segments", minimum=1)


class LayeredHighs(HighsMilp):
    form = "bigm"
    graph_aware = True
    objective = "feasibility"
    options = (LAYERS,)

    def solve(self, problem: Problem):
        opts = self.resolve_options(problem.options)
        L = opts["max_horizon"]
        settings = dict(opts, time_limit=problem.time_limit, form=self.form, graph_aware=True, layered=True,
                        objective=self.objective)
        build = Stopwatch()
        builder = self.compiled(problem.library)
        builder.big_m
        model = builder.milp(L, problem.x0, problem.xf, "bigm", predecessors=problem.graph.predecessors,
                             objective=self.objective, support_rows=True, free_end=True)
        t_build = build.ms
        # feasibility has c = 0: the first incumbent closes the gap, so HiGHS stops there
        out = self.solve_arrays(model, problem.time_limit, problem)
        status, message = self._status(out, L)
        res = self.base_result(problem, status, settings, t_solve_ms=out.t_solve_ms, t_build_ms=t_build + out.load_ms,
                               nodes=out.nodes, message=message, model_size=model.shape,
                               per_horizon=[{"l": L, "status": out.status, "t_solve_ms": out.t_solve_ms,
                                             "nodes": out.nodes, **model.shape}])
        if out.x is not None:
            self._read(res, model, out.x, problem)
            if status == "timeout":
                res.message += f"; best plan found has l = {res.l}, not proved minimal"
        return res

    def _status(self, out, L: int) -> tuple[str, str]:
        if out.status == "infeasible":
            return "infeasible", f"proved: no plan of at most {L} segments on this library (one layered MILP)"
        if out.status == "feasible" and (out.proved_optimal or self.objective == "feasibility"):
            return "solved", ("fewest segments, proved by a zero gap" if self.objective == "segments"
                              else "first incumbent of the layered model (length not proved minimal)")
        if out.status in ("feasible", "timeout"):
            return "timeout", f"time limit reached in the layered model of {L} layers"
        return "error", out.message

    @staticmethod
    def _read(res, model, x: np.ndarray, problem: Problem) -> None:
        """The plan: the layers not ended, their polytopes and omegas."""
        used = np.flatnonzero(x[model.stop_cols] < 0.5)
        z = x[model.z_cols[used]]
        res.sequence = [int(i) for i in z.argmax(axis=1)]
        res.omegas = x[model.omega_cols[used]].tolist()
        res.l = len(used)
        res.lT = res.l * float(problem.library.system.T)
        res.objective = float(res.l)
        if len(used) and used[-1] != len(used) - 1:
            raise RuntimeError("the used layers of the layered model are not a prefix")
        if np.any(np.abs(z.max(axis=1) - 1) > 1e-5):
            res.message += "; binary values not integral to 1e-5"


@register
class LayeredAnyHighs(LayeredHighs):
    name = "layered-any-highs"
    track = FIRST_PLAN
    description = "one big-M + graph MILP over L layers, plan may end at any layer, first incumbent (highspy)"


@register
class LayeredMinHighs(LayeredHighs):
    name = "layered-min-highs"
    track = MINIMAL_HORIZON
    objective = "segments"
    description = "one big-M + graph MILP over L layers, min number of segments: minimal horizon (highspy)"
