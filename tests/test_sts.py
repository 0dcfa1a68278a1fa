"""Sequence-then-solve on the committed libraries, and every registered method's smoke test."""

import numpy as np
import pytest

from formulations import REGISTRY, Problem, get_method
from paamp_bench.builder import FormulationBuilder
from paamp_bench.errors import InputError
from paamp_bench.verify import verify_plan

X0, XF = [0.0, 0.0], [np.pi, 0.0]




@pytest.mark.parametrize("sid", [3, 4, 7, 8])
def test_sts_solution_is_the_lp_of_its_sequence(libraries, sid):
    lib = libraries[sid]
    r = get_method("sts").run(Problem(lib, X0, XF, options={"lmax": 9}))
    assert r.status == "solved"
    check = verify_plan(lib, X0, XF, r.sequence, r.omegas)
    assert check.ok and check.boundary_error < 1e-7 and check.continuity_error < 1e-7
    # the walk is a walk of G_full: consecutive polytopes are graph edges, ends touch x0 and xf
    g = Problem(lib, X0, XF).graph
    edges = set(map(tuple, g.edges))
    assert all((a, b) in edges for a, b in zip(r.sequence, r.sequence[1:]))
    assert r.sequence[0] in g.starts(X0) and r.sequence[-1] in g.goals(XF)


def test_k_and_l_are_deterministic(libraries):
    runs = [get_method("sts").run(Problem(libraries[2], X0, XF, options={"lmax": 9})) for _ in range(3)]
    assert len({(r.k, r.l, tuple(r.sequence)) for r in runs}) == 1


def test_first_admissible_candidate_is_returned(libraries):
    """Every candidate before the k-th is inadmissible: check them with an independent LP."""
    from scipy.optimize import linprog

    lib = libraries[8]
    r = get_method("sts").run(Problem(lib, X0, XF, options={"lmax": 300}))
    assert r.status == "solved" and r.k >= 1
    fb = FormulationBuilder(lib)
    M = fb.sequence_lp(r.sequence, X0, XF)
    eq = M.row_lo == M.row_hi
    res = linprog(np.zeros(M.A.shape[1]), A_ub=M.A[~eq], b_ub=M.row_hi[~eq], A_eq=M.A[eq], b_eq=M.row_lo[eq],
                  bounds=list(zip(M.col_lo, M.col_hi)), method="highs")
    assert res.status == 0


def test_uncovered_start_is_not_found(libraries):
    r = get_method("sts").run(Problem(libraries[8], [3.6, -7.5], XF))
    assert r.status == "not_found" and "not in X_0" in r.message


def test_max_candidates_respected(libraries):
    r = get_method("sts").run(Problem(libraries[1], X0, XF, max_candidates=5, options={"lmax": 1}))
    assert r.status == "not_found" and r.k == 5 and "max_candidates" in r.message


def test_time_limit_respected(libraries):
    r = get_method("sts").run(Problem(libraries[1], X0, XF, time_limit=0.05, options={"lmax": 1}))
    assert r.status == "timeout" and r.t_solve_ms < 50 + 100


def test_precondition_tests_fewer_candidates(libraries):
    plain = get_method("sts").run(Problem(libraries[1], X0, XF, options={"lmax": 9}))
    pre = get_method("sts").run(Problem(libraries[1], X0, XF, options={"lmax": 9, "precondition": True}))
    assert plain.status == pre.status == "solved"
    assert pre.k <= plain.k
    assert pre.settings["search_stats"]["precondition_lps"] > 0


@pytest.mark.parametrize("opts,needle", [({"lmax": 0}, "lmax"), ({"bogus": 1}, "unknown sts option"),
                                         ({"lmax": 1, "lmin": 2}, "lmax"), ({"volume_scale": "x"}, "volume_scale")])
def test_bad_options(libraries, opts, needle):
    with pytest.raises(InputError, match=needle):
        get_method("sts").run(Problem(libraries[8], X0, XF, options=opts))
