"""The stored certificate: its 2-D geometry against independent references, the committed libraries'
certificates against the exact oracle, and every kind of forgery refused."""

import numpy as np
import pytest
from scipy.spatial import ConvexHull, HalfspaceIntersection

from paamp_bench.certificate import (Certificate, CertificateError, check_certificate, lines_to_vertices,
                                     polygon_torque_range, positively_spanning)
from paamp_bench.certify import derive_certificate, fast_torque_range
from paamp_bench.errors import LibraryError
from paamp_bench.library import PolytopeLibrary, library_path, load_library, sample_polytope
from paamp_bench.systems import SYSTEMS, get_system

INERTIA, GRAVITY = 0.1, 0.981


def _random_polygon(rng, k=7):
    ang = np.sort(rng.uniform(0, 2 * np.pi, k))
    N = np.column_stack([np.cos(ang), np.sin(ang)])
    c = rng.uniform(0.5, 3.0, k)
    return N, c


def test_lines_to_vertices_match_qhull(rng):
    for _ in range(30):
        N, c = _random_polygon(rng)
        if not positively_spanning(N):
            continue
        ours = lines_to_vertices(N, c)
        ref = HalfspaceIntersection(np.column_stack([N, -c]), np.zeros(2)).intersections
        hull_ours, hull_ref = ConvexHull(ours), ConvexHull(ref)
        assert hull_ours.volume == pytest.approx(hull_ref.volume, rel=1e-9)
        for p in ref:
            assert np.min(np.linalg.norm(ours - p, axis=1)) < 1e-9


def test_positively_spanning_known_cases():
    assert positively_spanning(np.array([[1, 0], [-1, 1], [-1, -1]], float))
    assert not positively_spanning(np.array([[1, 0], [0, 1], [-1, 0.01]], float))  # a gap wider than pi
    assert not positively_spanning(np.array([[1, 0], [-1, 0]], float))  # a strip


def test_certificate_lines_spanning_too_far_in_q_prove_nothing_and_return_at_once():
    """A nearly parallel pair of lines (what the certificate's pruning can leave) puts a vertex far out
    in q (here 1e7; 1e10 on system 17, n = 8), and the exact extremum scans every sine period on the way
    (13 s here; 1e10 never ends). `_lines_worst` refuses such a subset (inf: it proves nothing, so the
    pruning keeps the line) at once, and still evaluates a normal polygon exactly."""
    from paamp_bench.certify import LINES_Q_SPAN_MAX, _lines_worst

    s = get_system(17)
    eps = 1e-7  # qdd <= 1 - eps q, qdd >= -1 + eps q and q >= 0: a wedge closing at q = 1e7
    far = [(np.array([eps, 1.0]), 1.0), (np.array([eps, -1.0]), 1.0), (np.array([-1.0, 0.0]), 0.0)]
    verts = lines_to_vertices(np.array([n for n, _ in far]), np.array([c for _, c in far]))
    assert np.ptp(verts[:, 0]) > LINES_Q_SPAN_MAX  # the polygon reaches q = 1e7
    assert _lines_worst(s, far, range(3)) == np.inf  # the scan would have given 1.081 after 13 s
    box = [(np.array([1.0, 0.0]), 1.0), (np.array([-1.0, 0.0]), 0.0), (np.array([0.0, 1.0]), 2.0),
           (np.array([0.0, -1.0]), 2.0)]  # q in [0, 1], qdd in [-2, 2]: max |u| = 0.2 + g sin 1 m l
    p = s.pendulum
    assert _lines_worst(s, box, range(4)) == pytest.approx(2 * p.inertia + p.gravity_torque * np.sin(1.0))


def test_polygon_torque_range_against_dense_evaluation(rng):
    """Max and min of 0.1 qdd + 0.981 sin q over polygons, against a dense grid of their boundary
    (the extremes of a function with no interior critical point along qdd lie on the boundary)."""
    for _ in range(20):
        N, c = _random_polygon(rng)
        if not positively_spanning(N):
            continue
        c = c * np.array([1.0 if abs(n[1]) < 0.3 else 10.0 for n in N])  # wide in q, tall in qdd
        V = lines_to_vertices(N, c)
        V = V[ConvexHull(V).vertices]
        edges = [V[i] + np.linspace(0, 1, 20_001)[:, None] * (V[(i + 1) % len(V)] - V[i]) for i in range(len(V))]
        pts = np.vstack(edges)
        u = INERTIA * pts[:, 1] + GRAVITY * np.sin(pts[:, 0])
        hi, q_hi, lo, q_lo = polygon_torque_range(V, INERTIA, GRAVITY)
        assert u.max() <= hi + 1e-12 and hi <= u.max() + 1e-6
        assert u.min() >= lo - 1e-12 and lo >= u.min() - 1e-6


ROLES = ("default", "paper", "certified-band", "iris", "continuous")


