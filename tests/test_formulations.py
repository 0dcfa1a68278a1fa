"""Every method on hand-built libraries with known answers; agreement between methods; bad input."""

import itertools

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.integrate import trapezoid
from scipy.optimize import linprog
from scipy.spatial import HalfspaceIntersection

import handbuilt
from formulations import REGISTRY, Problem, get_method
from paamp_bench.builder import FormulationBuilder, effort
from paamp_bench.errors import InputError
from paamp_bench.lp import chebyshev_ball, new_highs, pass_arrays
from paamp_bench.verify import verify_plan

EXACT = ["bigm-highs", "hull-highs", "bigm-graph-highs", "hull-graph-highs", "bigm-scip", "hull-scip",
         "bigm-ortools-highs", "gdp-bigm-highs", "gdp-hull-highs", "bnb", "external"]


def problem(case, **kw):
    lib, x0, xf = case()
    return Problem(lib, x0, xf, graph_cache=False, time_limit=kw.pop("time_limit", 60), **kw)


@pytest.mark.parametrize("name", sorted(REGISTRY))
def test_every_registered_method_smoke(name):
    """benchopt-style: one parametrised test over the registry, on a library where l = 2 is the answer
    (a peer whose optional extra is absent skips: tests/test_peers.py checks its error record)."""
    if name in handbuilt.PEER_MODULES:
        pytest.importorskip(handbuilt.PEER_MODULES[name])
    opts = {"prune": False} if name == "sts" else {}
    r = get_method(name).run(problem(handbuilt.two_step, options=opts))
    assert r.status == "solved", r.message
    if REGISTRY[name].library_free:  # direct transcription plans on W_d: no polytopes to name
        assert r.verification["ok"] and r.l == 2 and r.sequence == []
        return
    assert r.verification["ok"] and r.l == 2 and r.sequence == [1, 2]
    assert r.to_json()["segments"][1]["polytope"] == 2


@pytest.mark.parametrize("name", EXACT)
def test_loop_needed_minimal_horizon_four(name):
    """The only plans repeat a polytope; l = 3 is infeasible. A rule that cut walks with repeats,
    or a distance bound off by one, would report l = 5 or nothing."""
    r = get_method(name).run(problem(handbuilt.loop_needed))
    assert r.status == "solved" and r.l == 4, r.message
    assert r.sequence == [0, 1, 1, 2]
    assert [h["status"] for h in r.per_horizon[:3]] == ["infeasible"] * 3


@pytest.mark.parametrize("name", EXACT)
def test_unreachable_goal_proved_infeasible(name):
    r = get_method(name).run(problem(handbuilt.unreachable, options={"max_horizon": 4}))
    assert r.status == "infeasible" and "l <= 4" in r.message


def test_sts_walks_repeat_polytopes_and_find_the_loop():
    r = get_method("sts").run(problem(handbuilt.loop_needed, options={"prune": False}))
    assert r.status == "solved" and r.sequence == [0, 1, 1, 2]


def test_bnb_rules_are_each_sound():
    """Every combination of the switchable rules gives the same proved minimal horizon."""
    for graph in (True, False):
        for prefix in (True, False):
            for relax in (True, False):
                for backward, forward in (((0, 0), (1, 0), (3, 0), (0, 6), (2, 1), (2, 6)) if graph else ((0, 0),)):
                    opts = {"graph": graph, "prefix": prefix, "relax": relax, "distance": graph, "backward": backward,
                            "forward": forward}
                    r = get_method("bnb").run(problem(handbuilt.loop_needed, options=opts))
                    assert r.status == "solved" and r.l == 4, opts


