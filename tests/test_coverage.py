"""Reference samples of W_d (exact rejection from the box or the curvature parallelepiped) and coverage measured on them."""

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


def test_committed_reference_is_redrawn_bit_for_bit_by_parallel_batches_of_any_size():
    """The committed reference sample (drawn by one process in batches of 10^6) is the first points of
    its stream: two processes drawing batches of 50 000 by PCG64's `advance` give the same points, bit
    for bit, as one process with the same small batches."""
    from paamp_bench.coverage import REFERENCE_SEED

    s = SYSTEMS[3]
    committed = load_reference(s)["all"][:300]
    one = reference_sample(s, 300, "all", seed=REFERENCE_SEED, batch=50_000)
    two = reference_sample(s, 300, "all", seed=REFERENCE_SEED, batch=50_000, workers=2)
    assert np.array_equal(one[0], committed) and np.array_equal(two[0], committed)
    assert one[1] == two[1] and one[1] % 50_000 == 0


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


def test_continuous_share_agrees_with_the_model_and_with_the_continuous_proof(rng):
    """`coverage.continuous_share` against the segment model's own torque on the same 2001-time grid
    (an independent code path) on reference points; points drawn inside the continuous library, which
    is proved within u_max for every t, all pass; the committed ceiling is the one recomputed."""
    from paamp_bench.coverage import CEILING_TIMES, continuous_share, load_reference, read_ceiling
    from paamp_bench.library import library_path, load_library, sample_polytope

    s = SYSTEMS[7]
    pts = load_reference(s)["all"][:600]
    t = np.linspace(0.0, s.T, CEILING_TIMES)
    direct = np.mean([np.abs(s.segment.torque(p, t)).max() <= s.u_max * (1 + 1e-12) for p in pts])
    assert continuous_share(s, pts) == pytest.approx(direct, abs=1e-15) and direct < 1.0
    lib = load_library(library_path(7, "continuous"), 7)
    inside = np.vstack([sample_polytope(*lib.polytope(i), 40, rng, lib.centres[i]) for i in range(0, lib.m, 20)])
    assert continuous_share(s, inside) == 1.0
    stored = read_ceiling(7)
    assert stored["share_all"] == continuous_share(s, load_reference(s)["all"], stored["grid_times"])


def test_coverage_by_torque_splits_w_d_by_its_peak_torque():
    """`coverage.coverage_by_torque` through `coverage`: the layers' shares sum to 1 and equal the shares of
    the peak torque by the segment model's own torque on the same 2001 times (an independent path); a
    library that holds exactly the points of peak <= 0.95 u_max covers all of the layers up to 0.95 and
    none above; the committed continuous library of system 7 (proved within u_max for every t) covers
    nothing of the layer above 1."""
    from types import SimpleNamespace

    from paamp_bench.coverage import CEILING_TIMES, TORQUE_LAYERS
    from paamp_bench.library import library_path, load_library

    s = SYSTEMS[7]
    ref = load_reference(s)
    pts = ref["all"][:800]
    t = np.linspace(0.0, s.T, CEILING_TIMES)
    peak = np.array([np.abs(s.segment.torque(p, t)).max() for p in pts]) / s.u_max
    fake = SimpleNamespace(system=s, contains=lambda x: (np.abs(s.segment.torque(x, t)).max(axis=1)
                                                        <= 0.95 * s.u_max)[:, None])
    layers = coverage(fake, {"all": pts})["by_torque"]
    edges = (0.0,) + TORQUE_LAYERS + (np.inf,)
    assert [x["above"] for x in layers] == list(edges[:-1]) and layers[-1]["upto"] is None
    assert sum(x["share"] for x in layers) == pytest.approx(1.0)
    for x, lo, hi in zip(layers, edges[:-1], edges[1:]):
        assert x["share"] == pytest.approx(np.mean((peak > lo) & (peak <= hi)), abs=1e-12)
        if x["covered"] is not None:
            assert x["covered"] == (1.0 if hi <= 0.95 else 0.0)
    assert layers[-1]["share"] > 0  # W_d has points that break the limit between the samples
    lib = load_library(library_path(7, "continuous"), 7)
    top = coverage(lib, {"all": ref["all"][:3000]})["by_torque"][-1]
    assert top["share"] > 0 and top["covered"] == 0.0


