"""Reference samples of W_d (exact box rejection) and coverage measured on them."""

import numpy as np
import pytest

import paamp_bench.coverage as coverage_module
from paamp_bench.coverage import NEAR, coverage, load_reference, reference_sample
from paamp_bench.library import library_stats
from paamp_bench.systems import SYSTEMS, X0_DEFAULT, XF_DEFAULT


@pytest.mark.parametrize("region", ["all", "x0", "xf"])
def test_reference_points_are_in_w_d_and_in_their_region(region):
    s = SYSTEMS[8]
    pts, drawn = reference_sample(s, 300, region, seed=7, batch=200_000)
    assert pts.shape == (300, s.n) and drawn >= 300
    assert s.feasible(pts).all() and s.in_box(pts).all()
    if region == "x0":
        assert np.all(np.abs(pts[:, :2] - X0_DEFAULT) <= NEAR)
    if region == "xf":
        end = pts @ s.segment.HT.T
        assert np.all(np.abs(end - XF_DEFAULT) <= np.array(NEAR) + 1e-12)


@pytest.mark.parametrize("system_id", [1, 5, 8])
def test_cascade_filter_keeps_every_point_of_w_d_and_the_sample_unchanged(system_id, monkeypatch):
    """The per-time cascade is a necessary condition: it keeps every feasible box point, and the
    rejection sample is bit for bit the one the plain membership test draws."""
    s = SYSTEMS[system_id]
    rng = np.random.default_rng(system_id)
    pts = s.box_lower + (s.box_upper - s.box_lower) * rng.random((300_000, s.n))
    # and the committed reference points, all in W_d
    ref = load_reference(s)["all"][:200]
    kept = coverage_module._may_be_feasible(s, np.vstack([pts, ref]))
    feasible = s.feasible(np.vstack([pts, ref]))
    assert np.all(kept[feasible]) and feasible[-200:].all()
    assert kept[:-200].mean() < 0.2  # it does reject most of the box
    new = reference_sample(s, 40, "xf", seed=5, batch=100_000)
    monkeypatch.setattr(coverage_module, "_may_be_feasible", lambda _s, p: np.ones(len(p), dtype=bool))
    old = reference_sample(s, 40, "xf", seed=5, batch=100_000)
    assert np.array_equal(new[0], old[0]) and new[1] == old[1]


def test_reference_is_uniform_on_w_d():
    """The near-x0 share of the all-region sample equals the ratio of the two rejection rates."""
    s = SYSTEMS[8]
    ref = load_reference(s)
    near = np.all(np.abs(ref["all"][:, :2] - X0_DEFAULT) <= NEAR, axis=1).mean()
    box = s.box_upper - s.box_lower
    sub = np.minimum(s.box_upper[:2], np.asarray(X0_DEFAULT) + NEAR) - np.maximum(s.box_lower[:2],
                                                                                  np.asarray(X0_DEFAULT) - NEAR)
    # P(near | W_d) = P(W_d | near) P(near) / P(W_d), each estimated by its own rejection draw
    _, drawn_near = reference_sample(s, 2000, "x0", seed=11, batch=100_000)
    _, drawn_all = reference_sample(s, 2000, "all", seed=12, batch=100_000)
    expected = (2000 / drawn_near) * np.prod(sub / box[:2]) / (2000 / drawn_all)
    assert near == pytest.approx(expected, rel=0.25)


def test_coverage_agrees_with_an_independent_box_sample(libraries):
    lib = libraries[8]
    cov = coverage(lib, load_reference(lib.system))
    box = library_stats(lib, samples=600_000, seed=3).iloc[0]
    se = np.hypot(cov["coverage_of_W_d_se"], box["coverage_se"])
    assert abs(cov["coverage_of_W_d"] - box["coverage_of_W_d"]) < 4 * se
    assert 0 < cov["coverage_near_x0"] <= 1 and 0 < cov["coverage_near_xf"] <= 1