@pytest.mark.parametrize("sid", [3, 8])
def test_bnb_backward_sets_are_outer_and_prune_only_dead_prefixes(libraries, sid):
    """The `backward` rule's polygons contain the exact backward reachable sets (B_1(j) by exact projection:
    every vertex within each support value, which some vertex attains), bnb proves the same minimal l with
    it off, at one step and at three, and every prefix it prunes one segment short has no feasible leaf
    (each child's sequence LP with xf, solved apart)."""
    from formulations.bnb import BackwardHull, SearchGraph
    from paamp_bench.builder import FormulationBuilder, SequenceLP
    from paamp_bench.graph import project_polygon

    lib = libraries[sid]
    x0, xf = np.array([0.0, 0.0]), np.array([np.pi, 0.0])
    p = Problem(lib, x0, xf)
    sg = SearchGraph.of(p, True)
    builder = FormulationBuilder(lib)
    stats = {"backward_lps": 0, "backward_node_lps": 0}
    bh = BackwardHull(builder, sg, xf, stats)
    seg = lib.system.segment
    for j in np.flatnonzero(sg.goals)[:6]:
        A, b = lib.polytope(int(j))
        V = project_polygon(np.vstack([A, seg.HT, -seg.HT]), np.concatenate([b, xf + 1e-9, -xf + 1e-9]), seg.H0)
        h = bh.support(1, int(j))
        assert np.all(V @ bh.directions.T <= h + 1e-6)
        np.testing.assert_allclose((V @ bh.directions.T).max(axis=0), h, atol=1e-6)
    ls = {bw: get_method("bnb").run(Problem(lib, x0, xf, time_limit=120, options={"backward": bw})).l
          for bw in (0, 1, 3)}
    assert len(set(ls.values())) == 1 and ls[0] is not None
    # prefixes of length l* - 1 (for the horizon l*) that the rule prunes have no feasible leaf
    l = ls[0]
    lp = SequenceLP(builder)
    pruned, kept, stack = 0, 0, [[int(s)] for s in np.flatnonzero(sg.starts)]
    while stack and pruned < 5:
        prefix = stack.pop()
        if not lp.solve(prefix, x0, None)[0]:
            continue
        if len(prefix) < l - 1:
            stack += [prefix + [int(j)] for j in np.flatnonzero(sg.adj[prefix[-1]] & (sg.dist <= l - 1 - len(prefix)))]
            continue
        children = np.flatnonzero(sg.adj[prefix[-1]] & sg.goals)
        if bh.may_complete(prefix, children, 1, x0):
            kept += 1
        else:
            pruned += 1
            assert not any(lp.solve(prefix + [int(j)], x0, xf)[0] for j in children)
    assert pruned == 5


@pytest.mark.parametrize("sid", [2, 8])
def test_bnb_forward_polygons_are_outer_and_the_meet_keeps_every_plan(libraries, sid):
    """The `forward` rule's polygons contain the exact forward reachable sets (F_1(j) by exact projection:
    every vertex within each support value, which some vertex attains); each segment of bnb's proved plan
    ends inside the forward polygon of its layer and polytope, and every meet mask of the minimal horizon
    holds the plan's polytope at its segment, while the horizon below is proved empty by the meet or the
    tree (its per-horizon record says which); bnb proves the same minimal l with the rule off."""
    from formulations.bnb import BackwardHull, SearchGraph
    from paamp_bench.builder import FormulationBuilder
    from paamp_bench.graph import project_polygon

    lib = libraries[sid]
    x0, xf = np.array([0.0, 0.0]), np.array([np.pi, 0.0])
    sg = SearchGraph.of(Problem(lib, x0, xf), True)
    stats = {"backward_lps": 0, "forward_lps": 0, "meet_lps": 0, "support_pivots": 0}
    bh = BackwardHull(FormulationBuilder(lib), sg, xf, stats, x0=x0)
    seg = lib.system.segment
    for j in np.flatnonzero(sg.starts)[:6]:
        A, b = lib.polytope(int(j))
        f = bh.forward(1, int(j))
        try:
            V = project_polygon(np.vstack([A, seg.H0, -seg.H0]), np.concatenate([b, x0 + 1e-9, -x0 + 1e-9]), seg.HT)
        except ValueError:  # x0 is on the polytope's X_0 only within the graph's tolerance: an empty set
            assert np.all(f == -np.inf)
            continue
        assert np.all(V @ bh.forward_directions.T <= f + 1e-6)
        np.testing.assert_allclose((V @ bh.forward_directions.T).max(axis=0), f, atol=1e-6)
    r = get_method("bnb").run(Problem(lib, x0, xf, time_limit=120))
    assert r.status == "solved"
    W, seq, l = np.asarray(r.omegas), r.sequence, r.l
    for k in range(1, l + 1):
        x_end = seg.HT @ W[k - 1]
        assert np.all(bh.forward_directions @ x_end <= bh.forward(k, seq[k - 1]) + 1e-6), k
        mask = bh.meet(l, k, l, 2, np.ones(lib.m, dtype=bool))
        assert mask is not None and mask[seq[k - 1]], k
    below = [h for h in r.per_horizon if h["l"] == l - 1]
    assert below and below[0]["status"] == "infeasible" and below[0]["proof"] in ("meet", "tree")
    assert get_method("bnb").run(Problem(lib, x0, xf, time_limit=120, options={"forward": 0})).l == l


