"""The readable reference: the same problem as a Pyomo GDP model (one Disjunct per (segment, polytope)).

    find omega_1..omega_l
    s.t.  OR_i [ A_i omega_s <= b_i ]               for every segment s  (Disjunction)
          H(0) omega_1 = x0,  H(T) omega_l = xf,  H(T) omega_s = H(0) omega_{s+1}

transformed by Pyomo's gdp.bigm or gdp.hull and solved by HiGHS through
Pyomo's appsi interface. It is slow to build (seconds at m = 100) and is
here to cross-check the direct sparse builder, not to compete: the tests
assert that both agree on feasibility, on the minimal horizon and on the
minimum effort. gdp.mbigm
is deliberately not offered (it gave wrong answers here).

Methods: gdp-bigm-highs, gdp-hull-highs. Options: max_horizon (12), objective (feasibility or effort).
"""

from __future__ import annotations

import numpy as np

from paamp_bench.library import PolytopeLibrary

from .base import Stopwatch, register
from .milp import HorizonOutcome, MilpFormulation


def gdp_model(library: PolytopeLibrary, l: int, x0, xf, objective: str = "feasibility",
              bounds: tuple[np.ndarray, np.ndarray] | None = None):
    """The Pyomo GDP model of horizon l (before transformation).

    bounds: box for every omega_s (default the domain box; the sweep passes the union's
    bounding box, the column bounds of the direct builder, so both models have the same
    variable bounds and gdp.bigm derives its M from them).
    objective effort: min sum_s sum_k e_sk with e_sk >= |c_{s,k+1} - c_{s,k}|.
    """
    import pyomo.environ as pyo
    from pyomo.gdp import Disjunct, Disjunction

    system = library.system
    seg = system.segment
    n, m = library.n, library.m
    model = pyo.ConcreteModel()
    model.S = pyo.RangeSet(0, l - 1)
    model.N = pyo.RangeSet(0, n - 1)
    lo, hi = bounds if bounds is not None else (system.box_lower, system.box_upper)
    model.w = pyo.Var(model.S, model.N, bounds=lambda _m, s, j: (float(lo[j]), float(hi[j])))

    def in_polytope(d, s, i):
        A, b = library.polytope(i)
        d.rows = pyo.ConstraintList()
        for a, bb in zip(A, b):
            d.rows.add(sum(float(a[j]) * d.model().w[s, j] for j in range(n) if a[j] != 0.0) <= float(bb))

    model.use = Disjunct(model.S, pyo.RangeSet(0, m - 1), rule=in_polytope)
    model.choose = Disjunction(model.S, rule=lambda mm, s: [mm.use[s, i] for i in range(m)])

    def state(H, s):
        return [sum(float(H[r, j]) * model.w[s, j] for j in range(n) if H[r, j] != 0.0) for r in range(2)]

    model.link = pyo.ConstraintList()
    for r, v in enumerate(state(seg.H0, 0)):
        model.link.add(v == float(x0[r]))
    for r, v in enumerate(state(seg.HT, l - 1)):
        model.link.add(v == float(xf[r]))
    for s in range(l - 1):
        for a, b in zip(state(seg.HT, s), state(seg.H0, s + 1)):
            model.link.add(a - b == 0)
    if objective == "effort":
        model.K = pyo.RangeSet(1, n - 2)
        model.e = pyo.Var(model.S, model.K, bounds=(0.0, None))
        model.abs_pos = pyo.Constraint(model.S, model.K,
                                       rule=lambda mm, s, k: mm.e[s, k] >= mm.w[s, k + 1] - mm.w[s, k])
        model.abs_neg = pyo.Constraint(model.S, model.K,
                                       rule=lambda mm, s, k: mm.e[s, k] >= mm.w[s, k] - mm.w[s, k + 1])
        model.obj = pyo.Objective(expr=pyo.quicksum(model.e[s, k] for s in model.S for k in model.K))
    else:
        model.obj = pyo.Objective(expr=0.0)
    return model


class GdpFormulation(MilpFormulation):
    """Horizon sweep over Pyomo's transformed GDP; reuses the MILP sweep and result assembly."""

    transformation = "gdp.bigm"
    solver = "pyomo-appsi-highs"

    def solver_version(self) -> str:
        import pyomo

        return f"pyomo {pyomo.__version__} + highspy"

    def solve_arrays(self, model, time_limit, problem):  # the sweep hands us the builder's arrays; we rebuild
        import pyomo.environ as pyo

        lib, l, x0, xf = problem.library, int(model.info["l"]), problem.x0, problem.xf
        bc = Stopwatch()
        pm = gdp_model(lib, l, x0, xf, model.info.get("objective", "feasibility"),
                       bounds=self.compiled(lib).union_box)
        pyo.TransformationFactory(self.transformation).apply_to(pm)
        load_ms = bc.ms
        from pyomo.contrib.appsi.solvers import Highs

        opt = Highs()
        opt.config.time_limit = float(time_limit)
        opt.config.load_solution = False
        opt.highs_options = {"threads": 1}
        sc = Stopwatch()
        res = opt.solve(pm)
        t = sc.ms
        tc = str(res.termination_condition)
        if "optimal" in tc.lower() or ("limit" in tc.lower() and res.best_feasible_objective is not None):
            res.solution_loader.load_vars()
            x = np.zeros(model.A.shape[1])
            W = np.array([[pyo.value(pm.w[s, j]) for j in range(lib.n)] for s in range(l)])
            x[model.omega_cols] = W
            for s in range(l):
                for i in range(lib.m):
                    ind = pm.use[s, i].binary_indicator_var
                    x[model.z_cols[s, i]] = pyo.value(ind) if ind.value is not None else 0.0
            if model.effort_cols is not None:
                x[model.effort_cols] = [[pyo.value(pm.e[s, k]) for k in pm.K] for s in range(l)]
            return HorizonOutcome(status="feasible", t_solve_ms=t, load_ms=load_ms, x=x,
                                  proved_optimal="optimal" in tc.lower())
        if "infeasible" in tc.lower():
            return HorizonOutcome(status="infeasible", t_solve_ms=t, load_ms=load_ms)
        if "limit" in tc.lower():
            return HorizonOutcome(status="timeout", t_solve_ms=t, load_ms=load_ms)
        return HorizonOutcome(status="error", t_solve_ms=t, load_ms=load_ms, message=f"Pyomo: {tc}")


@register
class GdpBigM(GdpFormulation):
    name = "gdp-bigm-highs"
    description = "reference: Pyomo GDP + gdp.bigm, HiGHS via appsi (slow to build)"
    form = "bigm"
    transformation = "gdp.bigm"


@register
class GdpHull(GdpFormulation):
    name = "gdp-hull-highs"
    description = "reference: Pyomo GDP + gdp.hull, HiGHS via appsi (slow to build)"
    form = "hull"
    transformation = "gdp.hull"
