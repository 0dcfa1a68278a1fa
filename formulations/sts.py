"""Sequence-then-solve: the paper's Algorithm 1.

G_full = G + v_x0 + v_xf (boundary pruning: v_x0 -> j iff x0 in X_0(S_j),
j -> v_xf iff xf in X_f(S_j)); candidates are k-shortest walks under the
volume-heuristic costs l(i, j) (Sec. V-C); each candidate is checked by the LP
of eq. (7) with pi fixed (in junction coordinates, `builder.SequenceLP`: the
linking rows eliminated, solved through its dual); the first admissible one is
returned with its omegas.

Timing follows the paper: t_init covers G_full (boundary edges, costs, the
walk generator with its cost-to-go); t_solve covers the loop of candidate pops
and LP checks until the first admissible sequence, including its omegas.
The mode graph itself (projections, edges, volumes) is built once per library
and reported as t_build.

Options: lmax (9), lmin (1), kmax (2), prune (True: drop edges with volume
below mu, as the paper does), max_segments (12), precondition (False: test
each partial walk's forward reachable set from x0 before extending it),
learn (False: learn a nogood from every infeasible candidate, `conflicts.py`,
and never generate or check a walk that contains one; the first admissible walk
in cost order is the same with or without it, since only walks proved
infeasible are skipped; off by default because its conflict LPs cost more than
the candidates it saves on most queries here, README "What the tables say"),
generalise (False: try each learned prefix or suffix without its boundary),
separate (False: from the Farkas ray of every infeasible candidate's own LP, at each junction s | s+1,
the line that separates the states walk[:s+1] can reach from every polytope whose start polygon lies
beyond it, and the mirror line for walk[s+1:] and end polygons; no LP of its own; with learn, the
conflict windows' rays give lines too; `conflicts.py`).
With a planner's memory (`Problem.memory`, `paamp_bench.planner`) the nogoods and the windows found
feasible are kept across queries: middle nogoods for every query, prefix facts for the same x0,
suffix facts for the same xf; `nogoods` counts those learned in this query, `nogoods_recalled` those
it started with.
k counts LP-checked candidates, as the paper's k does; `lps` counts every LP
solved, the conflict LPs included.
"""

from __future__ import annotations

import numpy as np

from paamp_bench.builder import SequenceLP
from paamp_bench.errors import InputError

from .base import FIRST_PLAN, Formulation, Option, Problem, Stopwatch, register
from .conflicts import ConflictLearning, Memo, Nogoods, PrunedWalkSearch
from .walks import WalkSearch