@pytest.mark.parametrize("sid", [1, 7])
def test_bnb_support_values_from_pivots_and_reused_vertices_equal_one_lp_per_direction(libraries, sid):
    """The support values come from numpy pivots between vertices (`BackwardHull._walk`), a direction
    answered by a vertex when its dual certificate holds (`BackwardHull._certified`): the forward
    polygons F_2(j) and F_3(j) equal a fresh LP per direction on the same rows to 1e-7 (never below it:
    still outer, and never +inf where an LP has an optimum), with fewer LPs than directions and more
    pivots than LPs in all. Every F_2 is checked: the primal simplex's re-solves end 'Unknown' on a few
    percent of them, and without the dual fallback those directions were +inf (sound but
    weak; on system 1 it cost the meet its proof of horizon 5)."""
    from formulations.bnb import BackwardHull, SearchGraph
    from paamp_bench.builder import FormulationBuilder
    from paamp_bench.lp import PolytopeLP

    lib = libraries[sid]
    x0, xf = np.array([0.0, 0.0]), np.array([np.pi, 0.0])
    sg = SearchGraph.of(Problem(lib, x0, xf), True)
    stats = {"backward_lps": 0, "forward_lps": 0, "meet_lps": 0, "support_pivots": 0}
    bh = BackwardHull(FormulationBuilder(lib), sg, xf, stats, x0=x0)
    checked, lps, directions = 0, 0, 0
    for k in (2, 3):
        reached = [j for j in range(lib.m) if np.any(bh.forward(k - 1, j) > -np.inf)]
        for j in np.flatnonzero(sg.adj[reached].any(axis=0))[:None if k == 2 else 30]:
            before = stats["forward_lps"]
            f = bh.forward(k, int(j))
            rows = bh._start_rows(k, int(j))
            if rows is None or np.all(f == -np.inf):
                continue
            lps, directions = lps + stats["forward_lps"] - before, directions + len(bh.FT)
            A, b = lib.polytope(int(j))
            fresh = PolytopeLP(np.vstack([A, rows[0]]), np.concatenate([b, rows[1]])).support(bh.FT)
            np.testing.assert_allclose(f, fresh, atol=1e-7, rtol=0, err_msg=f"F_{k}({j})")
            assert np.all(f >= fresh - 1e-9)
            checked += 1
    assert checked >= 20 and lps < directions / 2 and stats["support_pivots"] > lps


@pytest.mark.parametrize("sid", [2, 5])
def test_bnb_child_filter_keeps_the_plan_and_removes_only_dead_children(libraries, sid):
    """`filter_children` (the `child_directions` rule) keeps the proved plan's polytope after its prefix two
    segments short, and every child it removes elsewhere has no completion: its two-segment sequence LPs
    with xf, over all of its goal successors, are infeasible. bnb proves the same l with the rule off."""
    from formulations.bnb import BackwardHull, PrefixModel, SearchGraph
    from paamp_bench.builder import FormulationBuilder, SequenceLP

    lib = libraries[sid]
    x0, xf = np.array([0.0, 0.0]), np.array([np.pi, 0.0])
    r = get_method("bnb").run(Problem(lib, x0, xf, time_limit=120))
    assert r.status == "solved"
    seq, l = r.sequence, r.l
    sg = SearchGraph.of(Problem(lib, x0, xf), True)
    builder = FormulationBuilder(lib)
    stats = {"backward_lps": 0, "forward_lps": 0, "meet_lps": 0, "child_lps": 0, "support_pivots": 0}
    bh = BackwardHull(builder, sg, xf, stats, x0=x0)
    model, lp = PrefixModel(builder, x0), SequenceLP(builder)

    def children(prefix):
        return np.flatnonzero(sg.adj[prefix[-1]] & (sg.dist <= 1))

    plan_prefix = seq[:l - 2]
    assert seq[l - 2] in bh.filter_children(plan_prefix, children(plan_prefix), 2, model, 16)
    removed, stack = 0, [list(plan_prefix[:-1]) + [int(j)] for j in np.flatnonzero(sg.adj[plan_prefix[-2]])] \
        if l > 3 else [[int(j)] for j in np.flatnonzero(sg.starts)]
    for prefix in stack[:30]:
        if not lp.solve(prefix, x0, None)[0]:
            continue
        kids = children(prefix)
        kept = bh.filter_children(prefix, kids, 2, model, 16)
        for j in sorted(set(kids) - set(kept))[:4]:
            removed += 1
            goals = np.flatnonzero(sg.adj[j] & sg.goals)
            assert not any(lp.solve(prefix + [int(j), int(g)], x0, xf)[0] for g in goals), (prefix, j)
    assert removed >= 5
    assert get_method("bnb").run(Problem(lib, x0, xf, time_limit=120, options={"child_directions": 0})).l == l