def test_parallelepiped_proposal_contains_the_committed_box_samples():
    """Every point of W_d lies in the parallelepiped (its proof: |m l^2 qdd_k| <= u_max + m g l): the
    committed box-drawn reference points of n = 5, 6 and 7, in each region, map inside its v box."""
    from paamp_bench.coverage import Proposal
    from paamp_bench.systems import get_system

    for system_id in (1, 5, 13):
        s = get_system(system_id)
        ref = load_reference(s)
        for region in ("all", "x0", "xf"):
            prop = Proposal(s, region, "parallelepiped")
            v = np.linalg.solve(prop.map, ref[region].T).T
            assert np.all(v >= prop.v_lo - 1e-9) and np.all(v <= prop.v_hi + 1e-9), (system_id, region)
            # and the bound is not vacuous: some point comes within half of a w bound
            assert np.max(np.abs(v[:, 2:]) / prop.v_hi[2:]) > 0.5


def test_parallelepiped_and_box_draw_the_same_distribution():
    """The two exact rejection draws agree on system 1 (n = 5, where the box is cheap): the volume of W_d
    estimated from each acceptance rate (proposal volume x accepted / drawn) within 4 standard errors,
    and each coordinate's and the peak torque's distributions by a two-sample Kolmogorov-Smirnov test."""
    from scipy.stats import ks_2samp

    from paamp_bench.coverage import Proposal, _batch_points
    from paamp_bench.systems import get_system

    s = get_system(1)
    draws = {"box": (10, 11), "parallelepiped": (1, 12)}
    pts, vol = {}, {}
    for name, (batches, seed) in draws.items():
        pts[name] = np.vstack([_batch_points(s, "all", seed, i, 1_000_000, name) for i in range(batches)])
        assert s.feasible(pts[name]).all() and s.in_box(pts[name]).all()
        vol[name] = len(pts[name]) / (batches * 1e6) * Proposal(s, "all", name).volume
    assert len(pts["parallelepiped"]) > 1.5 * len(pts["box"])  # 10x fewer draws, more points
    se = np.hypot(*(vol[k] / np.sqrt(len(pts[k])) for k in draws))
    assert abs(vol["box"] - vol["parallelepiped"]) < 4 * se
    for j in range(s.n):
        assert ks_2samp(pts["box"][:, j], pts["parallelepiped"][:, j]).pvalue > 1e-3
    peak = s.segment.max_abs_torque
    assert ks_2samp(peak(pts["box"]), peak(pts["parallelepiped"])).pvalue > 1e-3


def test_systems_above_order_seven_draw_from_the_parallelepiped():
    """n <= 7 keep the box (their committed samples are redrawn bit for bit above); n = 8 draws from the
    parallelepiped, its points in W_d and in their regions, the same from two processes."""
    from paamp_bench.coverage import proposal_name
    from paamp_bench.systems import get_system

    assert [proposal_name(get_system(k)) for k in (1, 5, 9, 13, 17)] == ["box"] * 4 + ["parallelepiped"]
    s = get_system(17)
    for region in ("all", "x0", "xf"):
        pts, drawn = reference_sample(s, 50, region, seed=7, batch=200_000)
        assert s.feasible(pts).all() and s.in_box(pts).all() and drawn % 200_000 == 0
        if region == "x0":
            assert np.all(np.abs(pts[:, :2] - X0_DEFAULT) <= NEAR)
        if region == "xf":
            assert np.all(np.abs(pts @ s.segment.HT.T - XF_DEFAULT) <= np.array(NEAR) + 1e-12)
    two = reference_sample(s, 50, "all", seed=7, batch=200_000, workers=2)
    assert np.array_equal(two[0], reference_sample(s, 50, "all", seed=7, batch=200_000)[0])
