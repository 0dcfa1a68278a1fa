"""The first-plan track and the layered model: bnb-any, layered-any/min-highs, direct transcription.

Known answers on the hand-built libraries, the layered model's rows against fixed plans, agreement
with bnb's proved minimal horizon, and the library-free verifier.
"""

import numpy as np
import pytest

import handbuilt
from formulations import REGISTRY, Problem, get_method
from formulations.base import FIRST_PLAN, MINIMAL_HORIZON, TRACKS, Formulation, register
from paamp_bench.errors import InputError
from paamp_bench.lp import new_highs, pass_arrays
from paamp_bench.records import Result
from paamp_bench.verify import verify_plan

FIRST = ["sts", "bnb-any", "layered-any-highs"]


def problem(case, **kw):
    lib, x0, xf = case()
    return Problem(lib, x0, xf, graph_cache=False, time_limit=kw.pop("time_limit", 60), **kw)


def test_every_method_declares_its_track_and_records_it():
    assert {REGISTRY[m].track for m in REGISTRY} == set(TRACKS)
    assert REGISTRY["sts"].track == REGISTRY["bnb-any"].track == REGISTRY["direct"].track == FIRST_PLAN
    assert REGISTRY["bnb"].track == REGISTRY["layered-min-highs"].track == MINIMAL_HORIZON
    r = get_method("bnb-any").run(problem(handbuilt.two_step))
    assert r.to_json()["track"] == FIRST_PLAN

    class Odd(Formulation):
        name, track = "odd-track", "fastest"

        def solve(self, problem):
            return None

    with pytest.raises(TypeError, match="track"):
        register(Odd)


@pytest.mark.parametrize("name", FIRST)
def test_first_plan_methods_find_the_only_plan(name):
    """loop_needed has one plan, START LOOP LOOP GOAL3: a first-plan method must return exactly it."""
    opts = {"prune": False} if name == "sts" else {"max_horizon": 6}
    r = get_method(name).run(problem(handbuilt.loop_needed, options=opts))
    assert r.status == "solved" and r.verification["ok"], r.message
    assert r.sequence == [0, 1, 1, 2] and r.l == 4


@pytest.mark.parametrize("name", ["bnb-any", "layered-any-highs", "layered-min-highs"])
def test_a_bound_below_the_only_plan_is_proved_infeasible(name):
    """At most 3 segments: no plan, and both exhaustive methods must prove it (not time out)."""
    r = get_method(name).run(problem(handbuilt.loop_needed, options={"max_horizon": 3}))
    assert r.status == "infeasible" and "at most 3" in r.message, r.message


def test_layered_min_proves_the_minimal_horizon_of_the_loop():
    r = get_method("layered-min-highs").run(problem(handbuilt.loop_needed, options={"max_horizon": 7}))
    assert r.status == "solved" and r.l == 4 and r.objective == 4 and r.sequence == [0, 1, 1, 2]


def _fixed(model, sequence, used: int):
    """Bounds of the layered model with the first `used` layers fixed to `sequence` and the rest ended."""
    lo, hi = model.col_lo.copy(), model.col_hi.copy()
    for s in range(model.z_cols.shape[0]):
        lo[model.z_cols[s]] = hi[model.z_cols[s]] = 0.0
        ended = float(s >= used)
        lo[model.stop_cols[s]] = hi[model.stop_cols[s]] = ended
        if s < used:
            lo[model.z_cols[s][sequence[s]]] = hi[model.z_cols[s][sequence[s]]] = 1.0
    return lo, hi


def _lp(model, lo, hi):
    h = new_highs()
    pass_arrays(h, model.c, model.A, model.row_lo, model.row_hi, lo, hi)
    h.run()
    return h.modelStatusToString(h.getModelStatus()), np.asarray(h.getSolution().col_value)


@pytest.mark.parametrize("sid", [8])
def test_layered_rows_hold_bnbs_plan_and_nothing_shorter(libraries, sid):
    """bnb's proved plan of l* segments, embedded in l* + 2 layers with the last two ended, is feasible
    and its omegas verify; the same model with one layer fewer used is infeasible as a MILP (bnb proved
    no plan of l* - 1 segments), so the ended disjunct neither loses plans nor invents them."""
    lib = libraries[sid]
    x0, xf = np.array([0.0, 0.0]), np.array([np.pi, 0.0])
    b = get_method("bnb").run(Problem(lib, x0, xf, time_limit=120))
    assert b.status == "solved"
    L = b.l + 2
    fb = get_method("layered-min-highs").compiled(lib)
    model = fb.milp(L, x0, xf, "bigm", predecessors=None, objective="segments", free_end=True)
    status, x = _lp(model, *_fixed(model, b.sequence, b.l))
    assert status == "Optimal"
    W = x[model.omega_cols[:b.l]]
    assert verify_plan(lib, x0, xf, b.sequence, W).ok
    assert np.allclose(W[-1] @ lib.system.segment.HT.T, xf, atol=1e-6)
    # at most l* - 1 used layers: e_{l*} = 1 forced, everything else free (a MILP)
    h = new_highs()
    h.setOptionValue("time_limit", 60.0)
    lo = model.col_lo.copy()
    lo[model.stop_cols[b.l - 1]] = 1.0
    pass_arrays(h, model.c, model.A, model.row_lo, model.row_hi, lo, model.col_hi, model.integrality)
    h.run()
    assert h.modelStatusToString(h.getModelStatus()) == "Infeasible"


