"""The fixed-sequence LP in junction coordinates (`FormulationBuilder.junction_lp`, `SequenceLP`) against the
full model of eq. (7) with pi fixed (`FormulationBuilder.sequence_lp`): same answers, and every plan it
returns satisfies the full model's rows and bounds."""

import numpy as np
import pytest

from formulations import Problem
from paamp_bench.builder import FormulationBuilder, SequenceLP
from paamp_bench.model import SegmentModel
from paamp_bench.systems import System

from handbuilt import box_library

X0, XF = np.array([0.0, 0.0]), np.array([np.pi, 0.0])


def full_violation(builder: FormulationBuilder, sequence, x0, xf, omegas: np.ndarray) -> float:
    """The largest violation of the full model's rows (boundary, continuity, polytopes) and column bounds."""
    m = builder.sequence_lp(sequence, x0, xf)
    w = np.asarray(omegas, dtype=float).ravel()
    Aw = m.A @ w
    return float(max((Aw - m.row_hi).max(), (m.row_lo - Aw).max(), (w - m.col_hi).max(), (m.col_lo - w).max()))


@pytest.mark.parametrize("n", [4, 5, 6, 7, 8])
def test_junction_map_inverts_the_state_maps(n, rng):
    """omega = K^-1 [H(0) omega; H(T) omega; omega_2..omega_{n-3}] for random omegas."""
    seg = SegmentModel(n, 0.7, 11)
    lib = box_library([(-np.ones(n), np.ones(n))], System(0, n, 0.7, 1e6))
    K_inv = FormulationBuilder(lib).junction_map
    for w in rng.normal(size=(20, n)):
        local = np.concatenate([seg.H0 @ w, seg.HT @ w, w[2:n - 2]])
        np.testing.assert_allclose(K_inv @ local, w, rtol=0, atol=1e-12)


def random_walks(problem: Problem, count: int, rng) -> list[list[int]]:
    """Walks of 1 to 6 segments along the mode graph's edges from the polytopes whose X_0 holds x0."""
    graph = problem.graph
    succ = [[] for _ in range(graph.m)]
    for i, j in graph.edges:
        succ[int(i)].append(int(j))
    starts = graph.starts(problem.x0)
    walks = []
    while len(walks) < count:
        walk = [int(rng.choice(starts))]
        for _ in range(int(rng.integers(0, 6))):
            if not succ[walk[-1]]:
                break
            walk.append(int(rng.choice(succ[walk[-1]])))
        walks.append(walk)
    return walks


@pytest.mark.parametrize("sid", [1, 5, 8])
def test_junction_form_agrees_with_the_full_model(libraries, sid, rng):
    """On random walks of the mode graph, with a free end (forward reachability) and with goals: the end
    state of a reachable walk (feasible by construction), and that state moved by 0.5 in q: both forms
    give the same answer, and each plan the junction form returns meets the full model's rows to 1e-7."""
    lib = libraries[sid]
    builder = FormulationBuilder(lib)
    junction, full = SequenceLP(builder), SequenceLP(builder, form="full")
    seg = lib.system.segment
    counts = {True: 0, False: 0}
    for walk in random_walks(Problem(lib, X0, XF), 60, rng):
        ok, W = junction.solve(walk, X0, None)
        assert ok == full.solve(walk, X0, None)[0]
        counts[ok] += 1
        if not ok:
            continue
        assert full_violation(builder, walk, X0, None, W) <= 1e-7
        end = seg.HT @ W[-1]
        for xf in (end, end + np.array([0.5, 0.0])):
            ok_f, W_f = junction.solve(walk, X0, xf)
            assert ok_f == full.solve(walk, X0, xf)[0]
            counts[ok_f] += 1
            if ok_f:
                assert full_violation(builder, walk, X0, xf, W_f) <= 1e-7
    assert counts[True] >= 20 and counts[False] >= 10, counts


def test_a_polytope_outside_the_domain_box_gets_the_box_rows():
    """The full form bounds the omegas by the domain box (columns); the junction form has no column
    bounds, so a polytope that leaves the box carries the box as rows: a start velocity of 8.5 rad/s
    (c_max = 8) lies in the polytope but not in the box, and both forms refuse it, while 7.5 is taken."""
    system = System(0, 5, 1.0, 1e6)
    inside = (-np.full(5, 1.0), np.full(5, 1.0))
    wide = (np.array([-1.0, 7.0, 7.0, 7.0, 7.0]), np.array([1.0, 9.0, 9.0, 9.0, 9.0]))
    lib = box_library([inside, wide], system)
    builder = FormulationBuilder(lib)
    blocks = builder._junction_blocks
    assert len(blocks[0]["b"]) == 10 and len(blocks[1]["b"]) == 20
    junction, full = SequenceLP(builder), SequenceLP(builder, form="full")
    for c0, want in ((8.5, False), (7.5, True)):
        x0 = np.array([0.0, c0])
        assert junction.solve([1], x0, None)[0] is want
        assert full.solve([1], x0, None)[0] is want


def test_a_segment_with_no_free_parameter_is_decided_by_its_rows():
    """n = 4: one segment from x0 to xf has no unknown in junction coordinates; the rows decide, and the
    omega returned is the one segment between the two states."""
    system = System(0, 4, 1.0, 1e6)
    lib = box_library([(-np.full(4, 2.0), np.full(4, 2.0))], system)
    builder = FormulationBuilder(lib)
    lp = SequenceLP(builder)
    seg = system.segment
    x0, xf = np.array([0.0, 1.0]), np.array([1.0, 1.0])
    ok, W = lp.solve([0], x0, xf)
    assert ok
    np.testing.assert_allclose(seg.H0 @ W[0], x0, atol=1e-12)
    np.testing.assert_allclose(seg.HT @ W[0], xf, atol=1e-12)
    assert lp.solve([0], x0, np.array([9.0, 1.0]))[0] is False  # needs |c| > 2
    assert SequenceLP(builder, form="full").solve([0], x0, np.array([9.0, 1.0]))[0] is False


def test_n3_falls_back_to_the_full_form():
    lib = box_library([(-np.ones(3), np.ones(3))])
    assert SequenceLP(FormulationBuilder(lib)).form == "full"
