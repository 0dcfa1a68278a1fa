"""The planner (paamp_bench/planner.py): what it keeps across queries is proved, and never changes an answer."""

import numpy as np
import pytest

from formulations import Problem
from formulations.conflicts import MARGIN, ConflictLP, Memo, Window, farkas_margin
from paamp_bench.builder import FormulationBuilder
from paamp_bench.errors import InputError
from formulations.walks import WalkSearch
from paamp_bench.harness import Cell, run_cell
from paamp_bench.library import default_library_path, load_library
from paamp_bench.planner import Planner, cold_and_warm
from paamp_bench.queries import load_query_set
from paamp_bench.records import Result
from paamp_bench.report import cell_table, table_replanning
from paamp_bench.runner import expand, run_grid
from test_conflicts import _feasible_by_scipy

X0, XF = np.array([0.0, 0.0]), np.array([np.pi, 0.0])
LEARN = {"lmax": 9, "learn": True, "generalise": True}


@pytest.fixture(scope="module")
def lib3():
    return load_library(default_library_path(3), 3)


def _certificates(lib, count: int):
    """(walk, window, certificate) of the first `count` conflicts of the swing-up's candidates."""
    graph = Problem(lib, X0, XF).graph
    edges, costs, _ = graph.edge_costs(9.0, 1.0, 2.0, True, "root")
    succ = [[] for _ in range(graph.m)]
    for (i, j), c in zip(edges, costs):
        succ[i].append((int(j), float(c)))
    conflicts, memo, out = ConflictLP(FormulationBuilder(lib)), Memo(), []
    for walk, _ in WalkSearch(succ, graph.starts(X0), graph.goals(XF), 1.0, 12):
        found = conflicts.conflict(walk, X0, XF, memo)
        if found is not None:
            out.append((walk, *found))
        if len(out) == count:
            break
    return conflicts, out


def test_boundary_certificates_are_exact_and_prove_other_boundary_states(lib3):
    """A prefix (suffix) certificate is the window's Farkas ray with x0 (xf) as a parameter: at its own
    boundary state its margin is the window LP's Farkas margin, and wherever it claims a margin >= MARGIN
    for another state z, the window's LP with z as x0 (xf) is infeasible by an independent LP (scipy)."""
    conflicts, found = _certificates(lib3, 10)
    assert len(found) == 10
    rng = np.random.default_rng(3)
    claims = 0
    for walk, window, cert in found:
        own = X0 if window.x0 else XF
        at_own = (cert.offset - np.dot(cert.slope, own)) / cert.scale
        ray = conflicts.ray(conflicts.model(walk, window, X0, XF))
        assert at_own == pytest.approx(farkas_margin(conflicts.model(walk, window, X0, XF), ray), rel=1e-9)
        assert at_own >= MARGIN
        for z in own + rng.normal(0, [0.3, 0.8], size=(6, 2)):
            if (cert.offset - np.dot(cert.slope, z)) / cert.scale >= MARGIN:
                claims += 1
                x0, xf = (z, XF) if window.x0 else (X0, z)
                assert not _feasible_by_scipy(conflicts.model(walk, window, x0, xf)), (walk, window, z)
    assert claims >= 10  # the certificates say something beyond their own query


def test_warm_planner_answers_as_cold_and_uses_what_it_kept(lib3):
    """Over the first 16 queries of system 3's set, a planner that keeps its nogoods returns the same
    status, l and sequence as one that forgets each query, recalls kept nogoods on later queries, and
    checks fewer candidates in total; the cold planner never recalls anything."""
    rows = cold_and_warm(lib3, "sts", LEARN, load_query_set(3)[:16], time_limit=20.0)
    assert all(r["same"] for r in rows)
    assert all(r["status_cold"] == "solved" for r in rows)
    assert sum(r["k_warm"] for r in rows) < sum(r["k_cold"] for r in rows)
    warm = Planner(lib3, "sts", LEARN)
    recalled = [warm.plan(q["x0"], q["xf"], time_limit=20.0).settings["search_stats"]["nogoods_recalled"]
                for q in load_query_set(3)[:6]]
    assert recalled[0] == 0 and max(recalled[1:]) > 0
    cold = warm.plan(X0, XF, remember=False)
    assert cold.settings["search_stats"]["nogoods_recalled"] == 0


