"""The GCS peers (formulations/gcs.py): the layered graph's pruning against brute force, known answers on the
hand-built libraries, agreement with bnb's proved minimal horizon on a committed library, and a clear error
record when the optional extras are absent (those tests run without them)."""

import itertools
import sys

import numpy as np
import pytest

import handbuilt
from formulations import Problem, get_method
from formulations.gcs import Layers
from paamp_bench.library import library_path, load_library

PEERS = ["gcs-drake", "gcs-gcsopt", "gcs-gcsopt-milp"]
NEEDS = handbuilt.PEER_MODULES


def problem(case, **kw):
    lib, x0, xf = case()
    return Problem(lib, x0, xf, graph_cache=False, time_limit=kw.pop("time_limit", 60), **kw)


@pytest.mark.parametrize("seed", range(5))
def test_layers_keep_exactly_the_vertices_of_short_start_to_goal_walks(seed):
    rng = np.random.default_rng(seed)
    m, L = 6, 4
    adj = rng.random((m, m)) < 0.3
    starts, goals = rng.random(m) < 0.3, rng.random(m) < 0.3
    on_walk = np.zeros((L, m), dtype=bool)
    for length in range(1, L + 1):
        for walk in itertools.product(range(m), repeat=length):
            if starts[walk[0]] and goals[walk[-1]] and all(adj[a, b] for a, b in zip(walk[:-1], walk[1:])):
                on_walk[np.arange(length), list(walk)] = True
    layers = Layers.build(adj, starts, goals, L)
    assert np.array_equal(layers.kept, on_walk)
    assert layers.empty == (not on_walk.any())


@pytest.mark.parametrize("name", PEERS)
def test_a_missing_extra_is_an_error_record_that_names_it(name, monkeypatch):
    for module in ("pydrake", "pydrake.geometry.optimization", "pydrake.solvers", "gcsopt"):
        monkeypatch.setitem(sys.modules, module, None)  # import of a None entry raises ImportError
    r = get_method(name).run(problem(handbuilt.two_step))
    assert r.status == "error" and "paamp-bench[peers]" in r.message, r.message


@pytest.mark.parametrize("name", PEERS)
def test_peers_find_the_only_plan_which_revisits_a_polytope(name):
    """loop_needed's one plan is START LOOP LOOP GOAL3: only a layered graph (not the mode graph itself, where a
    path visits a vertex once) can represent it."""
    pytest.importorskip(NEEDS[name])
    r = get_method(name).run(problem(handbuilt.loop_needed, options={"max_horizon": 6}))
    assert r.status == "solved" and r.verification["ok"], r.message
    assert r.sequence == [0, 1, 1, 2] and r.l == 4
    assert r.settings["search_stats"]["lower_bound"] <= 4
    assert [h["l"] for h in r.per_horizon] == [1, 2, 3, 4]


def test_the_exact_milp_proves_that_three_segments_do_not_suffice():
    pytest.importorskip("gcsopt")
    r = get_method("gcs-gcsopt-milp").run(problem(handbuilt.loop_needed, options={"max_horizon": 3}))
    assert r.status == "infeasible" and "at most 3" in r.message, r.message


@pytest.mark.parametrize("name", ["gcs-drake", "gcs-gcsopt-milp"])
def test_peers_agree_with_bnb_on_a_committed_library(name):
    pytest.importorskip(NEEDS[name])
    lib = load_library(library_path(8, "first-50"))
    x0, xf = np.zeros(2), np.array([np.pi, 0.0])
    bnb = get_method("bnb").run(Problem(lib, x0, xf))
    r = get_method(name).run(Problem(lib, x0, xf, options={"max_horizon": bnb.l}))
    assert bnb.status == "solved" and r.status == "solved" and r.verification["ok"], r.message
    assert r.l == bnb.l  # the rounded path happens to be minimal here; the MILP must be
    assert r.settings["search_stats"]["lower_bound"] <= bnb.l
    assert r.model_size["vertices"] > 2 and r.model_size["edges"] > 0


def _stopped_solve(raises: bool):
    """gcsopt's conic solve as it ends when Clarabel stops at its time limit: cvxpy's status user_limit is set
    first, then (in gcsopt 0.1.5) the read-back of the stopped iterate may raise."""
    def solve_shortest_path(self, *args, **kwargs):
        self.status = "user_limit"
        if raises:
            raise ValueError("all the input arrays must have same number of dimensions")
    return solve_shortest_path


@pytest.mark.parametrize("raises", [True, False])
def test_a_gcsopt_solve_stopped_at_its_time_limit_is_a_timeout_not_an_error(raises, monkeypatch):
    pytest.importorskip("gcsopt")
    from gcsopt.graphs import GraphOfConicSets

    monkeypatch.setattr(GraphOfConicSets, "solve_shortest_path", _stopped_solve(raises))
    r = get_method("gcs-gcsopt").run(problem(handbuilt.loop_needed, options={"max_horizon": 6}))
    assert r.status == "timeout" and "user_limit" in r.message, r.message
    assert r.per_horizon[-1]["status"] == "timeout" and not r.sequence


def test_a_gcsopt_value_error_that_is_not_a_stop_stays_an_error(monkeypatch):
    pytest.importorskip("gcsopt")
    from gcsopt.graphs import GraphOfConicSets

    def broken(self, *args, **kwargs):
        self.status = "optimal"
        raise ValueError("a genuine fault")

    monkeypatch.setattr(GraphOfConicSets, "solve_shortest_path", broken)
    r = get_method("gcs-gcsopt").run(problem(handbuilt.loop_needed, options={"max_horizon": 6}))
    assert r.status == "error" and "a genuine fault" in r.message, r.message


def test_gcsopt_rounding_stops_at_the_budget(monkeypatch):
    """With the horizon's budget spent before the first restriction, the rounding solves none, and the horizon
    where the relaxation is feasible (L = 4 on loop_needed) ends the sweep as a timeout with its lower bound."""
    pytest.importorskip("gcsopt")
    from formulations.gcs import GcsoptRelaxation

    spent = GcsoptRelaxation._round
    monkeypatch.setattr(GcsoptRelaxation, "_round",
                        lambda self, graph, source, target, opts, deadline: spent(self, graph, source, target,
                                                                                  opts, deadline=0.0))
    r = get_method("gcs-gcsopt").run(problem(handbuilt.loop_needed, options={"max_horizon": 6}))
    assert r.status == "timeout" and "rounding" in r.message, r.message
    assert [h["status"] for h in r.per_horizon] == ["infeasible"] * 3 + ["timeout"]
    assert r.per_horizon[-1]["lower_bound"] == 4
