"""Every method on hand-built libraries with known answers; agreement between methods; bad input."""

import numpy as np
import pytest

import handbuilt
from formulations import REGISTRY, Problem, get_method
from paamp_bench.builder import FormulationBuilder
from paamp_bench.errors import InputError

EXACT = ["bigm-highs", "hull-highs", "bigm-graph-highs", "hull-graph-highs", "bigm-scip", "hull-scip",
         "bigm-ortools-highs", "gdp-bigm-highs", "gdp-hull-highs", "bnb"]


def problem(case, **kw):
    lib, x0, xf = case()
    return Problem(lib, x0, xf, graph_cache=False, time_limit=kw.pop("time_limit", 60), **kw)


@pytest.mark.parametrize("name", sorted(REGISTRY))
def test_every_registered_method_smoke(name):
    """benchopt-style: one parametrised test over the registry, on a library where l = 2 is the answer."""
    opts = {"prune": False} if name == "sts" else {}
    r = get_method(name).run(problem(handbuilt.two_step, options=opts))
    assert r.status == "solved", r.message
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
                opts = {"graph": graph, "prefix": prefix, "relax": relax, "distance": graph}
                r = get_method("bnb").run(problem(handbuilt.loop_needed, options=opts))
                assert r.status == "solved" and r.l == 4, opts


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
    """Per-row M: every polytope's row holds with slack M over the union's box, and M is not a global constant."""
    fb = FormulationBuilder(libraries[8])
    lo, hi = fb.union_box
    rng = np.random.default_rng(0)
    pts = lo + (hi - lo) * rng.random((2000, len(lo)))
    lhs = pts @ libraries[8].A.T - libraries[8].b
    assert np.all(lhs <= fb.big_m[None, :] + 1e-9)
    assert fb.big_m.std() > 0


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
    r = get_method("bigm-highs").run(Problem(libraries[1], [0, 0], [np.pi, 0], time_limit=2))
    assert r.status == "timeout" and "infeasible proved for l <=" in r.message
    assert r.t_solve_ms < 2000 + 1500


@pytest.mark.parametrize("name,opts,needle", [("bnb", {"nope": 1}, "unknown bnb option"),
                                              ("bigm-highs", {"max_horizon": 0}, "max_horizon"),
                                              ("bigm-highs", {"max_horizon": 2.5}, "max_horizon")])
def test_bad_method_options(name, opts, needle):
    with pytest.raises(InputError, match=needle):
        get_method(name).run(problem(handbuilt.two_step, options=opts))
