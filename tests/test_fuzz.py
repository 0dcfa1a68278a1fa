"""Property tests on random libraries with a planted feasible sequence (issue: trust)."""

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import handbuilt
from formulations import Problem, get_method


@st.composite
def planted(draw):
    """Random boxes around a random continuous plan (n = 3), plus random decoys.

    Numbers are dyadic (multiples of 1/8 and 1/64), so the boxes and states are exact in
    floating point: a shorter plan either reaches xf or misses it by at least 1/64, never by
    1e-7, where the solvers' feasibility tolerance (not the mathematics) would decide.
    """
    l = draw(st.integers(1, 4))
    c = [draw(st.integers(-8, 8)) / 8 for _ in range(l + 1)]  # |q| <= 3.5 stays in the domain
    c[0] = 0.0
    q = [0.0]
    for s in range(l):
        q.append(q[-1] + (c[s] + c[s + 1]) / 2)
    plan = [np.array([q[s], c[s], c[s + 1]]) for s in range(l)]
    boxes = []
    for w in plan:
        lo_w = draw(st.integers(1, 19)) / 64
        hi_w = draw(st.integers(1, 19)) / 64
        boxes.append((w - lo_w, w + hi_w))
    for _ in range(draw(st.integers(0, 4))):
        centre = np.array([draw(st.integers(-24, 24)) / 8, draw(st.integers(-16, 16)) / 8,
                           draw(st.integers(-16, 16)) / 8])
        half = draw(st.integers(3, 51)) / 64
        boxes.append((centre - half, centre + half))
    order = draw(st.permutations(range(len(boxes))))
    boxes = [boxes[i] for i in order]
    xf = [q[-1], c[-1]]
    return handbuilt.box_library(boxes), [0.0, 0.0], xf, l


@given(planted())
@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
def test_exact_methods_agree_and_every_answer_is_verified(case):
    lib, x0, xf, planted_l = case
    ls = {}
    for name in ("bigm-highs", "hull-highs", "bnb"):
        r = get_method(name).run(Problem(lib, x0, xf, graph_cache=False, time_limit=60,
                                         options={"max_horizon": planted_l}))
        assert r.status == "solved", (name, r.message)
        assert r.verification["ok"]
        ls[name] = r.l
    assert len(set(ls.values())) == 1 and ls["bnb"] <= planted_l
    s = get_method("sts").run(Problem(lib, x0, xf, graph_cache=False, options={"prune": False, "max_segments": 6}))
    assert s.status == "solved" and s.verification["ok"] and s.l >= ls["bnb"]


@given(planted(), st.floats(2.0, 3.0))
@settings(max_examples=10, deadline=None)
def test_unreachable_goals_are_never_reported_solved(case, shift):
    lib, x0, _, planted_l = case
    xf = [3.5, -shift * 2.5]  # far from every box's X_f
    for name in ("bigm-highs", "bnb", "sts"):
        r = get_method(name).run(Problem(lib, x0, xf, graph_cache=False, options={"max_horizon": 3}
                                         if name != "sts" else {"prune": False, "max_segments": 3}))
        assert r.status in ("infeasible", "not_found"), (name, r.status)
        assert r.message
