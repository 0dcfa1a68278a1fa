"""The chord band, the core of the soundness proof, against dense sampling.

For q in [lo, hi], alpha q + beta_min <= sin(q) <= alpha q + beta_max must hold (soundness) and the two
offsets must be attained (tightness: a loose band would certify fewer polytopes). Both are checked at
10^5 evenly spaced points of each interval, on intervals of every kind: wider than 2 pi (several
stationary points of sin(q) - alpha q), tiny (the tangent-slope branch of chord_slope), negative,
far from 0, and with arbitrary slopes (the stored witness slopes of a library need not be chords).
"""

import numpy as np
import pytest
from scipy.optimize import minimize_scalar

from paamp_bench.certify import band_offsets, chord_slope

POINTS = 100_000
TIGHT = 1e-9


def _intervals():
    rng = np.random.default_rng(2024)
    lo, hi = [], []

    def add(a, w):
        lo.append(float(a))
        hi.append(float(a + w))

    for w in rng.uniform(2 * np.pi, 8.5, 12):  # wider than 2 pi: every stationary point family is crossed
        add(rng.uniform(-15, 10), w)
    for w in rng.uniform(4 * np.pi, 30.0, 6):  # several periods
        add(rng.uniform(-40, 10), w)
    add(-np.pi, 2 * np.pi)  # exactly one period, endpoints on stationary points of sin
    add(-4.0, 8.0)  # symmetric about 0
    for w in rng.uniform(0.05, 2 * np.pi, 16):  # ordinary widths, anywhere, mostly negative
        add(rng.uniform(-20, 5), w)
    for w in (0.0, 1e-14, 1e-12, 5e-10, 1e-9, 2e-9, 1e-7, 1e-5):  # tiny: around the 1e-9 narrow branch
        add(rng.uniform(-10, 10), w)
        add(-rng.uniform(0, 10), w)
    add(np.pi / 2 - 1e-3, 2e-3)  # tiny, around a maximum of sin
    add(-np.pi / 2 - 0.3, 0.6)  # around a minimum of sin
    return np.array(lo), np.array(hi)


def _extreme(f, q, values, sign):
    """sign * max of sign * f over [q[0], q[-1]]: the best dense sample, raised by a bounded scalar search
    around each sampled local maximum that could beat it (a sample is below its peak by at most h^2 / 8,
    h the spacing, since |f''| <= 1)."""
    v = sign * values
    best = v.max()
    h = q[1] - q[0]
    peaks = np.flatnonzero((v[1:-1] > v[:-2]) & (v[1:-1] >= v[2:])) + 1
    peaks = peaks[v[peaks] >= best - h * h]
    for j in peaks[np.argsort(-v[peaks])][:10]:
        res = minimize_scalar(lambda x: -sign * f(x), bounds=(q[j - 1], q[j + 1]), method="bounded",
                              options={"xatol": 1e-13})
        best = max(best, -res.fun)
    return sign * best


def _check_band(lo, hi, alpha):
    beta_min, beta_max = band_offsets(lo, hi, alpha)
    assert beta_min.shape == beta_max.shape == lo.shape
    for a, b, s, bmin, bmax in zip(lo, hi, alpha, beta_min, beta_max):
        q = np.linspace(a, b, POINTS)
        f = lambda x, s=s: np.sin(x) - s * x  # noqa: E731
        values = f(q)
        # sound: the band holds at every point
        assert np.all(s * q + bmin <= np.sin(q)), (a, b, s, (values - bmin).min())
        assert np.all(np.sin(q) <= s * q + bmax), (a, b, s, (bmax - values).min())
        # tight: each offset is attained within 1e-9 by some point of [a, b]
        assert _extreme(f, q, values, +1.0) >= bmax - TIGHT, (a, b, s)
        assert _extreme(f, q, values, -1.0) <= bmin + TIGHT, (a, b, s)


def test_chord_band_is_sound_and_tight_on_dense_samples():
    lo, hi = _intervals()
    _check_band(lo, hi, chord_slope(lo, hi))


def test_band_is_sound_and_tight_for_any_slope():
    """band_offsets promises exact offsets for any |alpha| <= 1, including the extreme slopes +-1 and 0."""
    lo, hi = _intervals()
    rng = np.random.default_rng(7)
    slopes = rng.uniform(-1, 1, len(lo))
    slopes[:6] = [1.0, -1.0, 0.0, 1.0 - 1e-12, -1.0 + 1e-12, 0.5]
    _check_band(lo, hi, slopes)