@register
class SequenceThenSolve(ConflictLearning, Formulation):
    name = "sts"
    track = FIRST_PLAN
    description = "paper Algorithm 1: volume-heuristic k-shortest walks + fixed-sequence LP (highspy)"
    solver = "highs"
    options = (
        Option("lmax", "float", 9.0, "edge cost at the mean volume mu (paper l_max; 1, 9, 300 in its tables)",
               minimum=0.0, exclusive_minimum=True),
        Option("lmin", "float", 1.0, "edge cost at volume >= mu + kmax sigma, and of boundary edges",
               minimum=0.0, exclusive_minimum=True),
        Option("kmax", "float", 2.0, "standard deviations above mu at which the cost reaches lmin",
               minimum=0.0, exclusive_minimum=True),
        Option("prune", "bool", True, "drop edges with volume below mu, as the paper does (loses completeness)"),
        Option("max_segments", "int", 12, "longest walk (segments) the search generates", minimum=1),
        Option("precondition", "bool", False, "test each partial walk's forward reachable set before extending"),
        Option("volume_scale", "str", "root", "volume transform before the normal fit",
               choices=("raw", "root", "log")),
        Option("presolve", "str", "off", "HiGHS presolve for the sequence LP", choices=("on", "off")),
        Option("learn", "bool", False, "learn nogoods from infeasible candidates (Farkas rays) and skip walks "
                                      "that contain one"),
        Option("generalise", "bool", False, "try each learned prefix or suffix without its boundary rows "
                                            "(one LP; a nogood for every query if it holds)"),
        Option("separate", "bool", False, "learn from each infeasible candidate's Farkas ray, at every junction, "
                                          "the line that rules out every next (previous) polytope whose polygon "
                                          "lies beyond it (no extra LP)"),
    )

    def __init__(self) -> None:
        super().__init__()
        self._lps: dict = {}  # (library sha256, presolve, form) -> the reused SequenceLP

    @classmethod
    def check_options(cls, opts: dict) -> None:
        if opts["lmax"] < opts["lmin"]:
            raise InputError(f"sts option lmax ({opts['lmax']:g}) must be >= lmin ({opts['lmin']:g})")
        if opts["generalise"] and not opts["learn"]:
            raise InputError("sts option generalise refines learned nogoods: it needs learn=True")

    def solve(self, problem: Problem) -> "Result":  # noqa: F821
        opts = self.resolve_options(problem.options)
        settings = dict(opts, max_candidates=problem.max_candidates, time_limit=problem.time_limit)
        build = Stopwatch()
        graph = problem.graph
        builder = self.compiled(problem.library)
        # one reused Highs object per (library, presolve setting): created once, like the compile
        lps = self._lps
        # separate reads each infeasible candidate's Farkas ray in the full model's row order
        form = "full" if opts["separate"] else "junction"
        key = (problem.library.sha256, opts["presolve"], form)
        if key not in lps or lps[key].builder is not builder:
            lps[key] = SequenceLP(builder, opts["presolve"], form)
        lp = lps[key]
        lp_count0 = lp.count
        polygons = self.polygon_bank(graph) if opts["separate"] else None  # the graph's, stacked once
        t_build = build.ms
        x0, xf = problem.x0, problem.xf

        init = Stopwatch()
        starts = graph.starts(x0)
        goals = graph.goals(xf)
        if len(starts) == 0 or len(goals) == 0:
            which = "x0" if len(starts) == 0 else "xf"
            point = x0 if len(starts) == 0 else xf
            proj = "X_0" if which == "x0" else "X_f"
            return self.base_result(problem, "not_found", settings, k=0, t_init_ms=init.ms, t_build_ms=t_build,
                                    message=f"{which} = {point.tolist()} is not in {proj}(S_j) of any polytope "
                                            "of this library: no candidate sequence exists")
        edges, costs, fit = graph.edge_costs(opts["lmax"], opts["lmin"], opts["kmax"], opts["prune"],
                                             opts["volume_scale"])
        succ: list[list[tuple[int, float]]] = [[] for _ in range(graph.m)]
        for (i, j), c in zip(edges, costs):
            succ[i].append((int(j), float(c)))
        pre = None
        if opts["precondition"]:
            def pre(prefix: list[int]) -> bool:
                return lp.solve(prefix, x0, None)[0]
        recall = Stopwatch()  # per-query work on what a planner kept: counted in t_solve below
        store = problem.recall(self.name)  # a warm planner's nogoods; empty for a cold solve
        nogoods = Nogoods.recall(store, x0, xf) if opts["learn"] or opts["separate"] else None
        t_recall = recall.ms
        known = nogoods.count() if nogoods is not None else 0
        if nogoods is None:
            search = WalkSearch(succ, starts, goals, opts["lmin"], opts["max_segments"], precondition=pre)
        else:
            search = PrunedWalkSearch(succ, starts, goals, opts["lmin"], opts["max_segments"], precondition=pre,
                                      nogoods=nogoods)
            conflicts, memo = self.conflict_lp(builder), Memo.recall(store, x0, xf)
            conflict_lps0 = conflicts.lps
        t_init = init.ms - t_recall

        clock = Stopwatch()
        k = skipped = separated = lines = 0
        status, walk, omegas, message = "not_found", [], None, ""
        limit = problem.max_candidates
        for walk_candidate, _cost in search:
            if nogoods is not None and nogoods.blocks(walk_candidate, complete=True):
                skipped += 1  # proved infeasible by a learned nogood: no LP
                if clock.expired(problem.time_limit):
                    status, message = "timeout", f"time limit {problem.time_limit:g} s reached after {k} candidates"
                    break
                continue
            k += 1
            ok, W = lp.solve(walk_candidate, x0, xf)
            if ok:
                status, walk, omegas = "solved", walk_candidate, W
                break
            sides = conflicts.candidate_lines(lp.h, walk_candidate, x0, xf, polygons) if polygons is not None else []
            if opts["learn"]:
                found = conflicts.conflict(walk_candidate, x0, xf, memo)
                if found is not None:
                    window, certificate = found
                    mask = conflicts.separating_line(window, polygons) if polygons is not None else None
                    if mask is not None:  # the window's own ray: the line at its inner junction
                        sides.append(("after", walk_candidate[:window.last], mask) if window.x0 else
                                     ("before", walk_candidate[window.first + 1:], mask))
                    if opts["generalise"]:
                        window = conflicts.generalise(walk_candidate, window, x0, xf)
                    nogoods.add(walk_candidate, window)
                    if (window.x0 or window.xf) and problem.memory is not None:
                        Nogoods.keep(store, certificate)  # a middle nogood holds for every query as it is
            for side in sides:
                new = nogoods.separate(*side)
                separated, lines = separated + new, lines + bool(new)
            if limit is not None and k >= limit:
                message = f"max_candidates = {limit} reached without an admissible sequence"
                break
            if clock.expired(problem.time_limit):
                status = "timeout"
                message = f"time limit {problem.time_limit:g} s reached after {k} candidates"
                break
        else:
            message = (f"every walk of at most {opts['max_segments']} segments in G_full was tested "
                       f"({k} candidates{'; edges below mu pruned' if opts['prune'] else ''}): none admissible")
        t_solve = clock.ms + t_recall
        n_lps = lp.count - lp_count0
        stats = dict(search.stats, lps=n_lps, **{f"cost_{k_}": v for k_, v in fit.items()})
        if nogoods is not None:
            conflict_lps = conflicts.lps - conflict_lps0
            n_lps += conflict_lps
            stats.update(lps=n_lps, conflict_lps=conflict_lps, candidates_skipped=skipped,
                         walks_pruned=search.stats.get("pruned", 0), nogoods=nogoods.count() - known,
                         nogoods_recalled=known,
                         nogoods_middle=sum(len(v) for v in nogoods.middle.values()),
                         nogoods_prefix=len(nogoods.prefix), nogoods_suffix=len(nogoods.suffix),
                         nogood_length_max=max((len(q) for v in nogoods.middle.values() for q in v), default=0),
                         separating_lines=lines, separated=separated)
        res = self.base_result(problem, status, settings, k=k, t_solve_ms=t_solve, t_init_ms=t_init,
                               t_build_ms=t_build, lps=n_lps, message=message)
        res.model_size = {"edges_kept": fit["kept"], "edges_total": fit["total"], "starts": int(len(starts)),
                          "goals": int(len(goals))}
        res.settings["search_stats"] = stats
        if status == "solved":
            # the single-LP reference of the same run: the found sequence's LP, median of 21 solves
            times = []
            for _ in range(21):
                c = Stopwatch()
                lp.solve(walk, x0, xf)
                times.append(c.ms)
            res.t_lp_ms = float(np.median(times))
            res.sequence = [int(i) for i in walk]
            res.omegas = omegas.tolist()
            res.l = len(walk)
            res.lT = len(walk) * float(problem.library.system.T)
        return res