def test_forget_returns_a_planner_to_cold(lib3):
    planner = Planner(lib3, "sts", LEARN)
    first = planner.plan(X0, XF)
    again = planner.plan(X0, XF)  # the same query: every prefix and suffix it proved is kept
    assert again.sequence == first.sequence and again.k <= first.k
    assert again.settings["search_stats"]["nogoods_recalled"] > 0
    planner.forget()
    assert planner.memory == {}
    cold = planner.plan(X0, XF)
    assert cold.k == first.k and cold.settings["search_stats"]["nogoods_recalled"] == 0


def test_a_memory_belongs_to_one_library(lib3):
    planner = Planner(lib3, "sts", LEARN)
    planner.plan(X0, XF)
    lib8 = load_library(default_library_path(8), 8)
    with pytest.raises(InputError, match="another library"):
        Problem(lib8, X0, XF, options=LEARN, memory=planner.memory).recall("sts")


def test_bnb_keeps_prefix_facts_per_start_state():
    """bnb's forward reachability of a prefix depends on x0 only: a warm planner asked the same x0
    again solves no prefix LP it solved before, and gives the same proved answer."""
    lib8 = load_library(default_library_path(8), 8)
    planner = Planner(lib8, "bnb", {"backward": 0})  # every prefix is then checked by its own LP
    first = planner.plan(X0, XF)
    second = planner.plan(X0, XF)
    assert first.status == second.status == "solved" and first.sequence == second.sequence
    assert first.settings["search_stats"]["prefix_lps"] > 0
    assert second.settings["search_stats"]["prefix_lps"] == 0
    cold = planner.plan(X0, XF, remember=False)
    assert cold.settings["search_stats"]["prefix_lps"] == first.settings["search_stats"]["prefix_lps"]


def test_replanning_cells_in_the_grid(tmp_path):
    """A warm grid entry is one cell per system whose keys are the query set's queries in order (one
    sequence digest, positions 0..N-1), run through one planner into one record per query; the cold
    entry's keys carry the same digest; keys outside a query set keep their old form."""
    grid = {"time_limit": {"*": 20}, "cells": [
        {"method": "sts", "systems": [8], "options": LEARN, "queries": {"first": 4}, "planner": "warm"},
        {"method": "sts", "systems": [8], "options": LEARN, "queries": {"first": 4}},
        {"method": "sts", "systems": [8], "options": {"lmax": 9}}]}
    cells = expand(grid)
    warm, cold, plain = cells
    assert len(warm.keys) == len(cold.keys) == 4
    assert [k.position for k in warm.keys] == [0, 1, 2, 3] and {k.planner for k in warm.keys} == {"warm"}
    assert {k.query_set for k in warm.keys} == {k.query_set for k in cold.keys} and warm.key.query_set
    assert {k.planner for k in cold.keys} == {"cold"}
    assert "query_set" not in plain.key.to_json() and plain.key.query_set == ""
    results, _ = run_cell(Cell(warm.key, 0, 0, queries=warm.keys[:2]))
    assert len(results) == 2 and Result.from_json(results[1]).settings["planner"]["queries_before"] == 1
    results, _ = run_cell(Cell(cold.key, 0, 1, queries=cold.keys[:2]))  # a fresh planner per query
    assert Result.from_json(results[1]).settings["planner"]["queries_before"] == 0
    out = tmp_path / "records"
    counts = run_grid(cells[:2], out, workers=1, progress=False)
    assert counts["ran"] == 2 and len(list(out.glob("*.json"))) == 8
    assert run_grid(cells[:2], out, workers=1, progress=False)["ran"] == 0  # done: every query recorded
    from paamp_bench.records import Results

    table = table_replanning(cell_table(Results.load(out).frame))
    assert len(table) == 1 and table.iloc[0]["queries"] == 4 and table.iloc[0]["same answer"] == "4/4"