@pytest.mark.parametrize("sid", [1, 5, 8])
@pytest.mark.parametrize("role", ROLES)
def test_committed_certificates_bound_the_exact_oracle(sid, role, rng):
    """What a certificate proves is an upper bound of the truth (the exact oracle, an independent LP
    computation) and at most u_max."""
    lib = load_library(library_path(sid, role), sid)
    assert lib.proven_bounds.max() <= lib.system.u_max + 1e-9
    for i in rng.choice(lib.m, 4, replace=False):
        exact = fast_torque_range(lib.system, *lib.polytope(int(i)))[0].worst
        assert exact <= lib.proven_bounds[i] + 1e-7  # the oracle is exact to the LP tolerance
        assert lib.proven_bounds[i] <= lib.system.u_max + 1e-9


@pytest.fixture(scope="module")
def small():
    """The first three polytopes of system 3's `paper` library with their certificate."""
    lib = load_library(library_path(3, "paper"), 3)
    k = 3
    sub = PolytopeLibrary(lib.system, lib.A[:lib.row_start[k]], lib.b[:lib.row_start[k]], lib.row_start[:k + 1],
                          {})
    lines = [derive_certificate(lib.system, *sub.polytope(i)) for i in range(k)]
    return sub, lines


def _cert(sub, lines):
    poly, t, N, c, yl, yr, yv = [], [], [], [], [], [], []
    for i, per in enumerate(lines):
        for time, nu, off, y in per:
            nz = np.flatnonzero(y)
            yl += [len(c)] * len(nz)
            yr += list(sub.row_start[i] + nz)
            yv += list(y[nz])
            poly.append(i), t.append(time), N.append(nu), c.append(off)
    return Certificate(np.array(poly, dtype=np.int64), np.array(t), np.array(N), np.array(c),
                       np.array(yl, dtype=np.int64), np.array(yr, dtype=np.int64), np.array(yv))


def test_certificate_checks_without_lps_and_matches_the_oracle(small):
    sub, lines = small
    cert = _cert(sub, lines)
    bound = check_certificate(cert, sub.system, sub.A, sub.b, sub.row_start)
    exact = np.array([fast_torque_range(sub.system, *sub.polytope(i))[0].worst for i in range(sub.m)])
    assert np.all(exact <= bound + 1e-7)  # the oracle is exact to the LP tolerance
    assert np.all(bound - exact <= 0.75 * (sub.system.u_max - exact) + 1e-9)  # pruning keeps 3/4 of the slack


@pytest.mark.parametrize("forgery", ["negative", "other_polytope", "tight_offset", "drop_time_lines",
                                     "scaled_multiplier", "unknown_row"])
def test_forged_certificates_refused(small, forgery):
    sub, lines = small
    cert = _cert(sub, lines)
    a = {k: v.copy() for k, v in cert.arrays().items()}
    if forgery == "negative":
        a["cert_y_val"][0] = -a["cert_y_val"][0]
    elif forgery == "other_polytope":  # a multiplier on a row of polytope 1 for a line of polytope 0
        k = int(np.flatnonzero(a["cert_poly"][a["cert_y_line"]] == 0)[0])
        a["cert_y_row"][k] = sub.row_start[1]
    elif forgery == "tight_offset":
        a["cert_offset"][5] -= 1e-3
    elif forgery == "drop_time_lines":  # keep a single line at one (polytope, time): an unbounded polygon
        first = (a["cert_poly"] == 0) & (a["cert_time"] == a["cert_time"][0])
        keep_line = np.flatnonzero(first)[0]
        drop = first & (np.arange(len(first)) != keep_line)
        remap = np.cumsum(~drop) - 1
        kept = ~drop[a["cert_y_line"]]
        for k in ("cert_poly", "cert_time", "cert_offset", "cert_normal"):
            a[k] = a[k][~drop]
        a["cert_y_line"], a["cert_y_row"], a["cert_y_val"] = (remap[a["cert_y_line"][kept]], a["cert_y_row"][kept],
                                                             a["cert_y_val"][kept])
    elif forgery == "scaled_multiplier":  # A^T y no longer equals the line's normal: the residual grows
        a["cert_y_val"][np.argmax(a["cert_y_val"])] *= 1.5
    elif forgery == "unknown_row":
        a["cert_y_row"][0] = len(sub.b)
    forged = Certificate.from_arrays(a)
    with pytest.raises(CertificateError):
        check_certificate(forged, sub.system, sub.A, sub.b, sub.row_start)


def test_a_polytope_outside_w_d_cannot_be_certified(small):
    """Relax a certified polytope; its own honest certificate then proves max |u| > u_max, and the
    library is refused."""
    sub, _ = small
    A, b = sub.polytope(0)
    loose = PolytopeLibrary(sub.system, A, b + 0.3, np.array([0, len(b)]), {})
    loose.certificate = _cert(loose, [derive_certificate(sub.system, A, b + 0.3)])
    assert fast_torque_range(sub.system, A, b + 0.3)[0].worst > sub.system.u_max  # the truth, by the oracle
    with pytest.raises(LibraryError, match="not proved inside W_d"):
        loose.check_soundness()


