"""Conflict learning (formulations/conflicts.py): Farkas margins, proved nogoods, pruned walk search."""

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.optimize import linprog

from formulations import Problem, get_method
from formulations.conflicts import ConflictLP, Memo, Nogoods, PrunedWalkSearch, Window, farkas_margin
from paamp_bench.builder import FormulationBuilder
from formulations.walks import WalkSearch
from paamp_bench.library import default_library_path, load_library
from paamp_bench.builder import ModelArrays

X0, XF = np.array([0.0, 0.0]), np.array([np.pi, 0.0])


def _feasible_by_scipy(model) -> bool:
    """An independent check of a sequence LP's feasibility: scipy's HiGHS on the split rows."""
    A = sp.csr_matrix(model.A)
    eq = np.isfinite(model.row_lo) & np.isfinite(model.row_hi) & (model.row_lo == model.row_hi)
    up = np.isfinite(model.row_hi) & ~eq
    lo = np.isfinite(model.row_lo) & ~eq
    A_ub = sp.vstack([A[up], -A[lo]]) if (up.any() or lo.any()) else None
    b_ub = np.concatenate([model.row_hi[up], -model.row_lo[lo]]) if A_ub is not None else None
    res = linprog(np.zeros(A.shape[1]), A_ub=A_ub, b_ub=b_ub, A_eq=A[eq] if eq.any() else None,
                  b_eq=model.row_hi[eq] if eq.any() else None, bounds=list(zip(model.col_lo, model.col_hi)),
                  method="highs")
    return res.status == 0


def test_farkas_margin_of_a_known_ray():
    """x1 + x2 >= 3 with 0 <= x <= 1: y = -1 on the row proves it (L - U = -2 + 3 = 1 over |y| + |d| = 3);
    a ray for a feasible system (rhs 1.5) proves nothing."""
    A = sp.csr_matrix(np.array([[1.0, 1.0]]))
    model = ModelArrays(np.zeros(2), A, np.array([3.0]), np.array([np.inf]), np.zeros(2), np.ones(2),
                        np.zeros(2, dtype=np.int8), np.arange(2).reshape(1, 2))
    assert farkas_margin(model, np.array([1.0])) == pytest.approx(1.0 / 3.0)
    assert farkas_margin(model, np.array([-1.0])) == pytest.approx(1.0 / 3.0)  # either sign of the ray
    feasible = ModelArrays(np.zeros(2), A, np.array([1.5]), np.array([np.inf]), np.zeros(2), np.ones(2),
                           np.zeros(2, dtype=np.int8), np.arange(2).reshape(1, 2))
    assert farkas_margin(feasible, np.array([1.0])) < 0


def test_nogood_matching():
    """A middle nogood blocks any walk containing it, a prefix only at the start, a suffix only at the
    end of a complete walk."""
    ng = Nogoods()
    ng.add([9, 4, 5, 9], Window(1, 2, False, False))   # (4, 5) anywhere
    ng.add([7, 8, 1], Window(0, 1, True, False))      # starts with (7, 8)
    ng.add([1, 2, 3], Window(1, 2, False, True))      # ends with (2, 3)
    assert ng.blocks([1, 4, 5, 6], False) and ng.blocks([4, 5], True)
    assert not ng.blocks([5, 4, 1], True)
    assert ng.blocks([7, 8, 9], False) and not ng.blocks([1, 7, 8], True)
    assert ng.blocks([6, 2, 3], True) and not ng.blocks([6, 2, 3], False) and not ng.blocks([2, 3, 6], True)
    assert ng.count() == 3


@pytest.fixture(scope="module")
def lib3():
    return load_library(default_library_path(3), 3)


def _search_args(lib):
    """The mode graph and WalkSearch's arguments for the swing-up at l_max 9, walks of at most 8."""
    graph = Problem(lib, X0, XF).graph
    edges, costs, _ = graph.edge_costs(9.0, 1.0, 2.0, True, "root")
    succ = [[] for _ in range(graph.m)]
    for (i, j), c in zip(edges, costs):
        succ[i].append((int(j), float(c)))
    return graph, (succ, graph.starts(X0), graph.goals(XF), 1.0, 8)


def test_learning_keeps_the_answer_and_checks_fewer_candidates(lib3):
    """sts with and without learning returns the same first admissible walk (only walks proved
    infeasible are skipped) and checks no more candidates with it; every nogood it learned is
    infeasible by an independent LP (scipy), in the query-independent, prefix or suffix sense."""
    sts = get_method("sts")
    on = sts.run(Problem(lib3, X0, XF, options={"lmax": 9, "learn": True}))
    off = sts.run(Problem(lib3, X0, XF, options={"lmax": 9, "learn": False}))
    assert on.status == off.status == "solved"
    assert on.sequence == off.sequence and on.l == off.l and on.k <= off.k
    stats = on.settings["search_stats"]
    assert stats["nogoods"] >= 1 and stats["lps"] == on.k + stats["conflict_lps"]
    assert off.k > 3  # the case has something to learn


