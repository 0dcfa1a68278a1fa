"""Direct transcription: the trajectory optimisation a roboticist tries first, with no library.

The unknowns are the Bezier parameters omega_1..omega_l of l segments; the constraints
are those of the paper's problem on W_d itself, not on polytopes: boundary states,
continuity (paper eq. (7)), the domain box, and |u(t_k, omega_s)| <= u_max at the same d
sample times (u smooth, exact Jacobian). SLSQP (scipy) runs from `starts` random initial
plans (`paamp_bench.direct.attempts`); horizons l = min_horizon, min_horizon + 1, ... up to
max_horizon (min_horizon = 1 by default; min = max is one fixed horizon, the horizon scaling
family), and the first verified plan is the answer (track "first plan": a local solver proves nothing, so
not finding a plan at some l is not a proof, and the status when no start succeeds up to
max_horizon is not_found).

t_solve is the time to that first plan (the failed shorter horizons included). Then, apart
and not timed, the remaining starts at the same l are run, so the record states the success
rate over starts at the answer's horizon (`settings.search_stats`). The library is not used:
the record's plan has no polytope sequence, and the verifier checks it on W_d (boundary,
continuity, torque at the samples, domain box, ODE replay).
"""

from __future__ import annotations

import time

from paamp_bench.direct import attempts

from .base import FIRST_PLAN, Formulation, Option, Problem, Stopwatch, register
from .milp import MIN_HORIZON, check_horizons, horizons_words


@register
class DirectTranscription(Formulation):
    name = "direct"
    track = FIRST_PLAN
    library_free = True
    code_files = ("paamp_bench/direct.py",)
    solver = "scipy-slsqp"
    description = "direct transcription on W_d without a library: SLSQP multi-start, horizons 1, 2, ... (scipy)"
    options = (
        Option("starts", "int", 30, "random initial plans per horizon", minimum=1),
        Option("seed", "int", 0, "seed of the initial plans", minimum=0),
        Option("max_horizon", "int", 12, "largest horizon l tried (segments)", minimum=1),
        MIN_HORIZON,
    )

    @classmethod
    def check_options(cls, opts: dict) -> None:
        check_horizons(cls.name, opts)

    def solver_version(self) -> str:
        import scipy

        return f"scipy {scipy.__version__}"

    def solve(self, problem: Problem):
        opts = self.resolve_options(problem.options)
        settings = dict(opts, time_limit=problem.time_limit)
        system = problem.library.system
        deadline = time.perf_counter() + problem.time_limit
        clock = Stopwatch()
        tried, per_horizon, plan, status = 0, [], None, "not_found"
        for l in range(opts["min_horizon"], opts["max_horizon"] + 1):
            runs = attempts(system, l, opts["starts"], 1.0, opts["seed"], problem.x0, problem.xf)
            hc, found_at = Stopwatch(), None
            for i, w in enumerate(runs):
                tried += 1
                if w is not None:
                    plan, found_at = w, i
                    break
                if time.perf_counter() >= deadline:
                    status = "timeout"
                    break
            per_horizon.append({"l": l, "status": "feasible" if plan is not None else "not found",
                                "t_solve_ms": hc.ms, "starts": (found_at + 1) if plan is not None else i + 1})
            if plan is not None or status == "timeout":
                break
        t_solve = clock.ms
        stats = {"starts_tried": tried}
        if plan is not None:
            status = "solved"
            rest = [w is not None for w in runs if time.perf_counter() < deadline]
            stats.update(successes=1 + sum(rest), starts_at_answer=found_at + 1 + len(rest),
                         success_rate=(1 + sum(rest)) / (found_at + 1 + len(rest)))
        message = {"solved": f"first plan at l = {len(plan) if plan is not None else 0} (a local solver: shorter "
                             "horizons not proved infeasible)",
                   "timeout": f"time limit {problem.time_limit:g} s reached",
                   "not_found": "no start converged to a plan for "
                                f"{'' if opts['min_horizon'] == opts['max_horizon'] else 'any '}"
                                f"{horizons_words(opts['min_horizon'], opts['max_horizon'])} (not a proof)"}
        res = self.base_result(problem, status, settings, t_solve_ms=t_solve, t_build_ms=0.0,
                               message=message[status], per_horizon=per_horizon)
        res.settings["search_stats"] = stats
        if plan is not None:
            res.omegas, res.l = plan.tolist(), len(plan)
        return res