def test_band_per_interval_equals_band_in_one_call():
    """The vectorised call (one jmax for the widest interval) gives each interval its own offsets."""
    lo, hi = _intervals()
    alpha = chord_slope(lo, hi)
    bmin, bmax = band_offsets(lo, hi, alpha)
    for k in range(len(lo)):
        one_min, one_max = band_offsets(lo[k:k + 1], hi[k:k + 1], alpha[k:k + 1])
        assert one_min[0] == pytest.approx(bmin[k], abs=1e-15)
        assert one_max[0] == pytest.approx(bmax[k], abs=1e-15)


def test_chord_slope_is_the_chord_and_the_tangent_when_narrow():
    lo, hi = _intervals()
    alpha = chord_slope(lo, hi)
    assert np.all(np.abs(alpha) <= 1.0)
    wide = hi - lo >= 1e-9
    # the chord: sin(q) - alpha q takes the same value at both ends
    np.testing.assert_allclose(np.sin(lo[wide]) - alpha[wide] * lo[wide],
                               np.sin(hi[wide]) - alpha[wide] * hi[wide], atol=1e-12)
    # narrow intervals: the tangent at the midpoint (the chord of a tiny interval, without cancellation)
    narrow = ~wide
    assert narrow.sum() >= 8
    np.testing.assert_allclose(alpha[narrow], np.cos(0.5 * (lo[narrow] + hi[narrow])), atol=1e-9)
    # the chord of sin over one full period is flat
    assert chord_slope(np.array([-np.pi]), np.array([np.pi]))[0] == pytest.approx(0.0, abs=1e-15)


@pytest.mark.parametrize("pieces", [2, 3])
def test_chord_rows_are_sound_on_dense_samples_and_tighter_than_the_band(pieces):
    """`band_rows` with chords, in each time's (q, qdd) plane on a dense q grid: the rows' qdd bound
    (the min over its rows of the line's bound, on the side the chords replace) never exceeds the exact
    bound (u_max - margin - m g l sin q) / m l^2 (sound), is at least the single band row's (it only
    grows the polytope), and its worst gap to the exact bound is at most half the band's where the chords
    are used. Intervals of both curvatures, and ones that cross a zero of sin, where the band rows stay."""
    from paamp_bench.certify import band_rows, linear_torque_bounds
    from paamp_bench.systems import get_system

    s = get_system(7)
    p, seg = s.pendulum, s.segment
    lo = np.array([-2.9, 0.3, 3.5, -0.4, 1.0, -2.0, 0.05, 4.0, -1.2, 2.0, -3.0])
    hi = lo + np.array([1.8, 1.2, 2.5, 0.9, 2.0, 1.5, 3.0, 1.0, 1.1, 1.1, 2.5])
    bounds = linear_torque_bounds(s, lo, hi)
    margin = 1e-3
    A1, b1 = band_rows(s, bounds, margin)
    Ak, bk = band_rows(s, bounds, margin, pieces)
    H, G = seg.sample_q_rows, seg.sample_qdd_rows
    u = s.u_max - margin
    chords = 0
    for k in range(len(lo)):
        q = np.linspace(lo[k], hi[k], 20_001)
        for side in (1.0, -1.0):  # the upper bound on qdd, then the lower one (as a bound on -qdd)

            def qdd_bound(A, b):
                # rows a = c_h h_k + c_g g_k in time k's plane with c_g of this side's sign: c_h q + c_g qdd <= b
                coef, *_ = np.linalg.lstsq(np.vstack([H[k], G[k]]).T, A.T, rcond=None)
                exact_row = np.linalg.norm(np.vstack([H[k], G[k]]).T @ coef - A.T, axis=0) < 1e-9
                mine = exact_row & (side * coef[1] > 1e-12)
                return np.min((b[mine][:, None] - coef[0, mine][:, None] * q) / (side * coef[1, mine][:, None]),
                              axis=0), int(mine.sum())
            exact = (u - side * p.gravity_torque * np.sin(q)) / p.inertia  # side * qdd <= exact
            band, _ = qdd_bound(A1, b1)
            mine, rows = qdd_bound(Ak, bk)
            assert np.all(mine <= exact + 1e-9)  # sound
            assert np.all(mine >= band - 1e-9)  # never tighter than the band
            if rows > 1:
                chords += 1
                assert rows == pieces
                assert (exact - mine).max() <= 0.5 * (exact - band).max() + 1e-9
    assert chords >= 8  # most intervals have one curvature: the chords are in use
