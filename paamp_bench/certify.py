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
from functools import lru_cache

import numpy as np

from .certificate import chain_extreme
from .certificate import convex_chain as _chain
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
    """u_k(omega) in [coef_k . omega + lower_k, coef_k . omega + upper_k] wherever q_k in [q_lo_k, q_hi_k],
    q_k = q_rows_k . omega (the samples, or any times)."""

    coef: np.ndarray  # (d, n)
    lower: np.ndarray  # (d,)
    upper: np.ndarray  # (d,)
    q_lo: np.ndarray  # (d,)
    q_hi: np.ndarray  # (d,)
    slopes: np.ndarray  # (d,) the band slopes alpha_k
    q_rows: np.ndarray  # (d, n) the rows h_k of q at the bounded times


def linear_torque_bounds(system: System, q_lo: np.ndarray, q_hi: np.ndarray,
                         slopes: np.ndarray | None = None, times: np.ndarray | None = None) -> LinearTorqueBounds:
    """The band linear bounds of the torque at every sample (or at `times`), given the q intervals.

    `slopes` defaults to the chord slopes; any slope gives a sound band.
    """
    seg = system.segment
    p = seg.pendulum
    H, G = (seg.sample_q_rows, seg.sample_qdd_rows) if times is None else (seg.q_rows(times), seg.qdd_rows(times))
    alpha = chord_slope(q_lo, q_hi) if slopes is None else np.asarray(slopes, dtype=float)
    beta_min, beta_max = band_offsets(q_lo, q_hi, alpha)
    coef = p.inertia * G + p.gravity_torque * alpha[:, None] * H
    return LinearTorqueBounds(coef, p.gravity_torque * beta_min, p.gravity_torque * beta_max,
                              np.asarray(q_lo, float), np.asarray(q_hi, float), alpha, H)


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