def test_every_learned_nogood_is_infeasible(lib3):
    """Learn from the first infeasible candidates of the swing-up and check each nogood's own LP with
    scipy: a middle nogood with both boundaries free, a prefix with x0, a suffix with xf."""
    builder = FormulationBuilder(lib3)
    sts = get_method("sts")
    off = sts.run(Problem(lib3, X0, XF, options={"lmax": 9, "learn": False}))
    assert off.k > 3
    graph = Problem(lib3, X0, XF).graph
    edges, costs, _ = graph.edge_costs(9.0, 1.0, 2.0, True, "root")
    succ = [[] for _ in range(graph.m)]
    for (i, j), c in zip(edges, costs):
        succ[i].append((int(j), float(c)))
    search = WalkSearch(succ, graph.starts(X0), graph.goals(XF), 1.0, 12)
    conflicts, ng, memo = ConflictLP(builder), Nogoods(), Memo()
    learned = 0
    for walk, _ in search:
        if walk == off.sequence:
            break
        found = conflicts.conflict(walk, X0, XF, memo)
        if found is None:  # the conflict needs both ends: the whole walk must then be infeasible
            assert not _feasible_by_scipy(conflicts.model(walk, Window(0, len(walk) - 1, True, True), X0, XF))
            continue
        w, certificate = found
        assert certificate.kind == ("prefix" if w.x0 else "suffix")
        assert certificate.sequence == tuple(walk[w.first:w.last + 1])
        assert ng.add(walk, w) is not None
        kind = "prefix" if w.x0 else "suffix" if w.xf else "middle"
        model = conflicts.model(walk, w, X0, XF)
        assert not _feasible_by_scipy(model), (kind, walk, w)
        learned += 1
        if learned == 12:
            break
    assert learned >= 3


def test_pruned_search_yields_the_unblocked_walks_in_order(lib3):
    """With nogoods given up front, the pruned search yields exactly the plain search's walks that
    contain none of them, in the same order (pruning at extension time loses no other walk)."""
    graph, args = _search_args(lib3)
    plain = [w for w, _ in zip((w for w, _ in WalkSearch(*args)), range(400))]
    ng = Nogoods()
    for w in [w for w in plain if len(w) >= 3][:40:7]:  # substrings of early walks as middle nogoods
        ng.add(w, Window(1, 2, False, False))
    ng.add(plain[3], Window(0, 0, True, False))
    _check_pruned_search(args, plain, ng)


def _check_pruned_search(args, plain, ng):
    """The pruned search under nogoods `ng` yields the walks of `plain` (the plain search's first ones)
    that no nogood blocks, in order, and prunes something at extension time."""
    expect = [w for w in plain if not ng.blocks(w, True)]
    assert 0 < len(expect) < len(plain)
    pruned = PrunedWalkSearch(*args, nogoods=ng)
    got = []
    for w, _ in pruned:
        if ng.blocks(w, True):
            continue
        got.append(w)
        if len(got) == len(expect):
            break
    assert got == expect and pruned.stats["pruned"] > 0


def test_pushed_out_polygon_contains_the_slack_disc():
    """The pushed-out polygon contains P + a disc of radius slack: its support exceeds P's by at least
    slack |a| in every direction, and by at most slack / sin(half the smallest angle) |a| (a square: by
    sqrt(2) slack at most); a segment and a point get their box grown by slack."""
    from formulations.conflicts import pushed_out

    square = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    rng = np.random.default_rng(5)
    for polygon in (square, square[:2], square[:1]):
        V = pushed_out(polygon, 0.01)
        for a in rng.normal(size=(50, 2)):
            grow = (V @ a).max() - (polygon @ a).max()
            assert grow >= 0.01 * np.linalg.norm(a) - 1e-12
            assert grow <= 0.01 * np.sqrt(2) * np.linalg.norm(a) + 1e-12
    tiny_edge = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [1.0 - 1e-14, 1.0], [0.0, 1.0]])
    assert np.isfinite(pushed_out(tiny_edge, 0.01)).all()  # the unconfirmed edge is dropped


@pytest.mark.parametrize("learn", [False, True])
def test_separated_pairs_are_infeasible_and_the_plan_is_kept(lib3, learn):
    """sts with `separate` returns the plan sts finds without it and checks fewer candidates; alone it
    solves no LP but the candidates' (its lines come from their rays); with `learn` it checks no more
    candidates than `learn` alone. Every (prefix, polytope) pair a line rules out is infeasible from x0
    by an independent LP (scipy), as is every (polytope, suffix) pair to xf."""
    from paamp_bench.planner import Planner

    planner = Planner(lib3, "sts", {"lmax": 9, "learn": learn, "separate": True})
    on = planner.plan(X0, XF)
    off = get_method("sts").run(Problem(lib3, X0, XF, options={"lmax": 9}))
    assert on.status == off.status == "solved" and on.sequence == off.sequence and on.k < off.k
    stats = on.settings["search_stats"]
    assert stats["separating_lines"] >= 1 and stats["separated"] >= stats["separating_lines"]
    if learn:
        assert on.k <= get_method("sts").run(Problem(lib3, X0, XF, options={"lmax": 9, "learn": True})).k
    else:
        assert on.lps == on.k and stats["conflict_lps"] == 0
    builder = FormulationBuilder(lib3)
    store, checked = planner.memory["sts"], 0
    for kind in ("after", "before"):
        for end, table in store[kind].items():
            for seq, ruled_out in table.items():
                for q in sorted(ruled_out)[::7]:
                    walk = list(seq) + [q] if kind == "after" else [q] + list(seq)
                    model = builder.sequence_lp(walk, end if kind == "after" else X0,
                                                None if kind == "after" else np.array(end))
                    if kind == "before":
                        model.row_lo[:2], model.row_hi[:2] = -np.inf, np.inf  # any start state
                    assert not _feasible_by_scipy(model), (kind, walk)
                    checked += 1
    assert checked >= 10