def test_bnb_meet_proves_the_horizon_the_tree_finds_hard(libraries):
    """On system 1's default library the horizon one below the minimum (l = 5) took the tree alone 71 599
    nodes (about 20 s); with the `forward` rule the meet proves it after a small tree, and the minimal
    horizon's plan is still found."""
    r = get_method("bnb").run(Problem(libraries[1], [0, 0], [np.pi, 0], time_limit=60,
                                      options={"min_horizon": 5, "max_horizon": 6}))
    assert r.status == "solved" and r.l == 6
    five = r.per_horizon[0]
    assert five["l"] == 5 and five["status"] == "infeasible" and five["proof"] == "meet" and five["nodes"] < 5000
    assert r.settings["search_stats"]["horizons_by_meet"] == 1


def _fresh_polygon_lp(builder, prefix, x0, C, c) -> bool:
    """The prefix's sequence LP (no xf) plus C omega_k <= c, loaded fresh: feasible?"""
    import highspy

    from paamp_bench.lp import new_highs, pass_arrays

    m = builder.sequence_lp(prefix, x0, None)
    T = np.zeros((len(c), len(prefix) * builder.n))
    T[:, (len(prefix) - 1) * builder.n:] = C
    h = new_highs()
    h.setOptionValue("presolve", "off")
    pass_arrays(h, m.c, sp.vstack([m.A, sp.csr_matrix(T)]).tocsr(), np.concatenate([m.row_lo, np.full(len(c), -np.inf)]),
                np.concatenate([m.row_hi, c]), m.col_lo, m.col_hi)
    h.run()
    return h.getModelStatus() != highspy.HighsModelStatus.kInfeasible


@pytest.mark.parametrize("sid", [2, 7])
def test_bnb_prefix_model_edited_in_place_agrees_with_fresh_sequence_lps(libraries, sid):
    """PrefixModel (rows appended and deleted as a depth-first search moves, warm-started) gives the same
    answer as a freshly loaded LP on every prefix of a depth-first walk of the mode graph: the prefix LP,
    the prefix LP with polygon rows on its end state (the backward rule's test), and the leaf LP with xf,
    whose omegas must verify."""
    from formulations.bnb import PrefixModel, SearchGraph
    from paamp_bench.builder import SequenceLP

    lib = libraries[sid]
    x0, xf = np.array([0.0, 0.0]), np.array([np.pi, 0.0])
    sg = SearchGraph.of(Problem(lib, x0, xf), True)
    builder = FormulationBuilder(lib)
    fresh, model = SequenceLP(builder), PrefixModel(builder, x0)
    rng = np.random.default_rng(sid)
    angles = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    C = np.column_stack([np.cos(angles), np.sin(angles)]) @ builder.HT  # directions . end state, on omega_k
    stack, seen, answers = [[int(s)] for s in np.flatnonzero(sg.starts)[:4]], 0, {"prefix": set(), "polygon": set()}
    while stack and seen < 150:
        prefix = stack.pop()
        seen += 1
        ok, W = fresh.solve(prefix, x0, None)
        assert model.feasible(prefix) == ok, prefix
        answers["prefix"].add(ok)
        if not ok:
            continue
        # a polygon about the prefix's end state (feasible), or one cut back by up to 0.5 (often infeasible)
        c = C @ W[-1] + (1e-3 if seen % 2 else -rng.uniform(0.0, 0.5, len(C)))
        inside = _fresh_polygon_lp(builder, prefix, x0, C, c)
        assert model.feasible(prefix, C, c) == inside, prefix
        answers["polygon"].add(inside)
        leaf_ok = fresh.solve(prefix, x0, xf)[0]
        W_leaf = model.plan(prefix, xf)
        assert (W_leaf is not None) == leaf_ok, prefix
        if leaf_ok:
            assert verify_plan(lib, x0, xf, prefix, W_leaf.tolist()).ok
        if len(prefix) < 5:
            stack += [prefix + [int(j)] for j in rng.permutation(np.flatnonzero(sg.adj[prefix[-1]]))[:3]]
    assert answers == {"prefix": {True, False}, "polygon": {True, False}}  # every answer was exercised


@pytest.mark.parametrize("sid", [3, 8])
def test_exact_methods_agree_on_real_libraries(libraries, sid):
    """bnb and the big-M MILP prove the same minimal horizon, <= the l that sts finds."""
    lib = libraries[sid]
    b = get_method("bnb").run(Problem(lib, [0, 0], [np.pi, 0], time_limit=120))
    m = get_method("bigm-graph-highs").run(Problem(lib, [0, 0], [np.pi, 0], time_limit=120))
    s = get_method("sts").run(Problem(lib, [0, 0], [np.pi, 0], options={"lmax": 9}))
    assert b.status == m.status == s.status == "solved"
    assert b.l == m.l <= s.l