def band_rows(system: System, bounds: LinearTorqueBounds, margin: float | np.ndarray = 1e-7,
              pieces: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Rows (A, b) of {q_k in [q_lo, q_hi]} n {|linear bound_k| <= u_max - margin_k}.

    Any polytope inside these rows is certified at the bounds' times: the band holds on the q
    intervals, and the linear bounds keep the torque within u_max - margin.

    With `pieces` > 1, at a time whose interval has sin of one curvature, the side that curvature
    allows gets the chords of `pieces` equal sub-intervals instead of one band row (`_with_chords`).
    """
    h = bounds.q_rows
    u = system.u_max - np.broadcast_to(np.asarray(margin, dtype=float), bounds.q_lo.shape)
    if pieces > 1:
        return _with_chords(system, bounds, u, pieces)
    A = np.vstack([h, -h, bounds.coef, -bounds.coef])
    b = np.concatenate([bounds.q_hi, -bounds.q_lo, u - bounds.upper, u + bounds.lower])
    return A, b


def chords(lo: float, hi: float, pieces: int) -> tuple[np.ndarray, np.ndarray]:
    """(slopes, intercepts) of sin's chords on `pieces` equal sub-intervals of [lo, hi]."""
    nodes = np.linspace(lo, hi, pieces + 1)
    alpha = chord_slope(nodes[:-1], nodes[1:])
    return alpha, np.sin(nodes[:-1]) - alpha * nodes[:-1]


def adjacent_max(per_interval: np.ndarray) -> np.ndarray:
    """Per time t_j of J + 1 times, the larger of the values of its (one or two) intervals."""
    return np.maximum(np.concatenate([per_interval[:1], per_interval]),
                      np.concatenate([per_interval, per_interval[-1:]]))


def _with_chords(system: System, bounds: LinearTorqueBounds, u: np.ndarray, pieces: int):
    """`band_rows` with chord rows: where sin is convex on [lo_k, hi_k] (sin <= 0 there), sin lies below the
    piecewise-linear interpolant g of its values at `pieces` + 1 equal nodes, and g is the max of its chord
    lines (each chord lies below a convex function outside its own sub-interval), so the rows
    m l^2 qdd + m g l chord_i(q) <= u_max - margin for every i imply u <= u_max - margin on the interval;
    they replace the upper band row. Where sin is concave (sin >= 0) the same holds for the lower side
    with g the min of its chords. Elsewhere the band rows stay."""
    p = system.pendulum
    h, lo, hi = bounds.q_rows, bounds.q_lo, bounds.q_hi
    qdd = (bounds.coef - p.gravity_torque * bounds.slopes[:, None] * h) / p.inertia
    rows, rhs = [h, -h], [hi, -lo]
    for k in range(len(lo)):
        turns = np.floor(lo[k] / np.pi)  # sin keeps one sign on [j pi, (j + 1) pi]
        one_sign = hi[k] <= (turns + 1) * np.pi
        convex = one_sign and int(turns) % 2 == 1  # sin <= 0 on [j pi, (j + 1) pi] for odd j
        alpha, beta = chords(lo[k], hi[k], pieces)
        line = p.inertia * qdd[k] + p.gravity_torque * alpha[:, None] * h[k]  # m l^2 qdd + m g l alpha q
        pad = 1e-12 * p.gravity_torque
        if one_sign and convex:
            rows += [line, [-bounds.coef[k]]]
            rhs += [u[k] - p.gravity_torque * beta - pad, [u[k] + bounds.lower[k]]]
        elif one_sign:
            rows += [[bounds.coef[k]], -line]
            rhs += [[u[k] - bounds.upper[k]], u[k] + p.gravity_torque * beta - pad]
        else:
            rows += [[bounds.coef[k]], [-bounds.coef[k]]]
            rhs += [[u[k] - bounds.upper[k]], [u[k] + bounds.lower[k]]]
    return np.vstack(rows), np.concatenate([np.atleast_1d(np.asarray(r, dtype=float)) for r in rhs])




# ---- the exact counter-example oracle ------------------------------------------------------------
@dataclass(frozen=True)
class TorqueRange:
    """Exact extremes of u(t, omega) over a polytope at each time t (up to the LP tolerance).

    u_hi[k] = max over P of u(t_k), attained at q(t_k) = theta_hi[k]; u_lo, theta_lo the same for the min.
    """

    times: np.ndarray
    u_hi: np.ndarray
    theta_hi: np.ndarray
    u_lo: np.ndarray
    theta_lo: np.ndarray

    @property
    def worst(self) -> float:
        """max over the times of max |u| over P."""
        return float(np.max(np.maximum(self.u_hi, -self.u_lo)))


def exact_torque_range(system: System, A: np.ndarray, b: np.ndarray, times: np.ndarray | None = None,
                       lp: PolytopeLP | None = None) -> TorqueRange:
    """The exact max and min of u(t, omega) over P = {A omega <= b} at each time (default: the samples).

    With q(t) = h . omega and qdd(t) = g . omega, u = m l^2 qdd + m g l sin(q), and sin depends on q
    alone, so max_P u = max_theta m l^2 F(theta) + m g l sin(theta), F(theta) = max{g . omega : omega in P,
    h . omega = theta}: the upper edge of P's 2-D shadow under (h, g), concave and piecewise linear
    (the lower edge gives the min). The shadow is computed by support-function refinement (exact to the
    LP tolerance, about 1e-9 in the shadow's coordinates); each piece is then maximised in closed form.
    """
    from .graph import project_polygon

    seg = system.segment
    p = seg.pendulum
    times = seg.sample_times if times is None else np.asarray(times, dtype=float)
    lp = lp or PolytopeLP(A, b)
    H, G = seg.q_rows(times), seg.qdd_rows(times)
    out = np.empty((4, len(times)))
    for k in range(len(times)):
        shadow = project_polygon(A, b, np.vstack([H[k], G[k]]), lp=lp)
        out[0, k], out[1, k] = chain_extreme(_chain(shadow, True), p.inertia, p.gravity_torque, True)
        out[2, k], out[3, k] = chain_extreme(_chain(shadow, False), p.inertia, p.gravity_torque, False)
    return TorqueRange(times, out[0], out[1], out[2], out[3])


def worst_point(system: System, A: np.ndarray, b: np.ndarray, t: float, theta: float,
                upper: bool = True) -> np.ndarray | None:
    """A witness: omega in P with q(t) = theta and qdd(t) extreme, so u(t, omega) is the oracle's value."""
    seg = system.segment
    h, g = seg.q_rows(np.array([t]))[0], seg.qdd_rows(np.array([t]))[0]
    lp = PolytopeLP(np.vstack([A, h, -h]), np.concatenate([b, [theta + 1e-12, -theta + 1e-12]]))
    status, _, omega = lp.maximise(g if upper else -g)
    return omega if status == "optimal" else None


def _audit_one(args) -> tuple[float, float]:
    system_id, A, b, dense_times = args
    from .systems import get_system

    system = get_system(system_id)
    return fast_torque_range(system, A, b)[0].worst, fast_torque_range(system, A, b, dense_times)[0].worst


def torque_audit(library, points_per_segment: int = 51, workers: int | None = None) -> dict:
    """What the oracle says of a library: per polytope, the exact max |u| over it at the d sample times
    (the quantity the certificate bounds) and at `points_per_segment` evenly spaced times in [0, T]
    (exact at those times; between them it is not proved), beside the stored band certificates."""
    import os
    from concurrent.futures import ProcessPoolExecutor

    system = library.system
    dense = np.linspace(0.0, system.T, points_per_segment)
    jobs = [(system.id, A, b, dense) for A, b in library.polytopes()]
    workers = workers or min(len(jobs), os.cpu_count() or 1)
    if workers > 1:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            out = np.array(list(pool.map(_audit_one, jobs, chunksize=4)))
    else:
        out = np.array([_audit_one(j) for j in jobs])
    at_samples, at_dense = out[:, 0], out[:, 1]
    certs = library.certificates if library.certificates is not None else np.full(library.m, np.nan)
    u = system.u_max
    return {"exact_sample_worst": float(at_samples.max()), "polytopes_over_limit_at_samples":
            int((at_samples > u * (1 + 1e-9)).sum()),
            "certificate_max": float(np.max(certs)), "certificate_slack_median": float(np.median(certs - at_samples)),
            "dense_points_per_segment": int(points_per_segment), "exact_dense_worst": float(at_dense.max()),
            "exact_dense_worst_ratio": float(at_dense.max() / u),
            "polytopes_over_limit_dense": int((at_dense > u * (1 + 1e-9)).sum()), "m": int(library.m)}


# ---- the same oracle by one-dimensional branch-and-bound (few LPs) ----------------------------------
class SliceLP:
    """F(theta) = max{g . omega : A omega <= b, h . omega = theta} on one warm Highs object.

    Only the equality row's bounds and the objective change between solves. The dual of the
    equality row is a supergradient of the concave F (a subgradient of the convex min), which
    is what the branch-and-bound below bounds F with.
    """

    def __init__(self, A: np.ndarray, b: np.ndarray):
        import highspy

        from .lp import INF, highs_lp, new_highs

        self.m = len(b)
        self.n = A.shape[1]
        self.A, self.b = A, b  # for the fresh-solver fallback (`_fresh`)
        self.h = new_highs()
        self.h.setOptionValue("presolve", "off")
        rows = np.vstack([A, np.zeros(self.n)])
        self.h.passModel(highs_lp(np.zeros(self.n), rows, np.concatenate([np.full(self.m, -INF), [0.0]]),
                                  np.concatenate([b, [0.0]]), np.full(self.n, -INF), np.full(self.n, INF),
                                  maximize=True))
        self._cols = np.arange(self.n, dtype=np.int32)
        self._optimal = highspy.HighsModelStatus.kOptimal

    def set_direction(self, h: np.ndarray, g: np.ndarray) -> None:
        """Load the slice row h and the objective g (maximised)."""
        import scipy.sparse as sp

        self._h_row, self._g = np.asarray(h, dtype=float), np.asarray(g, dtype=float)
        self.h.deleteRows(1, np.array([self.m], dtype=np.int32))
        row = sp.csr_matrix(np.asarray(h, dtype=float)[None, :])
        self.h.addRow(0.0, 0.0, row.nnz, row.indices.astype(np.int32), row.data)
        self.h.changeColsCost(self.n, self._cols, np.asarray(g, dtype=float))

    def value(self, theta: float) -> tuple[float, float]:
        """(F(theta), a supergradient of F at theta)."""
        self.h.changeRowBounds(self.m, float(theta), float(theta))
        self.h.run()
        if self.h.getModelStatus() != self._optimal:  # a warm start can fail at a range's very end: cold
            self.h.clearSolver()
            self.h.run()
        if self.h.getModelStatus() != self._optimal:  # a numerical failure on a large thin polytope:
            self.h.setOptionValue("presolve", "on")  # once more, cold and presolved
            self.h.clearSolver()
            self.h.run()
            self.h.setOptionValue("presolve", "off")
        if self.h.getModelStatus() != self._optimal:
            return self._fresh(theta)
        info = self.h.getInfo()
        return float(info.objective_function_value), float(self.h.getSolution().row_dual[self.m])

    def _fresh(self, theta: float) -> tuple[float, float]:
        """The same slice LP in a new solver (scipy's HiGHS interface), for when the warm object fails
        numerically (it does, rarely, on polytopes of 150+ nearly parallel rows)."""
        from scipy.optimize import linprog

        res = linprog(-self._g, A_ub=self.A, b_ub=self.b, A_eq=self._h_row[None, :], b_eq=[float(theta)],
                      bounds=(None, None), method="highs")
        if res.status != 0:
            raise ValueError(f"slice LP at q = {theta}: {res.message}")
        # linprog minimises -g . omega: its equality marginal is d(min)/d(theta), so F' = -marginal
        return float(-res.fun), float(-res.eqlin.marginals[0])


def _slice_max(value, lo: float, hi: float, inertia: float, gravity: float, tol: float) -> tuple[float, float, int]:
    """max over [lo, hi] of inertia F + gravity sin for concave F known through value(theta) -> (F, slope).

    Branch-and-bound on theta: on [l, r] the two tangents at l and r bound F from above (a tent),
    whose exact maximum with the sine (chain_extreme) bounds the interval; an interval whose bound
    is within tol of the best value found is closed. Returns (max, argmax, LPs solved)."""
    def phi(theta, F):
        return inertia * F + gravity * np.sin(theta)

    ends = {lo: value(lo), hi: value(hi)} if hi > lo else {lo: value(lo)}
    lps = len(ends)
    best_theta = max(ends, key=lambda t: phi(t, ends[t][0]))
    best = phi(best_theta, ends[best_theta][0])
    if hi <= lo:
        return best, best_theta, lps
    stack = [(lo, hi)]
    while stack:
        l, r = stack.pop()
        (Fl, sl), (Fr, sr) = ends[l], ends[r]
        # the tangents' meeting point (inside [l, r] since F is concave); parallel tangents: the chord
        meet = l if abs(sl - sr) < 1e-14 else min(max((Fr - Fl + sl * l - sr * r) / (sl - sr), l), r)
        tent = np.array([[l, Fl], [meet, min(Fl + sl * (meet - l), Fr + sr * (meet - r))], [r, Fr]])
        tent = tent[np.concatenate([[True], np.diff(tent[:, 0]) > 0])]
        bound, theta = chain_extreme(tent, inertia, gravity, True)
        if bound <= best + tol or r - l < 1e-12:
            continue
        theta = min(max(theta, l + 1e-9 * (r - l)), r - 1e-9 * (r - l))  # split strictly inside
        ends[theta] = value(theta)
        lps += 1
        v = phi(theta, ends[theta][0])
        if v > best:
            best, best_theta = v, theta
        stack += [(l, theta), (theta, r)]
    return best, best_theta, lps


def fast_torque_range(system: System, A: np.ndarray, b: np.ndarray, times: np.ndarray | None = None,
                      tol: float = 1e-9) -> tuple[TorqueRange, int]:
    """exact_torque_range by one-dimensional branch-and-bound on q(t): the same extremes within `tol`
    (Nm), with a handful of slice LPs per time instead of the whole shadow. Returns (range, LPs)."""
    seg = system.segment
    times = seg.sample_times if times is None else np.asarray(times, dtype=float)
    out = np.empty((4, len(times)))
    lps = 0
    for k, extremes, n in _extremes_by_time(system, A, b, times, tol):
        out[:, k] = extremes
        lps += n
    return TorqueRange(times, out[0], out[1], out[2], out[3]), lps


def torque_within(system: System, A: np.ndarray, b: np.ndarray, limit: float, tol: float = 1e-9) -> bool:
    """Whether fast_torque_range(system, A, b).worst <= limit, stopping at the first sample time above
    it: the times are solved in the same order on the same warm solver, so every time solved gives the
    value fast_torque_range gives, and the answer is the same (a ValueError of the oracle propagates)."""
    for _, (u_hi, _, u_lo, _), _ in _extremes_by_time(system, A, b, system.segment.sample_times, tol):
        if not max(u_hi, -u_lo) <= limit:
            return False
    return True


def _extremes_by_time(system: System, A: np.ndarray, b: np.ndarray, times: np.ndarray, tol: float):
    """Per time t_k in order: (k, (max u, its q, min u, its q) over P, LPs solved)."""
    seg = system.segment
    p = seg.pendulum
    H, G = seg.q_rows(times), seg.qdd_rows(times)
    box = PolytopeLP(A, b)
    qlo, qhi = box.ranges(H)
    for k in np.flatnonzero(~(np.isfinite(qlo) & np.isfinite(qhi))):
        # on a few thin polytopes of about 200 rows a warm-started range LP ends in a solver error where a
        # cold one is optimal (system 7's continuous build: 1 of 191 polytopes, 2 of its 51 audit times)
        qlo[k], qhi[k] = -PolytopeLP(A, b).maximise(-H[k])[1], PolytopeLP(A, b).maximise(H[k])[1]
    if not (np.all(np.isfinite(qlo)) and np.all(np.isfinite(qhi))):
        # unbounded (or empty) in q(t_k): no finite range to search; a caller that drops rows (prune_rows)
        # then keeps the row, as for any failed oracle LP
        raise ValueError("the polytope is unbounded (or empty) in q at a sample time: no torque range")
    yield_lps = 2 * len(times)  # the range LPs, counted with the first time
    sl = SliceLP(A, b)
    for k in range(len(times)):
        # pull the ends in by 1e-8 of the range: the range LPs are exact only to the solver's feasibility
        # tolerance, and at the very ends the slice LP can then be infeasible (F is Lipschitz there,
        # so the extremes move by about 1e-8 times its slope)
        # (1e-6 where even a fresh solver finds a slice at 1e-8 infeasible: the extremes move by that
        # times F's slope, which only the rare polytopes of 150+ nearly parallel rows need; the oracle is
        # then exact only to that, and no library relies on it alone: the stored certificate decides)
        for rel in (1e-8, 1e-6):
            pad = rel * max(1.0, float(qhi[k] - qlo[k]))
            lo, hi = float(qlo[k]) + pad, float(qhi[k]) - pad
            if hi < lo:
                lo = hi = 0.5 * float(qlo[k] + qhi[k])
            try:
                sl.set_direction(H[k], G[k])
                # min u = -max(-I qdd - G sin q) = -max(I (-qdd) + G sin(-q)): the same search on (-q, -qdd)
                u_hi, th_hi, n1 = _slice_max(sl.value, lo, hi, p.inertia, p.gravity_torque, tol)
                sl.set_direction(-H[k], -G[k])
                v, th, n2 = _slice_max(sl.value, -hi, -lo, p.inertia, p.gravity_torque, tol)
            except ValueError:
                if rel == 1e-6:
                    raise
                continue
            yield k, (u_hi, th_hi, -v, -th), yield_lps + n1 + n2
            yield_lps = 0
            break


# ---- the stored certificate (paamp_bench/certificate.py checks it) -----------------------------------
def _support_with_duals(lp: PolytopeLP, c: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """(max c . omega over P, multipliers y >= 0 with A^T y = c and b^T y = that max, the argmax)."""
    status, value, x = lp.maximise(c)
    if status != "optimal":
        raise ValueError(f"support LP {status}")
    dual = np.asarray(lp.h.getSolution().row_dual, dtype=float)
    # HiGHS' sign convention depends on the sense; take the sign that reproduces c, then drop dust
    y = dual if np.linalg.norm(lp.A.T @ dual - c) <= np.linalg.norm(lp.A.T @ dual + c) else -dual
    y = np.where(y > 1e-13, y, 0.0)
    # polish on the support (a basis has at most n rows): solve A_S^T y_S = c, so the residual that the
    # check must absorb is rounding, not the simplex's dual tolerance
    S = np.flatnonzero(y)
    if len(S):
        y_S = np.linalg.lstsq(lp.A[S].T, c, rcond=None)[0]
        if np.all(y_S >= 0) and np.linalg.norm(lp.A[S].T @ y_S - c) < np.linalg.norm(lp.A.T @ y - c):
            y = np.zeros_like(y)
            y[S] = y_S
    return value, y, x


def shadow_lines(A: np.ndarray, b: np.ndarray, S: np.ndarray, lp: PolytopeLP,
                 tol: float = 1e-9) -> list[tuple[np.ndarray, np.ndarray]]:
    """The edges of P's exact shadow S P (2 x n map S) as (outward unit normal nu, multipliers y):
    support-function refinement as in `graph.project_polygon`, where the LP that confirms an edge
    (its normal's support adds no vertex) also gives the edge's multipliers."""
    from .graph import _convex_hull_2d

    pts, confirmed = [], {}
    for a in np.linspace(0, 2 * np.pi, 8, endpoint=False):
        d = np.array([np.cos(a), np.sin(a)])
        _, _, x = lp.maximise(S.T @ d)
        pts.append(S @ x)
    for _ in range(200):
        hull = _convex_hull_2d(np.array(pts))
        grew = False
        edges = {}
        for p0, p1 in zip(hull, np.roll(hull, -1, axis=0)):
            key = (round(p0[0], 12), round(p0[1], 12), round(p1[0], 12), round(p1[1], 12))
            e = p1 - p0
            normal = np.array([e[1], -e[0]])
            if np.linalg.norm(normal) < 1e-12:
                continue
            normal /= np.linalg.norm(normal)
            if key not in confirmed:
                value, y, x = _support_with_duals(lp, S.T @ normal)
                if value > normal @ p0 + tol:
                    pts.append(S @ x)
                    grew = True
                    continue
                confirmed[key] = (normal, y)
            edges[key] = confirmed[key]
        if not grew:
            return list(edges.values())
    raise ValueError("shadow refinement did not converge in 200 rounds")


def own_lines(A: np.ndarray, S: np.ndarray, tol: float = 1e-10) -> list[tuple[np.ndarray, np.ndarray]]:
    """The rows of A that are lines of the (q_t, qdd_t) plane itself, A_i = a h + c g: each one, with
    multiplier 1/|(a, c)| on its own row, is a certificate line (outward unit normal, y) at no LP cost.
    Band polytopes are built from such rows, so for them these lines alone usually prove the time."""
    coef, *_ = np.linalg.lstsq(S.T, A.T, rcond=None)  # (2, rows): A_i ~ S^T coef_i
    resid = np.linalg.norm(S.T @ coef - A.T, axis=0)
    scale = np.linalg.norm(coef, axis=0)
    out = []
    for i in np.flatnonzero((resid <= tol * np.linalg.norm(A, axis=1)) & (scale > 1e-12)):
        y = np.zeros(len(A))
        y[i] = 1.0 / scale[i]
        out.append((coef[:, i] / scale[i], y))
    return out


def band_lines(system: System, lp: PolytopeLP, S: np.ndarray, pieces: int = 1) -> list[tuple[np.ndarray, np.ndarray]]:
    """Certificate lines of P at one time, by LPs with their multipliers: P's exact q range [lo, hi]
    (supports of +-h) and the supports of +-(m l^2 qdd + m g l alpha q) for alpha the sine's chord slope
    on [lo, hi] and, with `pieces` > 1, on each of that many equal sub-intervals (2 + 2 (1 + pieces) LPs).
    Their polygon holds P's shadow; with the chord slope alone the torque on it is within the band
    bound m g l (max - min of sin q - alpha q on [lo, hi]) of its two supports, and the sub-intervals'
    slopes follow a polytope built with chords (`band_rows`). What a band polytope's rows prove at that
    time when `remove_redundant` dropped some of them as implied by other times."""
    p = system.pendulum
    lines = []
    hi, y_hi, _ = _support_with_duals(lp, S[0])
    lo_neg, y_lo, _ = _support_with_duals(lp, -S[0])
    lines += [(np.array([1.0, 0.0]), y_hi), (np.array([-1.0, 0.0]), y_lo)]
    slopes = np.concatenate([[float(chord_slope(-lo_neg, hi))], chords(-lo_neg, hi, pieces)[0] if pieces > 1 else []])
    for alpha in slopes:
        d = np.array([p.gravity_torque * alpha, p.inertia])
        scale = np.linalg.norm(d)
        for sign in (1.0, -1.0):
            _, y, _ = _support_with_duals(lp, sign * (S.T @ d))
            lines.append((sign * d / scale, y / scale))
    return lines


def needed_bounds(system: System, A: np.ndarray, b: np.ndarray, times: np.ndarray) -> np.ndarray:
    """Per time t_j, the bound on max |u| over P at t_j that keeps `continuous_bound` within u_max:
    u_max minus the larger interpolation term D^2/8 max|u''| of the two intervals at t_j (the margin a
    continuous-time region was built with covers it, so its band rows, and the exact shadow, meet it).
    u_max at every time if `times` do not span [0, T] (no continuous-time claim)."""
    times = np.asarray(times, dtype=float)
    if times[0] > 1e-12 or abs(times[-1] - system.T) > 1e-12:
        return np.full(len(times), system.u_max)
    return system.u_max - adjacent_max(continuous_bound(system, A, b, times, np.zeros(len(times)))[1])


# a subset of certificate lines whose polygon spans more q than this (rad) proves nothing here: the
# polytope's own shadow spans a few radians, and a nearly parallel pair of lines left by the pruning can
# put a vertex at q ~ 1e10, where the exact extremum's scan over the sine's periods never ends (seen on
# system 17, n = 8)
LINES_Q_SPAN_MAX = 1e3


def _lines_worst(system: System, lines, subset) -> float:
    """max |u| over the polygon of the certificate lines in `subset` (inf if it is unbounded, or spans
    more than `LINES_Q_SPAN_MAX` in q: then the subset proves nothing, and the pruning keeps the line)."""
    from .certificate import lines_to_vertices, polygon_torque_range, positively_spanning

    p = system.pendulum
    N = np.array([lines[i][0] for i in subset])
    if len(N) < 3 or not positively_spanning(N):
        return np.inf
    vertices = lines_to_vertices(N, np.array([lines[i][1] for i in subset]))
    if len(vertices) == 0 or np.ptp(vertices[:, 0]) > LINES_Q_SPAN_MAX:
        return np.inf
    hi, _, lo, _ = polygon_torque_range(vertices, p.inertia, p.gravity_torque)
    return max(hi, -lo)


def derive_certificate(system: System, A: np.ndarray, b: np.ndarray, times: np.ndarray | None = None,
                       prune: bool = True, own_rows: bool = False,
                       pieces: int = 1) -> list[tuple[float, np.ndarray, float, np.ndarray]]:
    """Certificate lines of one polytope, per time: if `own_rows`, the polytope's own rows in that time's
    plane (`own_lines`) when they alone prove the bound `needed_bounds` asks at that time (a band
    polytope's construction bound, no LP; the needed bound keeps the continuous-time bound within u_max),
    else those rows with `band_lines` (4, or 2 + 2 (1 + pieces), LPs) when together they prove it; else
    the edges of its exact shadow (their
    outward normals, offsets and LP multipliers), then, if `prune`, fewer lines while the polygon stays
    bounded and keeps three quarters of its torque slack (every second line at once while that works,
    then one by one). Returns (t, normal, offset, y) per line."""
    seg = system.segment
    times = seg.sample_times if times is None else np.asarray(times, dtype=float)
    lp = PolytopeLP(A, b)
    box = np.maximum(np.abs(system.box_lower), np.abs(system.box_upper))
    out, needed = [], None
    for j, (t, h, g) in enumerate(zip(times, seg.q_rows(times), seg.qdd_rows(times))):
        S = np.vstack([h, g])

        def as_line(nu, y):
            # the offset the check will prove: b^T y plus what the residual can change over the box
            offset = float(b @ y + np.abs(A.T @ y - S.T @ nu) @ box)
            return nu, offset + 1e-12 * (1.0 + abs(offset)), y

        if own_rows and needed is None:
            needed = needed_bounds(system, A, b, times)
        own = [as_line(nu, y) for nu, y in own_lines(A, S)] if own_rows else []
        if own and _lines_worst(system, own, range(len(own))) <= needed[j]:
            out += [(float(t), nu, c, y) for nu, c, y in own]  # the polytope's own rows prove it: no LP
            continue
        if own_rows:  # a few LPs before the whole shadow (40-100): P's band at this time
            band = own + [as_line(nu, y) for nu, y in band_lines(system, lp, S, pieces)]
            if _lines_worst(system, band, range(len(band))) <= needed[j]:
                out += [(float(t), nu, c, y) for nu, c, y in band]
                continue
        lines = [as_line(nu, y) for nu, y in shadow_lines(A, b, S, lp)]

        def worst(subset):
            return _lines_worst(system, lines, subset)

        keep = list(range(len(lines)))
        full = worst(keep)
        if prune and not own_rows and full <= system.u_max:  # own_rows: keep the exact shadow's bound
            allowed = system.u_max - 0.75 * (system.u_max - full)
            for parity in (1, 0, 1, 0):
                trial = [j for n, j in enumerate(keep) if n % 2 != parity]
                if len(trial) >= 3 and worst(trial) <= allowed:
                    keep = trial
            for i in list(keep):
                trial = [j for j in keep if j != i]
                if worst(trial) <= allowed:
                    keep = trial
        out += [(float(t), lines[i][0], lines[i][1], lines[i][2]) for i in keep]
    return out


def _derive_job(args):
    system_id, A, b, times, own_rows, pieces = args
    from .systems import get_system

    return derive_certificate(get_system(system_id), A, b, times, own_rows=own_rows, pieces=pieces)


def library_certificate(library, times: np.ndarray | None = None, workers: int | None = None,
                        progress: bool | None = None, own_rows: bool = False):
    """The Certificate of a whole library (every polytope at `times`, default the samples; `own_rows`:
    see `derive_certificate`)."""
    import os
    from concurrent.futures import ProcessPoolExecutor

    from .certificate import Certificate
    from .progress import progress_bar

    # a library built with chords (`band_rows`) is proved by lines of the same slopes where a row is gone
    pieces = int((library.meta.get("settings") or {}).get("pieces", 1)) if own_rows else 1
    jobs = [(library.system.id, A, b, times, own_rows, pieces) for A, b in library.polytopes()]
    workers = workers or min(len(jobs), os.cpu_count() or 1)
    desc = f"certificate system {library.system.id}"
    if workers > 1:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            per = list(progress_bar(pool.map(_derive_job, jobs, chunksize=2), total=len(jobs), desc=desc,
                                    enable=progress))
    else:
        per = [_derive_job(j) for j in progress_bar(jobs, total=len(jobs), desc=desc, enable=progress)]
    poly, time_, normal, offset, yl, yr, yv = [], [], [], [], [], [], []
    for i, lines in enumerate(per):
        start = int(library.row_start[i])
        for t, nu, c, y in lines:
            nz = np.flatnonzero(y)
            yl.append(np.full(len(nz), len(offset)))
            yr.append(start + nz)
            yv.append(y[nz])
            poly.append(i)
            time_.append(t)
            normal.append(nu)
            offset.append(c)
    return Certificate(np.array(poly, dtype=np.int64), np.array(time_), np.array(normal), np.array(offset),
                       np.concatenate(yl).astype(np.int64), np.concatenate(yr).astype(np.int64),
                       np.concatenate(yv))


# ---- continuous time: between the certified times ----------------------------------------------------
@lru_cache(maxsize=8192)
def _bernstein_to_interval(degree: int, a: float, b: float) -> np.ndarray:
    """Matrix R with local Bernstein coefficients = R @ global ones, for p(s) restricted to s in [a, b]
    and re-parameterised by u in [0, 1] (exact for polynomials of this degree). Kept per (degree, a, b),
    read-only: a library's intervals are the same for every polytope, and the solve was 7 % of its
    continuous certificate's time (system 7, cProfile)."""
    from .model import bernstein

    u = np.linspace(0.0, 1.0, degree + 1)
    R = np.linalg.solve(bernstein(degree, u), bernstein(degree, a + (b - a) * u))
    R.setflags(write=False)
    return R


def _derivative_coefficients(system: System) -> list[np.ndarray]:
    """Rows giving the Bernstein coefficients (in s = t / T) of q', q'', q''', q'''' from omega:
    q' = sum_i c_i b_{i,N}(s) and d/dt of a degree-p Bernstein form is p/T times its differences."""
    n, N, T = system.n, system.segment.degree, system.T
    C = np.zeros((N + 1, n))
    C[:, 1:] = np.eye(N + 1)
    out = [C]
    for p in range(N, max(N - 3, 0), -1):
        prev = out[-1]
        out.append(p / T * (prev[1:] - prev[:-1]))
    while len(out) < 4:
        out.append(np.zeros((1, n)))  # a derivative beyond the degree is 0
    return out


def _interval_coefficients(R: np.ndarray, s: np.ndarray) -> np.ndarray:
    """The Bernstein coefficient rows (intervals, degree + 1, n), on each interval [s_j, s_j+1] of the
    sorted s in [0, 1], of the polynomial whose global coefficient rows are R (`_bernstein_to_interval`)."""
    if len(R) == 1:  # a constant: its one coefficient on every interval
        return np.repeat(R[None], len(s) - 1, axis=0)
    return np.stack([_bernstein_to_interval(len(R) - 1, a, b) @ R for a, b in zip(s[:-1], s[1:])])


def _support_value(lp: PolytopeLP, c: np.ndarray) -> float:
    """max of c . omega over P, the optimal value only (fetching the argmax took about 40 % of the time
    per LP); inf when the LP does not end optimal, so that a bound using it is not proved."""
    import highspy

    lp.h.changeColsCost(lp.n, lp._idx, np.asarray(c, dtype=float))
    lp.h.run()
    return lp.h.getObjectiveValue() if lp.h.getModelStatus() == highspy.HighsModelStatus.kOptimal else np.inf


def _ranges(lp: PolytopeLP, C: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(min, max) of c . omega over P for every row c of C (`_support_value`): all minima first, then
    all maxima, so that each LP starts from a basis of the same sense."""
    lo = np.array([-_support_value(lp, -c) for c in C])
    return lo, np.array([_support_value(lp, c) for c in C])


# intervals per group in `_interval_peaks`: on three polytopes of system 7's continuous library (40
# intervals) groups of 4, 5, 8 and 10 needed 49 %, 44 %, 40 % and 41 % of the LPs of solving every coefficient
PEAK_GROUP = 8


def _interval_peaks(lp: PolytopeLP, R: np.ndarray, s: np.ndarray, group: int = PEAK_GROUP) -> tuple[np.ndarray, int]:
    """Per interval [s_j, s_j+1] of the sorted s in [0, 1]: the max over its Bernstein coefficients c_ij (of
    the polynomial with global coefficient rows R) and over omega in P of |c_ij . omega|; and the LPs solved.

    Exact, with fewer LPs than a pair per coefficient. The intervals are grouped `group` at a time, and
    restricting a group's Bernstein form to one of its intervals takes convex combinations of the group's
    coefficients (the subdivision matrix is nonnegative, its rows sum to 1), so the group's coefficient
    ranges over P bound every interval coefficient's max and min. An interval solves its coefficients' LPs
    in the order of those bounds and stops when the next bound is no larger than the largest value found:
    no coefficient left can exceed it. An interval's first coefficient is its start value, the previous
    interval's last, so a value solved there is reused."""
    J, width = len(s) - 1, len(R)
    if width == 1:  # a constant: one coefficient, the same on every interval
        lo, hi = _ranges(lp, R)
        return np.full(J, max(abs(lo[0]), abs(hi[0]))), 2
    ends = np.unique(np.concatenate([s[::group], s[-1:]]))
    groups = _interval_coefficients(R, ends)  # (groups, width, n)
    group_lo, group_hi = (v.reshape(-1, width) for v in _ranges(lp, groups.reshape(-1, R.shape[1])))
    lps, peaks, carried = 2 * group_lo.size, np.empty(J), {}
    for j in range(J):
        g = min(int(np.searchsorted(ends, s[j], side="right")) - 1, len(ends) - 2)
        span = ends[g + 1] - ends[g]
        S = _bernstein_to_interval(width - 1, (s[j] - ends[g]) / span, (s[j + 1] - ends[g]) / span)
        local = S @ groups[g]
        bounds = np.concatenate([S @ group_hi[g], -(S @ group_lo[g])])  # of max c . omega and max -c . omega
        known = {(0, side): v for side, v in carried.items()}  # the start coefficient, solved before
        best = max(known.values(), default=-np.inf)
        for o in np.argsort(-bounds, kind="stable"):
            if bounds[o] <= best:
                break
            i, side = int(o % width), int(o // width)
            if (i, side) not in known:
                known[(i, side)] = _support_value(lp, local[i] if side == 0 else -local[i])
                lps += 1
            best = max(best, known[(i, side)])
        peaks[j] = best
        carried = {side: v for (i, side), v in known.items() if i == width - 1}
    return peaks, lps


def continuous_bound(system: System, A: np.ndarray, b: np.ndarray, times: np.ndarray,
                     at_times: np.ndarray) -> tuple[float, np.ndarray]:
    """A proved bound on max over t in [0, T] and omega in P of |u(t, omega)|, from proved bounds at
    sorted times 0 = t_0 < ... < t_J = T.

    On [t_j, t_j+1] (length D), u minus its linear interpolant is at most D^2/8 max |u''| (the
    interpolation error bound), and u'' = m l^2 q'''' + m g l (cos q qdd - sin q qd^2), so
    |u''| <= m l^2 max|q''''| + m g l (max|qdd| + max qd^2). Each max over P and the interval is
    bounded by the largest |Bernstein coefficient| of that derivative restricted to the interval
    (the convex-hull property), each coefficient's range over P being two LPs. Returns (the bound,
    the bound per interval)."""
    p = system.pendulum
    times = np.asarray(times, dtype=float)
    if times[0] > 1e-12 or abs(times[-1] - system.T) > 1e-12 or np.any(np.diff(times) <= 0):
        raise ValueError("times must be sorted and span [0, T]")
    lp = PolytopeLP(A, b)
    # only the objective changes between these LPs, so the last basis stays primal feasible: primal
    # simplex re-optimises from it 20 % faster than HiGHS' default dual (system 7, same values to 4e-15)
    lp.h.setOptionValue("simplex_strategy", 4)
    rows = _derivative_coefficients(system)  # q', q'', q''', q''''
    # for q', q'' and q'''': per interval, the largest |Bernstein coefficient| over P (`_interval_peaks`)
    qd, qdd, q4 = (_interval_peaks(lp, rows[k], times / system.T)[0] for k in (0, 1, 3))
    M = p.inertia * q4 + p.gravity_torque * (qdd + qd**2)
    per = np.maximum(at_times[:-1], at_times[1:]) + M * np.diff(times) ** 2 / 8.0
    return float(per.max()), per


def _continuous_job(args) -> float:
    system_id, A, b, times, at_times = args
    from .systems import get_system

    return continuous_bound(get_system(system_id), A, b, times, at_times)[0]


def library_continuous_bounds(library, workers: int | None = None) -> np.ndarray:
    """continuous_bound of every polytope of a loaded library, from what its certificate proves at its
    certified times (which must include 0 and T); polytopes in `workers` processes (default: one per
    core), since each takes about 1200 LPs (0.35 s) on a 41-time library."""
    import os
    from concurrent.futures import ProcessPoolExecutor

    from .certificate import check_certificate

    _, times, table = check_certificate(library.certificate, library.system, library.A, library.b,
                                        library.row_start, by_time=True)
    jobs = [(library.system.id, A, b, times, table[i]) for i, (A, b) in enumerate(library.polytopes())]
    workers = workers or min(len(jobs), os.cpu_count() or 1)
    if workers > 1:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            return np.array(list(pool.map(_continuous_job, jobs, chunksize=4)))
    return np.array([_continuous_job(j) for j in jobs])
