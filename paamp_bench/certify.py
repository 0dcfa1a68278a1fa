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


def _chain(points: np.ndarray, upper: bool) -> np.ndarray:
    """The upper (or lower) convex chain of 2-D points, left to right (Andrew's monotone chain)."""
    sign = 1.0 if upper else -1.0
    pts = points[np.lexsort((sign * points[:, 1], points[:, 0]))][::-1]  # by x, best y first within an x
    pts = pts[np.unique(pts[:, 0], return_index=True)[1]]  # one point per x: the highest (lowest)
    out: list[np.ndarray] = []
    for p in pts:
        while len(out) >= 2:
            (ax, ay), (bx, by) = out[-2], out[-1]
            cross = (bx - ax) * (p[1] - ay) - (by - ay) * (p[0] - ax)
            if sign * cross >= 0:  # b is not strictly outside the chord a-p: drop it
                out.pop()
            else:
                break
        out.append(p)
    return np.array(out)


def chain_extreme(chain: np.ndarray, inertia: float, gravity: float, upper: bool) -> tuple[float, float]:
    """max (upper) or min (lower) of inertia F(theta) + gravity sin(theta) along a piecewise-linear chain.

    On a piece of slope s the derivative is inertia s + gravity cos(theta): the extremes sit at the ends
    of the piece or where cos(theta) = -inertia s / gravity, theta = +-arccos(.) + 2 pi j inside the
    piece (a piece may be wider than 2 pi). Returns (value, theta)."""
    sign = 1.0 if upper else -1.0
    best_val, best_theta = -np.inf, np.nan
    th, F = chain[:, 0], chain[:, 1]
    vals = sign * (inertia * F + gravity * np.sin(th))
    i = int(np.argmax(vals))
    best_val, best_theta = float(vals[i]), float(th[i])
    for (a, fa), (b, fb) in zip(chain[:-1], chain[1:]):
        s = (fb - fa) / (b - a)
        c = -inertia * s / gravity
        if abs(c) > 1.0:
            continue  # monotone on the piece: the ends decide
        base = np.arccos(c)
        for j in range(int(np.floor(a / (2 * np.pi))) - 1, int(np.ceil(b / (2 * np.pi))) + 1):
            for theta in (base + 2 * np.pi * j, -base + 2 * np.pi * j):
                if a < theta < b:
                    v = sign * (inertia * (fa + s * (theta - a)) + gravity * np.sin(theta))
                    if v > best_val:
                        best_val, best_theta = float(v), float(theta)
    return sign * best_val, best_theta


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

        self.h.deleteRows(1, np.array([self.m], dtype=np.int32))
        row = sp.csr_matrix(np.asarray(h, dtype=float)[None, :])
        self.h.addRow(0.0, 0.0, row.nnz, row.indices.astype(np.int32), row.data)
        self.h.changeColsCost(self.n, self._cols, np.asarray(g, dtype=float))

    def value(self, theta: float) -> tuple[float, float]:
        """(F(theta), a supergradient of F at theta)."""
        self.h.changeRowBounds(self.m, float(theta), float(theta))
        self.h.run()
        if self.h.getModelStatus() != self._optimal:
            raise ValueError(f"slice LP at q = {theta}: {self.h.modelStatusToString(self.h.getModelStatus())}")
        info = self.h.getInfo()
        return float(info.objective_function_value), float(self.h.getSolution().row_dual[self.m])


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
    p = seg.pendulum
    times = seg.sample_times if times is None else np.asarray(times, dtype=float)
    H, G = seg.q_rows(times), seg.qdd_rows(times)
    box = PolytopeLP(A, b)
    qlo, qhi = box.ranges(H)
    lps = 2 * len(times)
    sl = SliceLP(A, b)
    out = np.empty((4, len(times)))
    for k in range(len(times)):
        lo, hi = float(qlo[k]), float(qhi[k])
        sl.set_direction(H[k], G[k])
        # min u = -max(-I qdd - G sin q) = -max(I (-qdd) + G sin(-q)): the same search on (-q, -qdd)
        out[0, k], out[1, k], n1 = _slice_max(sl.value, lo, hi, p.inertia, p.gravity_torque, tol)
        sl.set_direction(-H[k], -G[k])
        v, th, n2 = _slice_max(sl.value, -hi, -lo, p.inertia, p.gravity_torque, tol)
        out[2, k], out[3, k] = -v, -th
        lps += n1 + n2
    return TorqueRange(times, out[0], out[1], out[2], out[3]), lps
