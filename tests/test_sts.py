"""Sequence-then-solve on the committed libraries, and every registered method's smoke test."""

import itertools

import numpy as np
import pytest

from formulations import Problem, get_method
from paamp_bench.errors import InputError
from formulations.walks import WalkSearch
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


def _admissible(lib, sequence, x0, xf) -> bool:
    """Eq. (7) with pi fixed, assembled here from the library rows and solved by scipy's interior point
    (sts uses the builder's arrays and dual simplex): is there a plan along `sequence`?"""
    from scipy.optimize import linprog
    from scipy.linalg import block_diag

    seg = lib.system.segment
    n, l = lib.n, len(sequence)
    blocks = [lib.polytope(i) for i in sequence]
    A_ub = block_diag(*[A for A, _ in blocks])
    b_ub = np.concatenate([b for _, b in blocks])
    A_eq = np.zeros((2 * (l + 1), l * n))
    b_eq = np.zeros(2 * (l + 1))
    A_eq[0:2, 0:n] = seg.H0
    b_eq[0:2] = x0
    for s in range(l - 1):  # H(T) omega_s = H(0) omega_{s+1}
        A_eq[2 + 2 * s:4 + 2 * s, s * n:(s + 1) * n] = seg.HT
        A_eq[2 + 2 * s:4 + 2 * s, (s + 1) * n:(s + 2) * n] = -seg.H0
    A_eq[-2:, (l - 1) * n:] = seg.HT
    b_eq[-2:] = xf
    res = linprog(np.zeros(l * n), A_ub=A_ub, b_ub=b_ub, A_eq=A_eq, b_eq=b_eq, bounds=(None, None),
                  method="highs-ipm")
    assert res.status in (0, 2), res.message  # solved or proved infeasible, nothing else
    return res.status == 0


@pytest.mark.parametrize("sid,lmax", [(3, 9), (2, 9), (6, 300)])
def test_first_admissible_candidate_is_returned(libraries, sid, lmax):
    """Every candidate before the k-th is inadmissible: regenerate sts's candidate stream (the same graph,
    costs and walk search, from the settings the run reports) and check each with an independent LP."""
    lib = libraries[sid]
    r = get_method("sts").run(Problem(lib, X0, XF, options={"lmax": lmax}))
    assert r.status == "solved" and r.k >= 3
    opts = r.settings
    g = Problem(lib, X0, XF).graph
    edges, costs, _ = g.edge_costs(opts["lmax"], opts["lmin"], opts["kmax"], opts["prune"], opts["volume_scale"])
    succ = [[] for _ in range(g.m)]
    for (i, j), c in zip(edges, costs):
        succ[i].append((int(j), float(c)))
    search = WalkSearch(succ, g.starts(X0), g.goals(XF), opts["lmin"], opts["max_segments"])
    candidates = [walk for walk, _ in itertools.islice(search, r.k)]
    assert len(candidates) == r.k
    assert candidates[-1] == r.sequence  # the stream is the one sts popped
    assert _admissible(lib, candidates[-1], X0, XF)
    for walk in candidates[:-1]:
        assert not _admissible(lib, walk, X0, XF), walk


def test_uncovered_start_is_not_found(libraries):
    r = get_method("sts").run(Problem(libraries[8], [3.6, -7.5], XF))
    assert r.status == "not_found" and "not in X_0" in r.message


def test_max_candidates_respected(libraries):
    r = get_method("sts").run(Problem(libraries[1], X0, XF, max_candidates=5, options={"lmax": 1}))
    assert r.status == "not_found" and r.k == 5 and "max_candidates" in r.message


def test_time_limit_respected(libraries):
    """The loop stops at the time limit (how soon after it is a benchmark's question, not a test's)."""
    r = get_method("sts").run(Problem(libraries[1], X0, XF, time_limit=0.05, options={"lmax": 1}))
    assert r.status == "timeout" and "time limit 0.05 s reached" in r.message
    assert r.sequence == [] and r.omegas == []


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