def test_tampered_certificate_file_refused(tmp_path):
    src = library_path(8)
    with np.load(src, allow_pickle=False) as d:
        arrays = {k: d[k] for k in d.files}
    arrays["cert_offset"] = arrays["cert_offset"] - 1e-6
    out = tmp_path / "lib8.npz"
    np.savez_compressed(out, **arrays)
    with pytest.raises(LibraryError, match="lib8.npz.*certificate"):
        load_library(out)
    meta_free = {k: v for k, v in arrays.items() if not k.startswith("cert_")}
    np.savez_compressed(out, **meta_free)
    with pytest.raises(LibraryError, match="no soundness certificate"):
        load_library(out)
    assert load_library(out, verify=False).certificate is None  # what `certify` starts from


def test_iris_region_is_certified_and_holds_its_ellipsoid():
    """One IRIS region: inside W_d at the samples by the exact oracle, its construction bound above the
    oracle's, and the MVIE ellipsoid inside it (|B a_i| + a_i . d <= b_i)."""
    from paamp_bench.decompose import DecomposeSettings, seed_omegas
    from paamp_bench.iris import IrisSettings, iris_region, mvie

    s = get_system(8)
    seeds, _ = seed_omegas(s, DecomposeSettings())
    r = iris_region(s, seeds[len(seeds) // 2], IrisSettings(iterations=3))
    exact = fast_torque_range(s, r["A"], r["b"])[0].worst
    assert exact <= r["polygon_worst"] + 1e-9 <= s.u_max + 1e-9
    d, B = r["centre"], r["B"]  # the ellipsoid the region's lines were drawn around
    assert np.all(np.linalg.norm(r["A"] @ B, axis=1) + r["A"] @ d <= r["b"] + 1e-9)
    d, B = mvie(r["A"], r["b"])  # and the region's own MVIE, no smaller, inside it
    assert np.all(np.linalg.norm(r["A"] @ B, axis=1) + r["A"] @ d <= r["b"] + 1e-9)
    assert np.linalg.slogdet(B)[1] >= np.linalg.slogdet(r["B"])[1] - 1e-3


def test_mvie_of_a_box_is_its_inscribed_axis_ellipsoid():
    from paamp_bench.iris import mvie

    half = np.array([1.0, 2.0, 0.5])
    A = np.vstack([np.eye(3), -np.eye(3)])
    b = np.concatenate([half, half]) + np.concatenate([[0.3, 0, 0], [-0.3, 0, 0]])  # centre (0.3, 0, 0)
    d, B = mvie(A, b)
    assert d == pytest.approx([0.3, 0, 0], abs=1e-5)
    assert np.sort(np.linalg.eigvalsh(B)) == pytest.approx(np.sort(half), rel=1e-5)



def test_barrier_mvie_is_a_known_ellipsoid_and_agrees_with_clarabel(monkeypatch):
    """The dedicated barrier MVIE: a box's inscribed axis ellipsoid (known answer), and on committed
    polytopes of three libraries (30-170 rows, thin band polytopes among them) the cone program's
    optimum as Clarabel finds it (log det B within 1e-5, centre within 1e-3 of the polytope's scale;
    with gap 1e-4, log det B at most that gap below), strictly inside (|B a_i| + a_i . d <= b_i), by the barrier itself: its Clarabel fallback is
    disabled (before the stall rule, 2 of these 12 polytopes went to it)."""
    import paamp_bench.iris as iris
    from paamp_bench.iris import mvie, mvie_barrier

    def no_fallback(A, b):
        raise AssertionError("mvie_barrier fell back to Clarabel")

    monkeypatch.setattr(iris, "mvie", no_fallback)

    half = np.array([1.0, 2.0, 0.5, 0.1])
    A = np.vstack([np.eye(4), -np.eye(4)])
    b = np.concatenate([half, half]) + np.concatenate([[0.3, 0, 0, 0], [-0.3, 0, 0, 0]])
    d, B = mvie_barrier(A, b)
    assert d == pytest.approx([0.3, 0, 0, 0], abs=1e-6)
    assert np.sort(np.linalg.eigvalsh(B)) == pytest.approx(np.sort(half), rel=1e-5)
    for sid, role in ((1, "default"), (7, "continuous"), (5, "iris")):
        lib = load_library(library_path(sid, role), sid)
        for i in np.linspace(0, lib.m - 1, 4).astype(int):
            A, b = lib.polytope(i)
            (d1, B1), (d2, B2) = mvie(A, b), mvie_barrier(A, b)
            assert np.linalg.slogdet(B2)[1] == pytest.approx(np.linalg.slogdet(B1)[1], abs=1e-5)
            assert np.abs(d2 - d1).max() <= 1e-3 * np.abs(np.linalg.eigvalsh(B1)).max()
            assert np.all(np.linalg.norm(A @ B2, axis=1) + A @ d2 <= b + 1e-12)
            # the continuous build's looser gap: log det B within it (plus Clarabel's accuracy) below
            d3, B3 = mvie_barrier(A, b, gap=1e-4)
            assert -1e-4 - 1e-5 <= np.linalg.slogdet(B3)[1] - np.linalg.slogdet(B1)[1] <= 1e-5
            assert np.all(np.linalg.norm(A @ B3, axis=1) + A @ d3 <= b + 1e-12)
            # the central path does not depend on how fast t grows: 5-fold steps end at the same optimum
            d4, B4 = mvie_barrier(A, b, growth=5.0)
            assert np.linalg.slogdet(B4)[1] == pytest.approx(np.linalg.slogdet(B2)[1], abs=1e-6)


@pytest.mark.parametrize("pieces", [1, 3])
def test_continuous_region_is_proved_for_all_t_by_its_own_margins(pieces):
    """One `continuous-band` region (barrier MVIE; the single band row per side, and 3 chords where sin
    keeps one curvature): the bound the growth loop proves from its margins is `certify.continuous_bound`
    of the band's own bounds u_max - mu_j at the 41 times, below u_max; the exact oracle at those times
    stays within u_max - mu_j; the MVIE lies inside, and so does the seed."""
    from paamp_bench.certify import continuous_bound, exact_torque_range
    from paamp_bench.decompose import CONTINUOUS_BAND_TIMES, DecomposeSettings, seed_omegas
    from paamp_bench.iris import BandSettings, band_region, band_times

    s = get_system(7)
    seeds, _ = seed_omegas(s, DecomposeSettings())
    settings = BandSettings(iterations=3, times=CONTINUOUS_BAND_TIMES, prune=False, mvie="barrier", contain_seed=True,
                            pieces=pieces)
    seed = seeds[len(seeds) // 2]
    r = band_region(s, seed, settings)
    assert np.all(r["A"] @ seed <= r["b"] + 1e-9)
    times = band_times(s, settings)
    bound, _ = continuous_bound(s, r["A"], r["b"], times, s.u_max - r["margins"] + 1e-9)
    assert r["continuous_bound"] == pytest.approx(bound, abs=1e-12) and bound <= s.u_max
    exact = exact_torque_range(s, r["A"], r["b"], times)
    assert np.all(np.maximum(exact.u_hi, -exact.u_lo) <= s.u_max - r["margins"] + 1e-7)
    d, B = r["centre"], r["B"]
    assert np.all(np.linalg.norm(r["A"] @ B, axis=1) + r["A"] @ d <= r["b"] + 1e-9)

def test_contain_seed_keeps_each_region_on_its_seed():
    """`contain_seed`: the first three committed default-library regions of system 7 that lost their
    seed while growing (ellipsoid-band, no containment) are regrown from the same seeds; without the
    rule they lose it again, with it each region holds its seed, and the band rows still hold the
    exact torque range within u_max at the samples."""
    from paamp_bench.iris import BandSettings, band_region

    lib = load_library(library_path(7, "default"), 7)
    lost = [i for i, ((A, b), seed) in enumerate(zip(lib.polytopes(), lib.seeds)) if np.any(A @ seed > b + 1e-9)]
    assert len(lost) >= 3
    for i in lost[:3]:
        seed = lib.seeds[i]
        free, kept = (band_region(lib.system, seed, BandSettings(iterations=3, prune=False, contain_seed=c))
                      for c in (False, True))
        assert np.any(free["A"] @ seed > free["b"] + 1e-9)
        assert np.all(kept["A"] @ seed <= kept["b"] + 1e-9)
        assert fast_torque_range(lib.system, kept["A"], kept["b"])[0].worst <= lib.system.u_max + 1e-9


@pytest.mark.parametrize("sid", sorted(SYSTEMS))
def test_iris_library_is_the_committed_one_and_sound(sid):
    lib = load_library(library_path(sid, "iris"), sid)
    assert lib.meta["method"] == "iris" and lib.m >= 10
    assert lib.proven_bounds.max() <= lib.system.u_max


def test_iris_build_is_deterministic():
    """Two small coverage-driven builds from the same seed give the same polytopes."""
    from paamp_bench.iris import IrisSettings, SeedingSettings, iris_library

    s = get_system(7)
    seeding = SeedingSettings(pool_all=2000, pool_near=500, max_polytopes=2)
    runs = [iris_library(s, 3, IrisSettings(iterations=3), seeding, workers=1, progress=False)[0] for _ in range(2)]
    assert len(runs[0]) == len(runs[1]) >= 1
    for a, b in zip(*runs):
        assert np.array_equal(a["A"], b["A"]) and np.array_equal(a["b"], b["b"])


def test_grow_on_keeps_seeding_past_the_targets_to_the_budget():
    """`SeedingSettings.grow_on`: with targets met before the budget, the build stops there without it
    and grows on to the budget with it; the regions before the stop are the same."""
    from dataclasses import replace

    from paamp_bench.iris import IrisSettings, SeedingSettings, iris_library

    s = get_system(7)
    seeding = SeedingSettings(pool_all=2000, pool_near=500, max_polytopes=7, target_all=0.01, target_near=0.01)
    runs = [iris_library(s, 3, IrisSettings(iterations=3), replace(seeding, grow_on=on), workers=1, progress=False)
            for on in (False, True)]
    (stopped, f_stop), (grown, f_grown) = runs
    assert min(f_stop["seed_pool_coverage"].values()) >= 0.01 and f_stop["regions_grown"] < 7
    assert f_grown["regions_grown"] == 7
    by_seed = {r["seed"].tobytes(): r for r in grown}
    for r in stopped:
        twin = by_seed[r["seed"].tobytes()]
        assert np.array_equal(r["A"], twin["A"]) and np.array_equal(r["b"], twin["b"])


# ---- continuous time --------------------------------------------------------------------------------
def test_derivative_coefficients_against_finite_differences(rng):
    """The Bernstein coefficients of q', q'', q'''' (convex-hull bounds) evaluate to the derivatives of
    q(t), checked by central finite differences of the model's own q rows."""
    from paamp_bench.certify import _bernstein_to_interval, _derivative_coefficients
    from paamp_bench.model import bernstein

    for sid in (1, 8):
        s = get_system(sid)
        seg = s.segment
        omega = rng.uniform(s.box_lower, s.box_upper)
        rows = _derivative_coefficients(s)
        t = np.linspace(0.1, 0.9, 5) * s.T
        h = 1e-3 * s.T
        q = lambda tt: seg.q_rows(np.atleast_1d(tt)) @ omega  # noqa: E731
        fd = {0: (q(t + h) - q(t - h)) / (2 * h),
              1: (q(t + h) - 2 * q(t) + q(t - h)) / h**2,
              3: (q(t + 2 * h) - 4 * q(t + h) + 6 * q(t) - 4 * q(t - h) + q(t - 2 * h)) / h**4}
        for k, expect in fd.items():
            R = rows[k]
            value = bernstein(len(R) - 1, t / s.T) @ (R @ omega)
            assert value == pytest.approx(expect, rel=1e-3, abs=1e-3 * (1 + np.abs(expect).max()))
        # restriction to an interval keeps the polynomial: same values at the interval's points
        a, b = 0.3, 0.55
        local = _bernstein_to_interval(len(rows[1]) - 1, a, b) @ (rows[1] @ omega)
        u = np.linspace(0, 1, 7)
        assert bernstein(len(local) - 1, u) @ local == pytest.approx(
            bernstein(len(rows[1]) - 1, a + (b - a) * u) @ (rows[1] @ omega), abs=1e-9)


@pytest.mark.parametrize("role", ["default", "iris"])
def test_continuous_bound_is_above_the_dense_truth(role, rng):
    """The proved bound for all t is at least the exact oracle's max of |u| at 401 times (sampling
    confirms the proof), and is not vacuous (within 25 % of it)."""
    from paamp_bench.certificate import check_certificate
    from paamp_bench.certify import continuous_bound

    lib = load_library(library_path(3, role), 3)
    _, times, table = check_certificate(lib.certificate, lib.system, lib.A, lib.b, lib.row_start, by_time=True)
    for i in rng.choice(lib.m, 3, replace=False):
        A, b = lib.polytope(int(i))
        bound, per = continuous_bound(lib.system, A, b, times, table[i])
        dense = fast_torque_range(lib.system, A, b, np.linspace(0, lib.system.T, 401))[0].worst
        assert dense <= bound + 1e-7
        assert bound <= 1.25 * dense
        assert np.all(per >= np.maximum(table[i][:-1], table[i][1:]))


def test_continuous_bound_equals_the_interval_by_interval_computation(rng):
    """`continuous_bound` takes one LP pair per shared interval end (an interval's first Bernstein
    coefficient is the value at its start, the previous interval's last): per interval it equals the
    plain computation that restricts each derivative to that interval alone and takes every
    coefficient's range by its own LPs, on uneven times, for n = 5 (q'''' constant) and n = 6."""
    from paamp_bench.certify import _bernstein_to_interval, _derivative_coefficients, _interval_peaks, continuous_bound
    from paamp_bench.lp import PolytopeLP

    for sid in (3, 7):
        lib = load_library(library_path(sid, "continuous"), sid)
        s, p = lib.system, lib.system.pendulum
        times = np.concatenate([[0.0], np.sort(rng.uniform(0, s.T, 9)), [s.T]])
        at = rng.uniform(0.3, 0.4, len(times))
        rows = _derivative_coefficients(s)
        for i in rng.choice(lib.m, 2, replace=False):
            A, b = lib.polytope(int(i))
            lp = PolytopeLP(A, b)
            expect = []
            for t0, t1 in zip(times[:-1], times[1:]):
                peak = []
                for k in (0, 1, 3):
                    R = rows[k]
                    local = _bernstein_to_interval(len(R) - 1, t0 / s.T, t1 / s.T) @ R if len(R) > 1 else R
                    lo, hi = lp.ranges(local)
                    peak.append(np.max(np.maximum(np.abs(lo), np.abs(hi))))
                qd, qdd, q4 = peak
                M = p.inertia * q4 + p.gravity_torque * (qdd + qd**2)
                expect.append(max(at[len(expect)], at[len(expect) + 1]) + M * (t1 - t0) ** 2 / 8)
            bound, per = continuous_bound(s, A, b, times, at)
            assert per == pytest.approx(expect, rel=1e-9, abs=1e-12) and bound == pytest.approx(max(expect))
            # the group bounds skip coefficients: q' on 40 intervals takes well under one LP pair each
            fine = np.linspace(0.0, 1.0, 41)
            peaks, lps = _interval_peaks(lp, rows[0], fine)
            assert lps < 0.7 * 2 * 40 * (len(rows[0]) - 1)
            full = [np.max(np.abs(np.concatenate(lp.ranges(_bernstein_to_interval(len(rows[0]) - 1, a, c) @ rows[0]))))
                    for a, c in zip(fine[:-1], fine[1:])]
            assert peaks == pytest.approx(full, rel=1e-9, abs=1e-12)


def test_logdet_hessian_is_the_kron_form_and_the_finite_difference_hessian(rng):
    """`iris.logdet_hessian`: the Hessian of -log det B in B's upper-triangle entries, against
    P^T (B^-1 kron B^-1) P (vec(B) = P beta) and against central differences of -log det B."""
    from paamp_bench.iris import logdet_hessian

    for n in (2, 5, 6):
        rows, cols = np.triu_indices(n)
        p = len(rows)
        index = np.zeros((n, n), dtype=int)
        index[rows, cols] = index[cols, rows] = np.arange(p)
        P = np.zeros((n * n, p))
        P[np.arange(n * n), index.ravel()] = 1.0
        X = rng.normal(size=(n, n))
        B = X @ X.T + n * np.eye(n)
        H = logdet_hessian(np.linalg.inv(B))
        assert H == pytest.approx(P.T @ np.kron(np.linalg.inv(B), np.linalg.inv(B)) @ P, abs=1e-14)
        beta, h = B[rows, cols], 1e-4
        f = lambda v: -np.linalg.slogdet(v[index])[1]  # noqa: E731
        E = np.eye(p) * h
        fd = np.array([[(f(beta + E[k] + E[l]) - f(beta + E[k] - E[l]) - f(beta - E[k] + E[l])
                         + f(beta - E[k] - E[l])) / (4 * h * h) for l in range(p)] for k in range(p)])
        assert H == pytest.approx(fd, abs=1e-5)


# ---- ellipsoid-grown band polytopes -----------------------------------------------------------------
def test_band_region_is_sound_holds_its_ellipsoid_and_pruning_only_grows_it():
    """One `ellipsoid-band` region: at most four rows per sample plus box rows; the exact oracle keeps it
    inside W_d; its MVIE lies inside; it has no more rows than before pruning
    (pruning removes rows, never adds); every row is a box, q-interval or band row."""
    from paamp_bench.decompose import DecomposeSettings, box_rows, seed_omegas
    from paamp_bench.iris import BandSettings, band_region

    s = get_system(8)
    seeds, _ = seed_omegas(s, DecomposeSettings())
    r = band_region(s, seeds[len(seeds) // 2], BandSettings(iterations=3))
    assert len(r["b"]) <= r["rows_before_prune"] <= 4 * s.d + 2 * s.n
    exact = fast_torque_range(s, r["A"], r["b"])[0].worst
    assert exact == pytest.approx(r["polygon_worst"], abs=1e-9) and exact <= s.u_max
    d, B = r["centre"], r["B"]
    assert np.all(np.linalg.norm(r["A"] @ B, axis=1) + r["A"] @ d <= r["b"] + 1e-9)
    # every row of the pruned polytope is a box row, a band row or a q-interval row of some sample
    h = s.segment.sample_q_rows
    unit = r["A"] / np.linalg.norm(r["A"], axis=1, keepdims=True)
    box_A, _ = box_rows(s)
    interval = np.max(np.abs(unit @ (h / np.linalg.norm(h, axis=1, keepdims=True)).T), axis=1) > 1 - 1e-12
    boxlike = np.max(np.abs(unit @ box_A.T), axis=1) > 1 - 1e-12
    assert np.count_nonzero(interval) <= 2 * s.d and np.count_nonzero(~interval & ~boxlike) <= 2 * s.d


def test_prune_rows_keeps_exactly_the_rows_the_torque_needs():
    """Offered every band row of a band polytope, `prune_rows` returns a polytope the exact oracle keeps
    within the limit, in which each band row still there is needed: dropping it alone breaks the limit."""
    from paamp_bench.decompose import DecomposeSettings, seed_omegas
    from paamp_bench.iris import band_polytope, prune_rows

    s = get_system(8)
    seeds, _ = seed_omegas(s, DecomposeSettings())
    q = s.segment.sample_q_rows @ seeds[len(seeds) // 2]
    A, b = band_polytope(s, q - 0.2, q + 0.2)
    nbox, d = 2 * s.n, s.d
    band = np.arange(nbox + 2 * d, nbox + 4 * d)  # after the box and q-interval rows (certify.band_rows)
    limit = s.u_max - 5e-8
    A2, b2 = prune_rows(s, A, b, band, limit)
    assert len(b2) < len(b)  # some band rows are implied by the others' samples
    assert fast_torque_range(s, A2, b2)[0].worst <= limit
    kept = [i for i in range(len(b2)) if any(np.array_equal(A2[i], A[j]) and b2[i] == b[j] for j in band)]
    assert kept
    for i in kept:
        keep = np.ones(len(b2), dtype=bool)
        keep[i] = False
        assert fast_torque_range(s, A2[keep], b2[keep])[0].worst > limit


@pytest.mark.parametrize("sid", sorted(SYSTEMS))
def test_default_ellipsoid_band_library_is_sound_and_has_fewer_rows_than_certified_band(sid):
    """The committed default library (method `ellipsoid-band`): certified (checked on load), and its
    median rows per polytope no more than `certified-band`'s (what it is for)."""
    lib = load_library(library_path(sid), sid)
    cb = load_library(library_path(sid, "certified-band"), sid)
    assert lib.meta["method"] == "ellipsoid-band" and lib.m >= 20
    assert lib.proven_bounds.max() <= lib.system.u_max
    assert np.median(lib.rows_per_polytope) <= np.median(cb.rows_per_polytope)


def test_own_lines_are_exact_certificate_lines():
    """`own_lines` on a certified-band polytope: each line's multipliers reproduce it exactly
    (A^T y = S^T nu, y >= 0), and at each sample its band rows alone prove |u| <= u_max."""
    from paamp_bench.certify import _lines_worst, own_lines

    lib = load_library(library_path(8, "certified-band"), 8)
    A, b = lib.polytope(0)
    seg = lib.system.segment
    proved = 0
    for k in range(lib.system.d):
        S = np.vstack([seg.sample_q_rows[k], seg.sample_qdd_rows[k]])
        lines = own_lines(A, S)
        for nu, y in lines:
            assert np.all(y >= 0) and np.linalg.norm(A.T @ y - S.T @ nu) <= 1e-9
        full = [(nu, float(b @ y), y) for nu, y in lines]
        proved += _lines_worst(lib.system, full, range(len(full))) <= lib.system.u_max
    assert proved >= 1  # the band's own rows prove some samples without any LP


@pytest.mark.parametrize("sid", [5, 7])
def test_band_lines_prove_the_times_own_rows_leave_open_and_bound_the_exact_range(sid):
    """On a committed continuous-time polytope (systems 5 and 7, built with chords) at a time where its
    own rows do not prove |u| <= u_max (`remove_redundant` dropped band rows that other times imply),
    `band_lines` (with the library's chords) gives exact certificate lines (A^T y = S^T nu, y >= 0,
    b^T y the support) whose polygon contains the exact shadow: its torque range holds the exact
    oracle's, and, with the own rows, it proves the time. Without the chords (pieces 1: the four lines
    of a single-band-row library) the polygon still contains the shadow."""
    from paamp_bench.certify import _lines_worst, band_lines, exact_torque_range, own_lines
    from paamp_bench.lp import PolytopeLP

    lib = load_library(library_path(sid, "continuous"), sid)
    pieces = int(lib.meta["settings"].get("pieces", 1))
    times = np.asarray(lib.meta["certified_times"], dtype=float)
    seg, u_max = lib.system.segment, lib.system.u_max
    opened = 0
    for i in range(0, lib.m, 40):
        A, b = lib.polytope(i)
        lp = PolytopeLP(A, b)
        for t, h, g in zip(times, seg.q_rows(times), seg.qdd_rows(times)):
            S = np.vstack([h, g])
            own = [(nu, float(b @ y)) for nu, y in own_lines(A, S)]
            if own and _lines_worst(lib.system, own, range(len(own))) <= u_max:
                continue
            opened += 1
            band = band_lines(lib.system, lp, S, pieces)
            assert len(band) == 2 + 2 * (1 + (pieces if pieces > 1 else 0))
            for nu, y in band:
                # to HiGHS's dual feasibility tolerance (1e-7; up to 1.6e-8 seen on system 5); the loader's
                # check loosens each offset by |A^T y - S^T nu| over the box, so the residual stays sound
                assert np.all(y >= 0) and np.linalg.norm(A.T @ y - S.T @ nu) <= 1e-7 * np.linalg.norm(y)
            lines = [(nu, float(b @ y)) for nu, y in band]
            alone = _lines_worst(lib.system, lines, range(len(lines)))
            exact = exact_torque_range(lib.system, A, b, np.array([t]), lp=lp)
            assert alone >= exact.worst - 1e-7  # an outer polygon: never below the truth
            both = own + lines
            assert _lines_worst(lib.system, both, range(len(both))) <= u_max
            single = [(nu, float(b @ y)) for nu, y in band_lines(lib.system, lp, S, 1)]
            assert len(single) == 4 and _lines_worst(lib.system, single, range(4)) >= exact.worst - 1e-7
    assert opened >= 5  # the case exists in the committed library (not a test that cannot fail)


def _dense_torque(system, omegas: np.ndarray, count: int) -> np.ndarray:
    """|u| of each omega at `count` uniform times on [0, T] (the model's rows, numpy only)."""
    seg = system.segment
    t = np.linspace(0.0, system.T, count)
    p = seg.pendulum
    q, a = omegas @ seg.q_rows(t).T, omegas @ seg.qdd_rows(t).T
    return np.abs(p.inertia * a + p.gravity_torque * np.sin(q))


@pytest.mark.parametrize("sid", sorted(SYSTEMS))
def test_continuous_library_is_proved_for_all_t(sid):
    """The committed continuous-time library: the stored certificate (checked on load) and the
    interpolation bound prove |u(t)| <= u_max for every t in [0, T] on every polytope; sampling confirms
    it on a 201-point time grid for 10^5 interior points, and the exact oracle at 401 times on three
    polytopes."""
    from paamp_bench.certify import library_continuous_bounds

    lib = load_library(library_path(sid, "continuous"), sid)
    assert lib.meta["method"] == "continuous-band" and len(lib.meta["certified_times"]) >= 21
    assert library_continuous_bounds(lib).max() <= lib.system.u_max
    rng = np.random.default_rng(sid)
    per = int(np.ceil(100_000 / lib.m))
    worst = 0.0
    for i in range(lib.m):
        A, b = lib.polytope(i)
        pts = sample_polytope(A, b, per, rng, lib.centres[i])
        worst = max(worst, float(_dense_torque(lib.system, pts, 201).max()))
    assert worst <= lib.system.u_max
    dense = np.linspace(0.0, lib.system.T, 401)
    for i in rng.choice(lib.m, 3, replace=False):
        A, b = lib.polytope(int(i))
        assert fast_torque_range(lib.system, A, b, dense)[0].worst <= lib.system.u_max


def test_slice_lp_fallback_agrees_with_the_warm_solver():
    """SliceLP's fresh-solver fallback (scipy's HiGHS) gives the warm object's F(theta) and supergradient."""
    from paamp_bench.certify import SliceLP
    from paamp_bench.lp import PolytopeLP

    lib = load_library(library_path(8), 8)
    A, b = lib.polytope(3)
    seg = lib.system.segment
    for k in (0, 5, 10):
        sl = SliceLP(A, b)
        sl.set_direction(seg.sample_q_rows[k], seg.sample_qdd_rows[k])
        lo, hi = PolytopeLP(A, b).ranges(seg.sample_q_rows[k:k + 1])
        for theta in np.linspace(lo[0], hi[0], 6)[1:-1]:
            assert sl._fresh(theta) == pytest.approx(sl.value(theta), rel=1e-7, abs=1e-7)


def test_committed_ellipsoid_band_polytopes_rebuild_from_their_seeds():
    """Determinism against the committed file: the first two regions of system 7's library (free-fall
    seeds, `certified-band` start, then pruning) are rebuilt from their stored seeds, row for row, to
    rounding: OpenBLAS picks its kernels by CPU, so another CPU than the one that built the file changes
    the last bits (5e-15 in A, 8e-14 in b seen on an AMD EPYC against the committed file)."""
    from dataclasses import replace

    from paamp_bench.iris import BandSettings, band_region

    lib = load_library(library_path(7), 7)
    settings = replace(BandSettings(**{k: tuple(v) if isinstance(v, list) else v
                                       for k, v in lib.meta["settings"].items() if k in BandSettings.__dataclass_fields__}),
                       start="certified-band")
    for i in range(2):
        r = band_region(lib.system, lib.seeds[i], settings)
        A, b = lib.polytope(i)
        assert r["A"].shape == A.shape and r["b"].shape == b.shape
        np.testing.assert_allclose(r["A"], A, rtol=0, atol=1e-12)
        np.testing.assert_allclose(r["b"], b, rtol=0, atol=1e-12 * max(1.0, np.abs(b).max()))