def test_bigm_rows_are_tight_and_valid(libraries):
    """Per-row M over the union's bounding box: the box is the tightest one (each bound attained by a
    vertex of some polytope, by Qhull), M_r is the smallest M valid over it (attained at a box corner;
    the max of A_r omega - b_r over the box by linprog on sampled rows), and M is not a global constant."""
    lib = libraries[8]
    fb = FormulationBuilder(lib)
    lo, hi = fb.union_box
    # the box: every polytope inside it, every face of it touched
    V = []
    for A, b in lib.polytopes():
        centre, _ = chebyshev_ball(A, b)
        V.append(HalfspaceIntersection(np.hstack([A, -b[:, None]]), centre).intersections)
    V = np.vstack(V)
    np.testing.assert_allclose(lo, V.min(axis=0), atol=1e-7)
    np.testing.assert_allclose(hi, V.max(axis=0), atol=1e-7)
    # valid: no point of the box (so no point of any polytope) violates a row by more than its M
    rng = np.random.default_rng(0)
    pts = np.vstack([lo + (hi - lo) * rng.random((2000, len(lo))), V[rng.choice(len(V), 2000)]])
    lhs = pts @ lib.A.T - lib.b
    assert np.all(lhs <= fb.big_m[None, :] + 1e-9)
    # tight: the corner that maximises each row attains M_r (when the row can be violated at all)
    corner = np.where(lib.A > 0, hi, lo)
    slack = np.einsum("rk,rk->r", lib.A, corner) - lib.b
    np.testing.assert_allclose(fb.big_m, np.maximum(slack, 0.0), rtol=1e-12, atol=1e-12)
    assert np.all(np.all(corner >= lo - 1e-12, axis=1) & np.all(corner <= hi + 1e-12, axis=1))
    for r in rng.choice(len(lib.A), 40, replace=False):
        res = linprog(-lib.A[r], bounds=list(zip(lo, hi)), method="highs")
        assert max(-res.fun - lib.b[r], 0.0) == pytest.approx(fb.big_m[r], rel=1e-9, abs=1e-9)
    assert np.all(fb.big_m >= 0) and (fb.big_m > 0).mean() > 0.9
    assert fb.big_m.std() > 0


