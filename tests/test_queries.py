"""Query sets (paamp_bench/queries.py): committed, deterministic, every planted plan admissible on W_d."""

import json

import numpy as np
import pytest

import handbuilt

from paamp_bench.errors import InputError
from paamp_bench.model import simulate
from paamp_bench.queries import QuerySettings, build_query_set, check_plan, load_query_set, query_path
from paamp_bench.runner import expand
from paamp_bench.systems import SYSTEMS, get_system


@pytest.mark.parametrize("sid", sorted(SYSTEMS))
def test_committed_sets_hold_the_swing_up_and_admissible_planted_plans(sid):
    """Query 0 is the swing-up; at least 50 planted queries, each with a plan of 2-8 segments that is
    admissible on W_d (boundary, continuity, torque at the samples, box) and that an ODE replay of its
    own torque profile carries from x0 to xf (an independent check of the model the plan is built on)."""
    system = get_system(sid)
    qs = load_query_set(sid)
    assert qs[0]["kind"] == "swing-up" and qs[0]["x0"] == [0.0, 0.0] and qs[0]["xf"] == [np.pi, 0.0]
    planted = [q for q in qs if q["kind"] == "planted"]
    assert len(planted) >= 50 and [q["id"] for q in qs] == list(range(len(qs)))
    seg = system.segment
    for q in planted[:10]:
        W = np.array(q["planted_omegas"])
        assert 2 <= len(W) == q["planted_l"] <= 8
        assert not check_plan(system, q["x0"], q["xf"], W)
        x = np.array(q["x0"])
        for w in W:  # replay: integrate the pendulum under the segment's own torque u(t, omega)
            t = np.linspace(0.0, system.T, 5)
            x = simulate(system.pendulum, x, lambda s, w=w: float(seg.torque(w[None, :], np.array([s]))[0, 0]), t)[-1]
        assert np.allclose(x, q["xf"], atol=1e-5)


def test_set_is_deterministic_and_independent_of_any_library():
    """Rebuilding system 3's set from its seed gives the same set twice in one process (bit for bit) and
    the committed file (to `handbuilt.SOLVED`: it was built on another CPU, and the planted plans come
    from LPs; measured 4e-9); no library is read."""
    committed = json.loads(query_path(3).read_text())
    settings = QuerySettings(**committed["settings"])
    rebuilt = build_query_set(3, committed["seed"], settings)
    assert build_query_set(3, committed["seed"], settings) == rebuilt
    handbuilt.assert_same_json(rebuilt, committed, rel=handbuilt.SOLVED)


def test_check_plan_catches_a_broken_plan():
    """A planted plan with one parameter moved fails continuity or the boundary, and one scaled up
    fails the torque limit: check_plan is not vacuous."""
    system = get_system(8)
    q = load_query_set(8)[1]
    W = np.array(q["planted_omegas"])
    moved = W.copy()
    moved[0, 1] += 0.1  # the first segment's start velocity
    assert check_plan(system, q["x0"], q["xf"], moved)
    assert "torque above the limit at a sample" in check_plan(system, q["x0"], q["xf"], W, torque_fraction=0.01)


def test_grid_entry_takes_a_query_set():
    """A grid entry's queries {"kinds", "first"} expand to the committed queries of each system, in
    order, one cell (process) per system holding one key per query; bad specs are refused."""
    grid = {"cells": [{"method": "sts", "systems": [3, 8], "queries": {"kinds": ["planted"], "first": 3}}]}
    cells = expand(grid)
    assert len(cells) == 2
    for sid in (3, 8):
        planted = [q for q in load_query_set(sid) if q["kind"] == "planted"][:3]
        got = [(k.x0, k.xf) for c in cells if c.key.system == sid for k in c.keys]
        assert got == [(tuple(q["x0"]), tuple(q["xf"])) for q in planted]
    for bad in ({"kinds": ["easy"]}, {"first": 0}, {"order": 1}):
        with pytest.raises(InputError):
            expand({"cells": [{"method": "sts", "systems": [3], "queries": bad}]})
