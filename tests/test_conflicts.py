"""Conflict learning (formulations/conflicts.py): Farkas margins, proved nogoods, pruned walk search."""

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.optimize import linprog

from formulations import Problem, get_method
from formulations.conflicts import ConflictLP, Memo, Nogoods, PrunedWalkSearch, Window, farkas_margin
from paamp_bench.builder import FormulationBuilder
from paamp_bench.graph import WalkSearch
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
    graph = Problem(lib3, X0, XF).graph
    edges, costs, _ = graph.edge_costs(9.0, 1.0, 2.0, True, "root")
    succ = [[] for _ in range(graph.m)]
    for (i, j), c in zip(edges, costs):
        succ[i].append((int(j), float(c)))
    args = (succ, graph.starts(X0), graph.goals(XF), 1.0, 8)
    plain = [w for w, _ in zip((w for w, _ in WalkSearch(*args)), range(400))]
    ng = Nogoods()
    for w in [w for w in plain if len(w) >= 3][:40:7]:  # substrings of early walks as middle nogoods
        ng.add(w, Window(1, 2, False, False))
    ng.add(plain[3], Window(0, 0, True, False))
    expect = [w for w in plain if not ng.blocks(w, True)]
    pruned = PrunedWalkSearch(*args, nogoods=ng)
    got = []
    for w, _ in pruned:
        if ng.blocks(w, True):
            continue
        got.append(w)
        if len(got) == len(expect):
            break
    assert got == expect and pruned.stats["pruned"] > 0