def test_support_ranges_match_vertex_enumeration(libraries):
    """The LP support values behind the support rows equal min/max of D v over Qhull's vertices."""
    lib = libraries[3]
    fb = FormulationBuilder(lib)
    lo, hi = fb.support_ranges
    for i in (0, lib.m // 2, lib.m - 1):
        A, b = lib.polytope(i)
        centre, _ = chebyshev_ball(A, b)
        V = HalfspaceIntersection(np.hstack([A, -b[:, None]]), centre).intersections
        DV = V @ fb.support_directions.T
        np.testing.assert_allclose(lo[i], DV.min(axis=0), atol=1e-6)
        np.testing.assert_allclose(hi[i], DV.max(axis=0), atol=1e-6)


def _relaxation_max(model, objective_cols, sign=1.0) -> float:
    """max of sign * sum(x[objective_cols]) over the LP relaxation of `model`."""
    h = new_highs()
    c = np.zeros(model.A.shape[1])
    c[objective_cols] = -sign
    pass_arrays(h, c, model.A, model.row_lo, model.row_hi, model.col_lo, model.col_hi,
                np.zeros_like(model.integrality))
    h.run()
    assert h.modelStatusToString(h.getModelStatus()) == "Optimal"
    return -h.getInfo().objective_function_value


def test_support_rows_are_valid_and_tighten_the_big_m_relaxation(libraries):
    """A verified plan satisfies every row of the strengthened big-M (valid); over the LP relaxation
    the strengthened model bounds the junction state more tightly than the textbook one (and never less)."""
    lib = libraries[8]
    fb = FormulationBuilder(lib)
    x0, xf = np.array([0.0, 0.0]), np.array([np.pi, 0.0])
    plan = get_method("bnb").run(Problem(lib, x0, xf, time_limit=60))
    assert plan.status == "solved"
    strong = fb.milp(plan.l, x0, xf, "bigm", support_rows=True)
    weak = fb.milp(plan.l, x0, xf, "bigm", support_rows=False)
    x = np.zeros(strong.A.shape[1])
    x[strong.omega_cols] = np.asarray(plan.omegas)
    x[strong.z_cols[np.arange(plan.l), plan.sequence]] = 1.0
    Ax = strong.A @ x
    assert np.all(Ax >= strong.row_lo - 1e-7) and np.all(Ax <= strong.row_hi + 1e-7)
    assert strong.A.shape[0] == weak.A.shape[0] + plan.l * 2 * len(fb.support_directions)
    gaps = []
    for col in strong.omega_cols[1]:  # each parameter of the second segment, both directions
        for sign in (1.0, -1.0):
            gaps.append(_relaxation_max(weak, [col], sign) - _relaxation_max(strong, [col], sign))
    assert min(gaps) > -1e-7 and max(gaps) > 1e-3


def _brute_force_effort(lib, x0, xf, l) -> float:
    """min effort over every sequence of l polytopes, each an LP assembled here with scipy (independent)."""
    seg = lib.system.segment
    n = lib.n
    best = np.inf
    for seq in itertools.product(range(lib.m), repeat=l):
        nw, ne = l * n, l * (n - 2)
        A_ub, b_ub = [], []
        for s, i in enumerate(seq):
            Ai, bi = lib.polytope(i)
            A_ub.append(sp.hstack([sp.csr_matrix((len(bi), s * n)), Ai, sp.csr_matrix((len(bi), nw - (s + 1) * n + ne))]))
            b_ub.append(bi)
        D = np.zeros((ne, nw))
        for s in range(l):
            for k in range(n - 2):
                D[s * (n - 2) + k, s * n + 2 + k] = 1.0
                D[s * (n - 2) + k, s * n + 1 + k] = -1.0
        E = np.eye(ne)
        A_ub += [sp.csr_matrix(np.hstack([D, -E])), sp.csr_matrix(np.hstack([-D, -E]))]
        b_ub += [np.zeros(ne), np.zeros(ne)]
        A_eq = np.zeros((2 * (l + 1), nw + ne))
        b_eq = np.zeros(2 * (l + 1))
        A_eq[0:2, 0:n] = seg.H0
        b_eq[0:2] = x0
        for s in range(l - 1):
            A_eq[2 + 2 * s:4 + 2 * s, s * n:(s + 1) * n] = seg.HT
            A_eq[2 + 2 * s:4 + 2 * s, (s + 1) * n:(s + 2) * n] = -seg.H0
        A_eq[-2:, (l - 1) * n:l * n] = seg.HT
        b_eq[-2:] = xf
        res = linprog(np.concatenate([np.zeros(nw), np.ones(ne)]), A_ub=sp.vstack(A_ub), b_ub=np.concatenate(b_ub),
                      A_eq=A_eq, b_eq=b_eq, bounds=(None, None), method="highs")
        if res.status == 0:
            best = min(best, res.fun)
    return best


EFFORT = ["bigm-highs", "hull-highs", "bigm-graph-highs", "bigm-scip", "hull-scip", "bigm-ortools-highs",
          "gdp-bigm-highs", "gdp-hull-highs"]


@pytest.fixture(scope="module")
def loop_effort():
    lib, x0, xf = handbuilt.loop_needed()
    return _brute_force_effort(lib, np.asarray(x0), np.asarray(xf), 4)


@pytest.mark.parametrize("name", EFFORT)
def test_min_effort_agrees_with_brute_force(name, loop_effort):
    """Every MILP backend and the Pyomo GDP reference reach the same minimum effort at the minimal horizon,
    the one found by enumerating all 4^4 sequences with an LP each."""
    assert np.isfinite(loop_effort) and loop_effort > 0.5
    r = get_method(name).run(problem(handbuilt.loop_needed, options={"objective": "effort"}))
    assert r.status == "solved" and r.l == 4, r.message
    assert r.objective == pytest.approx(loop_effort, rel=1e-6, abs=1e-7)
    assert r.objective == pytest.approx(effort(r.omegas), rel=1e-12)
    feasible_only = get_method(name).run(problem(handbuilt.loop_needed))
    assert effort(feasible_only.omegas) >= r.objective - 1e-7


def test_effort_bounds_the_integral_of_abs_qdd(rng, libraries):
    """effort(omega) = sum_k |c_{k+1} - c_k| >= int_0^T |qdd| dt, by quadrature on random segments."""
    for sid in (1, 8):
        seg = libraries[sid].system.segment
        t = np.linspace(0.0, seg.T, 4001)
        rows = seg.qdd_rows(t)
        for _ in range(50):
            w = rng.normal(size=seg.n) * 3
            integral = trapezoid(np.abs(rows @ w), t)
            assert effort(w) >= integral - 1e-6
        w = np.zeros(seg.n)
        w[1:] = np.linspace(0.0, 2.0, seg.n - 1)  # monotone control points: the bound is attained
        assert effort(w) == pytest.approx(trapezoid(np.abs(rows @ w), t), rel=1e-6)


def test_unbounded_or_nan_library_refuses_to_compile():
    lib, x0, xf = handbuilt.two_step()
    bad = handbuilt.box_library([handbuilt.START])
    bad.A = bad.A[:-1]
    bad.b = bad.b[:-1]
    bad.row_start = np.array([0, 5])  # drops the lower bound on c1: unbounded
    with pytest.raises(InputError, match="unbounded"):
        FormulationBuilder(bad).milp(2, x0, xf)
    lib.A = lib.A.copy()
    lib.A[0, 0] = np.nan
    with pytest.raises(InputError, match="NaN"):
        FormulationBuilder(lib)


def test_backend_failure_is_status_error_not_traceback(monkeypatch):
    import formulations.milp as milp

    def boom(*a, **k):
        raise RuntimeError("solver crashed")

    monkeypatch.setattr(milp, "pass_arrays", boom)
    r = get_method("bigm-highs").run(problem(handbuilt.two_step))
    assert r.status == "error" and "solver crashed" in r.message


def test_milp_time_limit_is_honest(libraries):
    """A run cut by the time limit says so, and states only the horizons it proved infeasible: in a
    horizon's solve ("infeasible proved for l <= k"), or between two when the budget ran out just
    after horizon k was proved ("spent before horizon l = k + 1", horizons being swept in order; which
    of the two happens depends on this machine's speed)."""
    r = get_method("bigm-highs").run(Problem(libraries[1], [0, 0], [np.pi, 0], time_limit=2))
    assert r.status == "timeout"
    assert r.sequence == [] and r.l is None
    proved = [h for h in r.per_horizon if h["status"] == "infeasible"]
    assert proved and [h["l"] for h in proved] == list(range(1, len(proved) + 1))
    assert f"infeasible proved for l <= {len(proved)}" in r.message \
        or r.message.endswith(f"spent before horizon l = {len(proved) + 1}"), r.message


@pytest.mark.parametrize("name,opts,needle", [("bnb", {"nope": 1}, "unknown bnb option"),
                                              ("bnb", {"graph": False, "distance": False, "backward": 0},
                                               "forward > 0 needs graph"),
                                              ("bigm-highs", {"max_horizon": 0}, "max_horizon"),
                                              ("bigm-highs", {"max_horizon": 2.5}, "max_horizon"),
                                              ("bigm-highs", {"objective": "speed"}, "objective"),
                                              ("bigm-highs", {"support_rows": "yes"}, "support_rows"),
                                              ("hull-highs", {"support_rows": False}, "unknown hull-highs option"),
                                              ("gdp-bigm-highs", {"support_rows": False}, "unknown")])
def test_bad_method_options(name, opts, needle):
    with pytest.raises(InputError, match=needle):
        get_method(name).run(problem(handbuilt.two_step, options=opts))


def _disc_points(count: int, radius: float = 1.0, centre=(0.0, 0.0)) -> np.ndarray:
    angles = np.arange(count) * 2 * np.pi / count
    return np.asarray(centre) + radius * np.column_stack([np.cos(angles), np.sin(angles)])


def test_bnb_dominance_containment_known_answers_on_discs():
    """`Dominance` on discs, where the answer is known in closed form. The unit disc's maximisers in 16
    directions span a 16-gon of inradius cos(pi/16); a disc of radius rho about the same centre has the
    support values rho, so its outer 16-gon (circumradius rho / cos(pi/16)) is inside exactly when
    rho <= cos(pi/16)^2 = 0.96194 (less the margin). Off-centre discs and a degenerate hull likewise."""
    from formulations.bnb import Dominance

    dom = Dominance(np.eye(2), 16)
    assert dom.add(3, _disc_points(16), (7, 8))
    threshold = np.cos(np.pi / 16) ** 2
    assert dom.dominated(3, np.full(16, threshold - 1e-5)) == (7, 8)
    assert dom.dominated(3, np.full(16, threshold + 1e-5)) is None
    assert dom.dominated(2, np.full(16, 0.1)) is None  # another number of segments left: nothing kept
    shift = 0.2 * dom.directions[:, 0]  # support values of a disc about (0.2, 0): h_d = rho + 0.2 cos(angle)
    assert dom.dominated(3, 0.5 + shift) == (7, 8)  # reaches 0.7 / cos(pi/16) = 0.714 at most
    assert dom.dominated(3, 0.78 + shift) is None  # reaches past the 16-gon's inradius 0.981 toward +x
    assert dom.dominated(3, np.r_[np.full(15, 0.1), np.inf]) is None  # an unsolved direction proves nothing
    assert not dom.add(3, np.column_stack([np.linspace(0, 1, 16), np.linspace(0, 2, 16)]))  # no area
    # a second hull (unit disc about (3, 0)) answers for a disc about (3, 0) that the first cannot hold
    assert dom.add(3, _disc_points(16, centre=(3.0, 0.0)), (9,))
    assert dom.dominated(3, 0.5 + 3.0 * dom.directions[:, 0]) == (9,)


def test_bnb_dominance_prunes_only_prefixes_inside_a_dead_one(libraries):
    """Every prefix the `dominance` rule prunes on system 1's default library (swing-up) has an end-state set
    inside the dead prefix it names: the maximisers of 48 random directions over its exact end-state set
    (fresh sequence LPs by scipy) each lie in the dead prefix's end-state set (a fresh LP with the end state
    fixed there). The rule keeps the proved minimal l, with fewer nodes."""
    from formulations import bnb

    lib = libraries[1]
    x0, xf = np.array([0.0, 0.0]), np.array([np.pi, 0.0])
    pairs, last = [], {}
    supports, dominated = bnb.Dominance.supports, bnb.Dominance.dominated

    def record_supports(self, prefix, prefixes):
        last["prefix"] = list(prefix)
        return supports(self, prefix, prefixes)

    def record_dominated(self, r, h):
        owner = dominated(self, r, h)
        if owner is not None:
            pairs.append((last["prefix"], list(owner)))
        return owner

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(bnb.Dominance, "supports", record_supports)
        mp.setattr(bnb.Dominance, "dominated", record_dominated)
        r = get_method("bnb").run(Problem(lib, x0, xf, time_limit=120))
    off = get_method("bnb").run(Problem(lib, x0, xf, time_limit=120, options={"dominance": 0}))
    assert r.status == off.status == "solved" and r.l == off.l and r.nodes < off.nodes
    assert len(pairs) == r.settings["search_stats"]["pruned_dominance"] >= 3
    builder = FormulationBuilder(lib)
    HT, n = builder.HT, builder.n
    rng = np.random.default_rng(1)
    for pruned, owner in pairs:
        # the same number of segments left, maybe in another horizon (owner shorter by the difference)
        m = builder.sequence_lp(pruned, x0, None)
        last_cols = slice((len(pruned) - 1) * n, len(pruned) * n)
        m_owner = builder.sequence_lp(owner, x0, None)
        A_owner = sp.vstack([m_owner.A, sp.hstack([sp.csr_matrix((2, (len(owner) - 1) * n)), sp.csr_matrix(HT)])])
        A_ub, b_ub, A_eq, b_eq = _rows_for_linprog(m.A, m.row_lo, m.row_hi)  # the pruned prefix's rows
        for angle in rng.uniform(0, 2 * np.pi, 48):
            c = np.zeros(m.A.shape[1])
            c[last_cols] = -np.array([np.cos(angle), np.sin(angle)]) @ HT
            top = linprog(c, A_ub=A_ub, b_ub=b_ub, A_eq=A_eq, b_eq=b_eq,
                          bounds=list(zip(m.col_lo, m.col_hi)), method="highs")
            assert top.status == 0
            x = HT @ top.x[last_cols]
            lo = np.concatenate([m_owner.row_lo, x - 1e-7])
            hi = np.concatenate([m_owner.row_hi, x + 1e-7])
            o_ub, o_bub, o_eq, o_beq = _rows_for_linprog(A_owner.tocsr(), lo, hi)
            inside = linprog(np.zeros(A_owner.shape[1]), A_ub=o_ub, b_ub=o_bub, A_eq=o_eq, b_eq=o_beq,
                             bounds=list(zip(m_owner.col_lo, m_owner.col_hi)), method="highs")
            assert inside.status == 0, (pruned, owner, x)


def _rows_for_linprog(A, lo, hi):
    """lo <= A x <= hi as scipy's A_ub x <= b_ub and A_eq x = b_eq."""
    A = sp.csr_matrix(A)
    eq = np.isfinite(lo) & np.isfinite(hi) & (lo == hi)
    up, down = np.isfinite(hi) & ~eq, np.isfinite(lo) & ~eq
    A_ub = sp.vstack([A[up], -A[down]]).tocsr()
    return A_ub, np.concatenate([hi[up], -lo[down]]), A[eq], lo[eq]


def test_bnb_dominance_needs_a_polygon():
    with pytest.raises(InputError, match="at least 3 directions"):
        get_method("bnb").run(problem(handbuilt.loop_needed, options={"dominance": 2}))