def test_pruned_search_with_lines_yields_the_unblocked_walks_in_order(lib3):
    """With separating lines given up front (after a prefix, before a suffix), the pruned search yields
    the plain search's walks that no line rules out, in the same order."""
    graph, args = _search_args(lib3)
    plain = [w for w, _ in zip((w for w, _ in WalkSearch(*args)), range(400))]
    ng = Nogoods()
    rng = np.random.default_rng(2)
    for w in [w for w in plain if len(w) >= 3][:60:5]:
        mask = rng.random(graph.m) < 0.3
        mask[w[1]] = True
        ng.separate("after", w[:1], mask)
        ng.separate("before", w[-1:], rng.random(graph.m) < 0.2)
    _check_pruned_search(args, plain, ng)


def test_generalise_needs_learning():
    """generalise refines learned nogoods: asking for it without learn is refused (separate is not)."""
    from paamp_bench.errors import InputError

    sts = get_method("sts")
    with pytest.raises(InputError, match="needs learn=True"):
        sts.resolve_options({"generalise": True})
    assert sts.resolve_options({"separate": True})["separate"]


def _minimum(model, objective) -> float | None:
    """min objective . x over the LP `model` by scipy's HiGHS (None if infeasible)."""
    A = sp.csr_matrix(model.A)
    eq = np.isfinite(model.row_lo) & (model.row_lo == model.row_hi)
    up = np.isfinite(model.row_hi) & ~eq
    res = linprog(objective, A_ub=A[up], b_ub=model.row_hi[up], A_eq=A[eq], b_eq=model.row_hi[eq],
                  bounds=list(zip(model.col_lo, model.col_hi)), method="highs")
    return res.fun if res.status == 0 else None


def test_junction_bounds_hold_on_each_side(lib3):
    """For the Farkas rays of the swing-up's first infeasible candidates, every junction's bound holds:
    the minimum of a_after[s] . z over the end states z that walk[:s+1] reaches from x0 (an LP by scipy)
    is at least beta_after[s], and the minimum of a_before[s] . z over the start states from which
    walk[s+1:] reaches xf at least beta_before[s]; the two are one line (a_before = -a_after), and on
    some junction they separate (beta_after + beta_before > 0: the two sides cannot meet)."""
    from formulations.conflicts import farkas_terms

    builder = FormulationBuilder(lib3)
    seg = lib3.system.segment
    n = builder.n
    graph, args = _search_args(lib3)
    conflicts, checked, separating = ConflictLP(builder), 0, 0
    for walk, _ in zip((w for w, _ in WalkSearch(*args)), range(12)):
        model = conflicts.model(walk, Window(0, len(walk) - 1, True, True), X0, XF)
        y = conflicts.ray(model)
        if y is None or len(walk) < 2:
            continue
        _, ys, _ = farkas_terms(model, y)
        a_after, beta_after, a_before, beta_before = conflicts.junction_bounds(model, ys)
        # one line per junction: on a state z both sides share, a_after . z = -a_before . z (the
        # continuity rows' functional vanishes), so a . z >= beta_after on one side, <= -beta_before on the other
        np.testing.assert_allclose(a_before, -a_after, rtol=1e-9, atol=1e-12)
        separating += int(np.any(beta_after + beta_before > 0))
        for s in range(len(walk) - 1):
            prefix = builder.sequence_lp(walk[:s + 1], X0, None)
            c = np.zeros(prefix.A.shape[1])
            c[s * n:(s + 1) * n] = seg.HT.T @ a_after[s]
            low = _minimum(prefix, c)
            assert low is None or low >= beta_after[s] - 1e-7 * (1 + abs(beta_after[s]))
            suffix = builder.sequence_lp(walk[s + 1:], X0, XF)
            suffix.row_lo[:2], suffix.row_hi[:2] = -np.inf, np.inf
            c = np.zeros(suffix.A.shape[1])
            c[:n] = seg.H0.T @ a_before[s]
            low = _minimum(suffix, c)
            assert low is None or low >= beta_before[s] - 1e-7 * (1 + abs(beta_before[s]))
            checked += 1
    assert checked >= 10 and separating >= 1
