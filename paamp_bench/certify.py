"""Soundness certificates: a proof that a polytope lies inside W_d (docs/formats.md, section The certificate).

The chord-band bound. Over a polytope P, each sampled angle q_k = h_k . omega
lies in an interval [lo_k, hi_k] (two LPs). On that interval

    alpha_k q + beta_min_k  <=  sin(q)  <=  alpha_k q + beta_max_k,

with alpha_k the chord slope (sin hi - sin lo)/(hi - lo) and beta_min/max the
exact min/max of sin(q) - alpha_k q on [lo, hi] (attained at an endpoint or a
stationary point cos q = alpha_k). Hence, for every omega in P,

    u_k(omega) <= (m l^2 g_k + m g l alpha_k h_k) . omega + m g l beta_max_k
    u_k(omega) >= (m l^2 g_k + m g l alpha_k h_k) . omega + m g l beta_min_k,

g_k the qdd row, and the max of each linear bound over P is one LP. The
certificate of P is the proven bound max_k max(U_k, -L_k) on |u(t_k)|; P is
certified when it is <= u_max.

The same linear bounds *cut* an uncertified polytope into a certified one:
P' = P  n  {q_k in [lo_k, hi_k]}  n  {linear upper bound <= u_max, lower >= -u_max}
is certified by construction, because the band holds wherever q_k stays in
its interval (`band_cut`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .lp import PolytopeLP
from .systems import System


def chord_slope(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(sin hi - sin lo) / (hi - lo), the tangent slope cos(mid) on a degenerate interval."""
    lo = np.asarray(lo, dtype=float)
    hi = np.asarray(hi, dtype=float)
    width = hi - lo
    narrow = width < 1e-9
    with np.errstate(divide="ignore", invalid="ignore"):
        alpha = np.where(narrow, np.cos(0.5 * (lo + hi)), (np.sin(hi) - np.sin(lo)) / np.where(narrow, 1.0, width))
    return np.clip(alpha, -1.0, 1.0)


def band_offsets(lo: np.ndarray, hi: np.ndarray, alpha: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact (min, max) of sin(q) - alpha q over q in [lo, hi], any slope |alpha| <= 1.

    The extremes sit at an endpoint or a stationary point cos q = alpha, i.e.
    q = +-arccos(alpha) + 2 pi j; a 1e-12 pad absorbs the rounding of arccos.
    """
    lo = np.asarray(lo, dtype=float)
    hi = np.asarray(hi, dtype=float)
    alpha = np.clip(np.asarray(alpha, dtype=float), -1.0, 1.0)
    f = lambda q: np.sin(q) - alpha * q  # noqa: E731
    cand = [f(lo), f(hi)]
    base = np.arccos(alpha)
    # an interval of width w holds at most ceil(w / 2 pi) + 1 stationary points of each family
    jmax = int(np.ceil(np.nanmax(hi - lo, initial=0.0) / (2 * np.pi))) + 1
    start = np.floor(lo / (2 * np.pi))
    for sign in (1.0, -1.0):
        for j in range(-1, jmax + 1):
            q = sign * base + 2 * np.pi * (start + j)
            inside = (q >= lo) & (q <= hi)
            cand.append(np.where(inside, f(q), np.nan))
    stack = np.vstack(cand)
    return np.nanmin(stack, axis=0) - 1e-12, np.nanmax(stack, axis=0) + 1e-12


@dataclass(frozen=True)
class LinearTorqueBounds:
    """u_k(omega) in [coef_k . omega + lower_k, coef_k . omega + upper_k] wherever q_k in [q_lo_k, q_hi_k]."""

    coef: np.ndarray  # (d, n)
    lower: np.ndarray  # (d,)
    upper: np.ndarray  # (d,)
    q_lo: np.ndarray  # (d,)
    q_hi: np.ndarray  # (d,)
    slopes: np.ndarray  # (d,) the band slopes alpha_k


def linear_torque_bounds(system: System, q_lo: np.ndarray, q_hi: np.ndarray,
                         slopes: np.ndarray | None = None) -> LinearTorqueBounds:
    """The band linear bounds of the torque at every sample, given the q intervals.

    `slopes` defaults to the chord slopes; any slope gives a sound band.
    """
    seg = system.segment
    p = seg.pendulum
    alpha = chord_slope(q_lo, q_hi) if slopes is None else np.asarray(slopes, dtype=float)
    beta_min, beta_max = band_offsets(q_lo, q_hi, alpha)
    coef = p.inertia * seg.sample_qdd_rows + p.gravity_torque * alpha[:, None] * seg.sample_q_rows
    return LinearTorqueBounds(coef, p.gravity_torque * beta_min, p.gravity_torque * beta_max,
                              np.asarray(q_lo, float), np.asarray(q_hi, float), alpha)


def q_intervals(system: System, lp: PolytopeLP) -> tuple[np.ndarray, np.ndarray]:
    """[lo_k, hi_k] of q(t_k) over the polytope loaded in `lp` (2 d LPs)."""
    return lp.ranges(system.segment.sample_q_rows)


def certificate(system: System, A: np.ndarray, b: np.ndarray,
                slopes: np.ndarray | None = None) -> tuple[float, np.ndarray]:
    """The proven bound on max_k |u(t_k, omega)| over {A omega <= b}, and the slopes that prove it.

    The q intervals come from the polytope itself (2 d LPs). Every sample is
    bounded with its own chord slope and, if given, with `slopes` (the
    witness stored in a library: the slopes a polytope was built with); the
    smaller bound per sample is kept. Returns (inf, chord slopes) if unbounded.
    """
    lp = PolytopeLP(A, b)
    lo, hi = q_intervals(system, lp)
    chord = chord_slope(lo, hi) if np.all(np.isfinite(lo) & np.isfinite(hi)) else np.zeros(len(lo))
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        return np.inf, chord
    best_val = np.full(len(lo), np.inf)
    best_slope = chord.copy()
    for cand in ([chord] if slopes is None else [chord, np.asarray(slopes, dtype=float)]):
        bounds = linear_torque_bounds(system, lo, hi, cand)
        cmin, cmax = lp.ranges(bounds.coef)
        val = np.maximum(cmax + bounds.upper, -(cmin + bounds.lower))
        better = val < best_val
        best_val[better] = val[better]
        best_slope[better] = cand[better]
    return float(best_val.max()), best_slope


def band_rows(system: System, bounds: LinearTorqueBounds, margin: float = 1e-7) -> tuple[np.ndarray, np.ndarray]:
    """Rows (A, b) of {q_k in [q_lo, q_hi]} n {|linear bound_k| <= u_max - margin}.

    Any polytope inside these rows is certified: the band holds on the q
    intervals, and the linear bounds keep the torque within u_max.
    """
    h = system.segment.sample_q_rows
    u = system.u_max - margin
    A = np.vstack([h, -h, bounds.coef, -bounds.coef])
    b = np.concatenate([bounds.q_hi, -bounds.q_lo, u - bounds.upper, u + bounds.lower])
    return A, b