def test_ended_layers_start_at_the_goal(libraries):
    """An ended layer's start is forced to xf: ending after one segment that does not reach xf is
    infeasible even though the ended layers carry no polytope rows."""
    lib = libraries[8]
    x0, xf = np.array([0.0, 0.0]), np.array([np.pi, 0.0])
    fb = get_method("layered-min-highs").compiled(lib)
    model = fb.milp(3, x0, xf, "bigm", objective="feasibility", free_end=True)
    lo = model.col_lo.copy()
    lo[model.stop_cols[1:]] = 1.0  # only the first layer used: one segment cannot swing up
    h = new_highs()
    pass_arrays(h, model.c, model.A, model.row_lo, model.row_hi, lo, model.col_hi, model.integrality)
    h.run()
    assert h.modelStatusToString(h.getModelStatus()) == "Infeasible"


def test_bnb_any_is_never_shorter_than_the_proved_minimum(libraries):
    lib = libraries[3]
    p = dict(x0=[0.0, 0.0], xf=[np.pi, 0.0], time_limit=60)
    a = get_method("bnb-any").run(Problem(lib, **p))
    b = get_method("bnb").run(Problem(lib, **p))
    assert a.status == b.status == "solved" and a.verification["ok"]
    assert b.l <= a.l <= 12


def test_direct_transcription_plans_on_wd_and_states_its_success_rate(libraries):
    lib = libraries[8]
    r = get_method("direct").run(Problem(lib, [0.0, 0.0], [np.pi, 0.0], options={"starts": 10}, time_limit=60))
    assert r.status == "solved" and r.track == FIRST_PLAN and r.sequence == []
    assert r.verification["ok"] and r.verification["max_sample_torque"] <= lib.system.u_max + 1e-6
    st = r.settings["search_stats"]
    assert st["starts_at_answer"] == 10 and 1 <= st["successes"] <= 10
    assert st["success_rate"] == pytest.approx(st["successes"] / 10)
    assert r.l == len(r.omegas) and r.per_horizon[-1]["status"] == "feasible"
    # the solution JSON keeps the plan: segments with polytope null, read back unchanged
    data = r.to_json()
    assert [seg["polytope"] for seg in data["segments"]] == [None] * r.l
    back = Result.from_json(data)
    assert back.sequence == [] and np.allclose(back.omegas, r.omegas)


def test_direct_at_a_fixed_horizon_tries_that_horizon_only(libraries):
    """min_horizon = max_horizon = l (the horizon family): direct tries l alone, with the starts the sweep
    uses at l (seeded by seed, system and l), so it finds the sweep's plan at the sweep's l; at l = 5 its plan
    has 5 segments and verifies; at l = 2, below the proved minimal horizon 3, no start converges and the
    answer is not_found, not a proof; min > max is refused."""
    lib = libraries[8]
    run = lambda **o: get_method("direct").run(Problem(lib, [0.0, 0.0], [np.pi, 0.0],  # noqa: E731
                                                       options={"starts": 10, **o}, time_limit=60))
    sweep = run()
    assert sweep.status == "solved" and [h["l"] for h in sweep.per_horizon] == list(range(1, sweep.l + 1))
    fixed = run(min_horizon=sweep.l, max_horizon=sweep.l)
    assert fixed.status == "solved" and [h["l"] for h in fixed.per_horizon] == [sweep.l]
    np.testing.assert_allclose(fixed.omegas, sweep.omegas)
    five = run(min_horizon=5, max_horizon=5)
    assert five.status == "solved" and five.l == len(five.omegas) == 5 and five.verification["ok"]
    two = run(min_horizon=2, max_horizon=2)
    assert two.status == "not_found" and "for l = 2 " in two.message and not two.omegas
    with pytest.raises(InputError, match="min_horizon"):
        run(min_horizon=4, max_horizon=3)


def test_library_free_verifier_checks_torque_and_box(libraries):
    """A plan with no sequence is checked on W_d: the direct plan passes, the same plan slowed into a
    torque violation or moved out of the domain box fails, and the failure names the reason."""
    lib = libraries[8]
    r = get_method("direct").run(Problem(lib, [0.0, 0.0], [np.pi, 0.0], options={"starts": 10}))
    W = np.asarray(r.omegas)
    assert verify_plan(lib, r.x0, r.xf, None, W).ok
    bad = W.copy()
    bad[0, 2:] += 5.0  # a large acceleration: the torque limit breaks
    v = verify_plan(lib, r.x0, r.xf, None, bad)
    assert not v.ok and any("sample torque" in f for f in v.failures)
    out = W.copy()
    out[:, 1:] += 2 * lib.system.c_max  # velocities beyond the box
    v = verify_plan(lib, r.x0, r.xf, None, out)
    assert any("domain box" in f for f in v.failures)


@pytest.mark.parametrize("name", ["bigm-graph-highs", "hull-highs", "bnb", "external"])
def test_a_fixed_horizon_answers_for_that_horizon_only(name):
    """min_horizon = max_horizon = l solves one horizon (the horizon family): loop_needed's only plan has
    4 segments, so l = 3 and l = 5 are proved infeasible and l = 4 finds it; min > max is refused."""
    answers = {}
    for l in (3, 4, 5):
        r = get_method(name).run(problem(handbuilt.loop_needed, options={"min_horizon": l, "max_horizon": l}))
        answers[l] = (r.status, r.l, [h["l"] for h in r.per_horizon])
    assert answers == {3: ("infeasible", None, [3]), 4: ("solved", 4, [4]), 5: ("infeasible", None, [5])}
    r = get_method(name).run(problem(handbuilt.loop_needed, options={"min_horizon": 5, "max_horizon": 5}))
    assert "l = 5" in r.message
    with pytest.raises(InputError, match="min_horizon"):
        get_method(name).run(problem(handbuilt.loop_needed, options={"min_horizon": 6, "max_horizon": 5}))
