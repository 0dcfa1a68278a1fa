"""IRIS with ellipsoids and exact separation, for W_d (docs/formats.md, "The `iris` decomposition").

W_d is an intersection of cylinders: the torque at time t_k depends on omega only through the two
numbers (q_k, qdd_k) = S_k omega, S_k = [h_k; g_k], and is feasible where

    -u_max <= m l^2 qdd + m g l sin(q) <= u_max,

a curved band B_k in the (q, qdd) plane. The obstacle of sample k is the cylinder over the band's
complement, so the IRIS step of Deits and Tedrake (the closest obstacle point in the metric of the
ellipsoid E = {d + B v : |v| <= 1}, and the hyperplane tangent to E's level set there) happens in
the plane: the metric of the cylinder over a planar set is that of the projected ellipse
S_k E, with centre S_k d and shape S_k B B^T S_k^T. In the plane the obstacle's closest remaining
point lies on one of the band's two boundary curves (the segment from the centre to any obstacle
point crosses a curve first), so the separation is a greedy pass over the curves sampled finely in
q: take the closest curve point not yet excluded, add the tangent line there, repeat. The curves
are drawn at u_max - margin, which absorbs what the sampling in q can miss.

Each line a q + b qdd <= c is the row (a h_k + b g_k) . omega <= c of the polytope. The polygon
Q_k = {lines of sample k} n S_k(box) then contains the polytope's shadow, and Q_k inside B_k is
checked exactly (`certificate.polygon_torque_range`: the upper and lower chains of Q_k against the sine in
closed form), so every polytope is certified at the samples by construction, and the stored
certificate (`certificate.py`, derived from the polytope itself) proves it again on load.

The ellipsoid is then re-grown as the maximum-volume ellipsoid inscribed in the polytope
(`mvie`, a log-det cone program solved by Clarabel through cvxpy: an interior-point method for
the exponential and PSD cones, exact to its tolerance in seconds for 5-6 dimensions and 30-60
rows), and the two steps alternate until the volume grows by less than `tol` (IRIS's loop).
`mvie_barrier` solves the same program by a dedicated barrier method in numpy, about 3x faster on
the 160-row band polytopes of the continuous-time method, which uses it (`BandSettings.mvie`).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import lru_cache

import numpy as np

from .certificate import lines_to_vertices, polygon_torque_range
from .decompose import box_rows
from .systems import System, get_system


@dataclass(frozen=True)
class IrisSettings:
    """Knobs of one IRIS region; stored in the library's meta."""

    margin: float = 1e-3  # the curves are drawn at u_max (1 - margin)
    rotate: bool = False  # cut along the tangent from the curve point to the ellipse that excludes most
    q_step: float = 2e-3  # spacing of the curve samples in q (rad)
    r0: float = 1e-3  # radius of the starting ball at the seed
    iterations: int = 12
    tol: float = 0.02  # stop when the ellipsoid's volume grows by less than this fraction
    pull: float = 1.0  # compact polytope: lines on the level set 1 + pull (rho - 1); 1 is IRIS itself
    max_rows: int | None = None  # row budget of a region (None: none)


def _vertices(lines: np.ndarray) -> np.ndarray:
    """Vertices of the bounded polygon {p : lines[:, :2] p <= lines[:, 2]}."""
    return lines_to_vertices(lines[:, :2], lines[:, 2])


@lru_cache(maxsize=64)
def _box_shadow(system_id: int, k: int) -> tuple[np.ndarray, np.ndarray]:
    """(lines, vertices) of the box's shadow S_k(box): a zonotope, one edge pair per box coordinate."""
    system = get_system(system_id)
    seg = system.segment
    S = np.vstack([seg.sample_q_rows[k], seg.sample_qdd_rows[k]])  # (2, n)
    lo, hi = system.box_lower, system.box_upper
    lines = []
    for gen in S.T:
        if np.linalg.norm(gen) < 1e-12:
            continue
        for nu in (np.array([gen[1], -gen[0]]), np.array([-gen[1], gen[0]])):
            nu = nu / np.linalg.norm(nu)
            w = nu @ S
            lines.append([*nu, float(np.sum(np.maximum(w * lo, w * hi)))])
    lines = np.array(lines)
    return lines, _vertices(lines)


@lru_cache(maxsize=64)
def _curves(system_id: int, k: int, margin: float, q_step: float) -> np.ndarray:
    """Points of the two boundary curves qdd = (+-u - m g l sin q) / (m l^2), u = u_max (1 - margin),
    sampled every q_step over the box shadow's q range and kept where they lie in the shadow."""
    system = get_system(system_id)
    p = system.pendulum
    lines, verts = _box_shadow(system_id, k)
    q = np.arange(verts[:, 0].min(), verts[:, 0].max() + q_step, q_step)
    u = system.u_max * (1.0 - margin)
    pts = np.vstack([np.column_stack([q, (s * u - p.gravity_torque * np.sin(q)) / p.inertia]) for s in (1, -1)])
    inside = np.all(pts @ lines[:, :2].T <= lines[:, 2], axis=1)
    return pts[inside]


def separating_lines(system: System, centre: np.ndarray, B: np.ndarray, settings: IrisSettings,
                     lam: float = 1.0) -> list[np.ndarray]:
    """Per sample k, the lines (a, b, c) of IRIS's greedy separation of the ellipse S_k E from the
    band's complement (the module docstring), gaps closed by the exact oracle (`close_gaps`); an
    entry is None where they could not be. Rows of the polytope: (a h_k + b g_k) . omega <= c."""
    seg = system.segment
    out = []
    for k in range(system.d):
        S = np.vstack([seg.sample_q_rows[k], seg.sample_qdd_rows[k]])
        c2 = S @ centre
        L = S @ B
        M = L @ L.T
        Minv = np.linalg.inv(M + 1e-14 * np.trace(M) * np.eye(2))
        pts = _curves(system.id, k, settings.margin, settings.q_step)
        diff = pts - c2
        dist = np.einsum("ij,jk,ik->i", diff, Minv, diff)
        order = np.argsort(dist)
        alive = np.ones(len(pts), dtype=bool)
        lines = []
        Lc = np.linalg.cholesky(M + 1e-14 * np.trace(M) * np.eye(2))
        Linv = np.linalg.inv(Lc)
        for j in order:
            if not alive[j]:
                continue
            nu, off = _best_cut(pts, alive, pts[j], c2, Minv, Linv, settings.rotate)
            if lam < 1.0:  # pull the line toward the ellipse: level set 1 + lam (rho - 1) instead of rho
                rho = float(np.sqrt(diff[j] @ Minv @ diff[j]))
                reach = float(np.linalg.norm(Lc.T @ nu))
                off = float(nu @ c2) + (1.0 + lam * (rho - 1.0)) * reach
            lines.append([nu[0], nu[1], off])
            alive &= pts @ nu < off
            if not alive.any():
                break
        out.append(close_gaps(system, k, np.array(lines).reshape(-1, 3), c2, Minv, settings))
    return out


def _best_cut(pts, alive, p, c2, Minv, Linv, rotate: bool):
    """The line through p that separates it from the ellipse: the tangent to the ellipse's level set
    at p (IRIS), or, if `rotate`, whichever of that and the two tangents from p to the ellipse itself
    excludes the most curve points still alive (the ellipse stays inside every choice)."""
    nu = Minv @ (p - c2)
    cands = [nu / np.linalg.norm(nu)]
    if rotate:
        pp = Linv @ (p - c2)
        rho2 = float(pp @ pp)
        if rho2 > 1.0 + 1e-9:
            perp = np.array([-pp[1], pp[0]])
            for sgn in (1.0, -1.0):
                t = pp / rho2 + sgn * np.sqrt(rho2 - 1.0) / rho2 * perp
                v = Linv.T @ t
                cands.append(v / np.linalg.norm(v))
    best, best_count = None, -1
    for v in cands:
        off = float(v @ p)
        count = int(np.count_nonzero(alive & (pts @ v >= off)))
        if count > best_count:
            best, best_count = (v, off), count
    return best


def lines_to_rows(system: System, lines: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """The polytope rows (a h_k + b g_k) . omega <= c of every sample's lines, each row normalised."""
    seg = system.segment
    A, b = [], []
    for k, ln in enumerate(lines):
        if len(ln) == 0:
            continue
        rows = ln[:, :1] * seg.sample_q_rows[k] + ln[:, 1:2] * seg.sample_qdd_rows[k]
        norm = np.linalg.norm(rows, axis=1)
        A.append(rows / norm[:, None])
        b.append(ln[:, 2] / norm)
    return np.vstack(A), np.concatenate(b)


def sample_polygon_range(system: System, k: int, lines: np.ndarray) -> tuple[float, float, float, float]:
    """(max u, argmax q, min u, argmin q) over Q_k = lines n S_k(box), exactly."""
    box_lines, _ = _box_shadow(system.id, k)
    p = system.pendulum
    return polygon_torque_range(_vertices(np.vstack([lines, box_lines])), p.inertia, p.gravity_torque)


def close_gaps(system: System, k: int, lines: np.ndarray, c2: np.ndarray, Minv: np.ndarray,
               settings: IrisSettings, cap: int = 20) -> np.ndarray | None:
    """The exact oracle on Q_k: while it finds a torque violation at q = theta (between the curve
    samples), add the line tangent to the ellipse's level set through the boundary curve point at
    theta, drawn at u_max (1 - margin). None if `cap` cuts do not close every gap."""
    p = system.pendulum
    u_cut = system.u_max * (1.0 - settings.margin)
    for _ in range(cap):
        hi, q_hi, lo, q_lo = sample_polygon_range(system, k, lines)
        if hi <= system.u_max and lo >= -system.u_max:
            return lines
        sign, theta = (1.0, q_hi) if hi - system.u_max >= -system.u_max - lo else (-1.0, q_lo)
        pt = np.array([theta, (sign * u_cut - p.gravity_torque * np.sin(theta)) / p.inertia])
        nu = Minv @ (pt - c2)
        nu /= np.linalg.norm(nu)
        lines = np.vstack([lines, [nu[0], nu[1], float(nu @ pt)]])
    return None


def mvie(A: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Maximum-volume inscribed ellipsoid {d + B v : |v| <= 1} of {A x <= b}:
    max log det B s.t. |B a_i| + a_i . d <= b_i (B symmetric PSD), a log-det cone program.

    Solved by Clarabel through cvxpy (an interior-point method for the PSD and exponential cones;
    SCS, a first-order method, if Clarabel fails), after moving the Chebyshev centre to the origin
    and scaling its ball to radius 1, without which Clarabel fails on some thin polytopes here.
    Returns (d, B) or None if both fail."""
    import cvxpy as cp

    from .lp import chebyshev_ball

    n = A.shape[1]
    norms = np.linalg.norm(A, axis=1)
    A, b = A / norms[:, None], b / norms
    c, r = chebyshev_ball(A, b)
    if c is None or not np.isfinite(r) or r <= 0:
        return None
    B = cp.Variable((n, n), PSD=True)
    d = cp.Variable(n)
    prob = cp.Problem(cp.Maximize(cp.log_det(B)), [cp.norm(A @ B, 2, axis=1) + A @ d <= (b - A @ c) / r])
    for solver in (cp.CLARABEL, cp.SCS):
        try:
            prob.solve(solver=solver)
        except cp.error.SolverError:
            continue
        if prob.status in ("optimal", "optimal_inaccurate") and B.value is not None:
            break
    else:
        return None
    w, V = np.linalg.eigh(0.5 * (B.value + B.value.T))
    Bv = (V * np.clip(w, 1e-9, None)) @ V.T
    # shrink a hair so that the (inaccurate) solution is strictly inside: |B a_i| + a_i . d <= b_i
    slack = (b - A @ c) / r - (np.linalg.norm(A @ Bv, axis=1) + A @ d.value)
    scale = 1.0 if slack.min() >= 0 else max(0.0, 1.0 + slack.min() / np.linalg.norm(A @ Bv, axis=1).max())
    return c + r * d.value, r * scale * Bv


@lru_cache(maxsize=None)
def _symmetric_indices(n: int) -> tuple[np.ndarray, ...]:
    """The upper-triangle entries beta of a symmetric n x n matrix (`np.triu_indices` order): rows, cols,
    their pairwise index grids (row-row, col-col, row-col, col-row) and w_k w_l / 2 of `logdet_hessian`;
    cached since the barrier asks for them at every Newton step."""
    rows, cols = np.triu_indices(n)
    w = np.where(rows == cols, 1.0, 2.0)
    grids = tuple(np.ix_(a, c) for a, c in ((rows, rows), (cols, cols), (rows, cols), (cols, rows)))
    return rows, cols, grids, 0.5 * np.outer(w, w)


def logdet_hessian(Binv: np.ndarray) -> np.ndarray:
    """The Hessian of -log det B in the upper-triangle entries beta of a symmetric B (`np.triu_indices`
    order), given B^-1: P^T (B^-1 kron B^-1) P with vec(B) = P beta, without forming the kron. Entry
    (k, l) sums B^-1[i, i'] B^-1[j, j'] over the one or two positions (i, j) of beta_k and (i', j') of
    beta_l in B: w_k w_l / 2 (X + Y), X = B^-1[r_k, r_l] B^-1[c_k, c_l], Y = B^-1[r_k, c_l] B^-1[c_k, r_l],
    w = 1 on the diagonal and 2 off it."""
    _, _, (rr, cc, rc, cr), weight = _symmetric_indices(len(Binv))
    return weight * (Binv[rr] * Binv[cc] + Binv[rc] * Binv[cr])


def mvie_barrier(A: np.ndarray, b: np.ndarray, gap: float = 1e-6, growth: float = 10.0,
                 max_newton: int = 300) -> tuple[np.ndarray, np.ndarray] | None:
    """The same maximum-volume inscribed ellipsoid as `mvie`, by a dedicated barrier method in numpy:

        min  -t log det B - sum_i log(tau_i^2 - |B a_i|^2),   tau_i = b_i - a_i . d > 0,

    over d and the p = n(n+1)/2 entries beta of the symmetric B: the second-order cone's
    self-concordant barrier for |B a_i| <= tau_i (parameter 2 per row) and log det B's, so damped
    Newton steps (backtracking keeps B positive definite and every cone strictly inside) centre in a
    few steps. t grows `growth`-fold per centring (10: on 90 band polytopes of system 7's continuous
    build 1.4x faster than 5, the same log det B to 1e-11) until the barrier's bound on the gap in log det B,
    2 rows / t, is below `gap`; only the last centring is made exact. Each centring starts in the
    coordinates of the current ellipsoid (x = d + B y, where it is the unit ball at 0): the central
    path does not change under that affine map, and the Newton systems stay well scaled however
    thin the polytope. The result is the cone program's optimum to `gap`, without cvxpy's
    canonicalisation. Same normalisation and return as `mvie`, which also answers when the last
    centring ends with a Newton decrement above 1e-6 (stalled, or the Newton budget spent)."""
    from .lp import chebyshev_ball

    n = A.shape[1]
    given = A, b
    norms = np.linalg.norm(A, axis=1)
    A, b = A / norms[:, None], b / norms
    c, r = chebyshev_ball(A, b)
    if c is None or not np.isfinite(r) or r <= 0:
        return None
    b0 = (b - A @ c) / r  # >= 1: the unit ball at the origin is inside
    rows, cols = _symmetric_indices(n)[:2]
    p, diag = len(rows), rows == cols
    index = np.zeros((n, n), dtype=int)  # B = beta[index]
    index[rows, cols] = index[cols, rows] = np.arange(p)
    identity = np.where(diag, 1.0, 0.0)
    d_k, B_k = np.zeros(n), 0.5 * np.eye(n)  # the current ellipsoid: |B a_i| = 1/2 < 1 <= tau_i

    t, newton, centred = 1.0, 0, False
    while newton <= max_newton:
        last = 2.0 * len(b0) / t < gap
        # its coordinates: rows a_i^T B_k, offsets b_i - a_i . d_k; there it is B = I, d = 0
        Ak, bk = A @ B_k, b0 - A @ d_k
        M = np.zeros((len(bk), n, p))  # d(B a_i)/d beta = M_i, so |B a_i|^2 has gradient 2 M_i^T B a_i
        M[:, rows, np.arange(p)] = Ak[:, cols]
        M[:, cols, np.arange(p)] += np.where(diag, 0.0, Ak[:, rows])
        MtM = np.matmul(M.transpose(0, 2, 1), M).reshape(len(bk), p * p)

        def value(beta: np.ndarray, d: np.ndarray) -> float:
            B = beta[index]
            tau = bk - Ak @ d
            V = Ak @ B
            q = tau * tau - np.einsum("ia,ia->i", V, V)
            if tau.min() <= 0 or q.min() <= 0:
                return np.inf
            try:
                L = np.linalg.cholesky(B)
            except np.linalg.LinAlgError:
                return np.inf
            return -2.0 * t * np.log(np.diag(L)).sum() - np.log(q).sum()

        beta, d = identity.copy(), np.zeros(n)
        for _ in range(50):  # centring
            B = beta[index]
            Binv = np.linalg.inv(B)
            V = Ak @ B
            tau = bk - Ak @ d
            q = tau * tau - np.einsum("ia,ia->i", V, V)
            # M_i^T V_i entry (r, c): a_r V_c + a_c V_r off the diagonal, a_r V_r on it (M's two nonzeros)
            MtV = Ak[:, cols] * V[:, rows] + np.where(diag, 0.0, Ak[:, rows] * V[:, cols])
            Gi = np.hstack([MtV, tau[:, None] * Ak]) * (2.0 / q)[:, None]
            grad = Gi.sum(axis=0)
            grad[:p] -= t * np.where(diag, 1.0, 2.0) * Binv[rows, cols]  # d log det B / d beta
            H = Gi.T @ Gi
            H[:p, :p] += 2.0 * (MtM.T @ (1.0 / q)).reshape(p, p)
            H[:p, :p] += t * logdet_hessian(Binv)
            H[p:, p:] -= 2.0 * (Ak.T / q) @ Ak
            try:
                step = -np.linalg.solve(H, grad)
            except np.linalg.LinAlgError:
                step = -np.linalg.lstsq(H, grad, rcond=None)[0]
            decrement = -grad @ step
            newton += 1
            # only the last centring must be exact; before it a rough centre is a good start
            if decrement < (1e-10 if last else 1e-2) or newton > max_newton:
                break
            f0, alpha = -t * np.linalg.slogdet(B)[1] - np.log(q).sum(), 1.0  # value(beta, d), known here
            while value(beta + alpha * step[:p], d + alpha * step[p:]) > f0 - 0.01 * alpha * decrement:
                alpha *= 0.5
                if alpha < 1e-10:
                    break
            if alpha < 1e-10:
                break
            beta, d = beta + alpha * step[:p], d + alpha * step[p:]
        # centred: the decrement bounds how far t f0 + phi is above its minimum, so 1e-6 is far inside the
        # gap. 1e-10 is aimed at, but t log det B is ~1e9 on the last centring and the line search cannot
        # resolve a decrease below ~1e-7: 14-18 % of a continuous build's MVIEs stalled (or spent the 50
        # steps) at 1e-10-4e-8 and went to Clarabel before this rule
        centred = last and decrement < 1e-6
        d_k, B_k = d_k + B_k @ d, B_k @ beta[index]
        if last:
            break
        t = min(t * growth, 2.0 * len(b0) / gap * 1.0001)
    if not centred:
        return mvie(*given)
    U, S, _ = np.linalg.svd(B_k)  # the same ellipsoid with a symmetric B: (B_k B_k^T)^(1/2)
    B = (U * S) @ U.T
    slack = b0 - (np.linalg.norm(A @ B, axis=1) + A @ d_k)
    scale = 1.0 if slack.min() >= 0 else max(0.0, 1.0 + slack.min() / np.linalg.norm(A @ B, axis=1).max())
    return c + r * d_k, r * scale * B

MVIE_SOLVERS = {"clarabel": mvie, "barrier": mvie_barrier}


def compact_polytope(system: System, centre: np.ndarray, B: np.ndarray, settings: IrisSettings):
    """The polytope of the ellipsoid's separating lines pulled toward it (`settings.pull`), box rows
    added and redundant rows removed, or None where the oracle could not close a gap."""
    from .lp import remove_redundant

    lines = separating_lines(system, centre, B, settings, settings.pull)
    if any(ln is None for ln in lines):
        return None
    A, b = lines_to_rows(system, lines)
    base_A, base_b = box_rows(system)
    A, b = remove_redundant(np.vstack([base_A, A]), np.concatenate([base_b, b]))
    worst = max(max(r[0], -r[2]) for r in (sample_polygon_range(system, k, ln) for k, ln in enumerate(lines)))
    return {"A": A, "b": b, "lines": lines, "polygon_worst": worst}


def iris_region(system: System, seed: np.ndarray, settings: IrisSettings | None = None) -> dict | None:
    """One IRIS region from a seed in W_d under a row budget.

    IRIS proper alternates the separation (lines through the closest curve points) and the MVIE
    until the volume grows by less than `tol`. After each MVIE the compact polytope of that ellipsoid
    is formed (`compact_polytope`); the last one within `max_rows` rows is returned, so the
    ellipsoid grows as far as the row budget allows. None if not even the first one fits."""
    settings = settings or IrisSettings()
    base_A, base_b = box_rows(system)
    centre, B = np.asarray(seed, float), settings.r0 * np.eye(system.n)
    best, logdet = None, -np.inf
    for it in range(settings.iterations):
        lines = separating_lines(system, centre, B, settings)
        if any(ln is None for ln in lines):
            break
        A, b = lines_to_rows(system, lines)
        e = mvie(np.vstack([base_A, A]), np.concatenate([base_b, b]))
        if e is None:
            break
        centre, B = e
        new_logdet = float(np.linalg.slogdet(B)[1])
        poly = compact_polytope(system, centre, B, settings)
        if poly is not None and (settings.max_rows is None or len(poly["b"]) <= settings.max_rows):
            best = dict(poly, centre=centre, B=B, iterations=it + 1)
        elif best is not None:
            break  # the budget is spent: larger ellipsoids only need more rows
        if new_logdet - logdet < np.log1p(settings.tol):
            break
        logdet = new_logdet
    return best


# ---- ellipsoid-grown band polytopes: IRIS under a row budget of four rows per sample -------------
@dataclass(frozen=True)
class BandSettings:
    """Knobs of one `ellipsoid-band` region; stored in the library's meta."""

    start_widths: tuple[float, ...] = (0.1, 0.2, 0.4)  # q half-widths (rad) of the first band around the seed
    scales: tuple[float, ...] = (1.2, 1.6, 2.2, 3.0)  # interval half-widths, in units of the ellipsoid's
    iterations: int = 10
    tol: float = 0.02  # stop when the ellipsoid's volume grows by less than this fraction
    prune: bool = True
    prune_margin: float = 5e-8  # a q-interval row is dropped only if the exact oracle keeps |u| <= u_max - margin
    # (Nm; the band rows themselves hold |u| <= u_max - 1e-7, `certify.band_rows`)
    start: str = "grow"  # "certified-band": no growth, the seed's certified-band polytope (then pruned)
    times: int = 0  # 0: band rows at the d samples; J > 1: at J uniform times on [0, T], proved for all t
    margin_rounds: int = 4  # continuous mode: rebuilds with the margins the interpolation bound asks for
    mvie: str = "clarabel"  # the MVIE solver: "clarabel" (`mvie`) or "barrier" (`mvie_barrier`), same optimum
    # keep the seed inside: every interval holds q_k(seed) and a candidate that cuts the seed off is refused,
    # so a region cannot drift onto one already grown (IRIS's own rule; without it 27-57 % of the committed
    # continuous regions left their seeds and piled onto the same few large regions)
    contain_seed: bool = False
    # chords per band side where sin keeps one curvature on a time's interval (`certify.band_rows`); 1: the band
    pieces: int = 1
    # the barrier MVIE's bound on the gap in log det B. continuous-band uses 1e-4 (`decompose`), 200x below
    # the growth's stopping tolerance log 1.02: on 8 seeds of system 7 the same regions to 4 digits of their
    # W_d share as with 1e-6, 15 % faster (three fewer centrings)
    mvie_gap: float = 1e-6


def band_times(system: System, settings: BandSettings) -> np.ndarray:
    """The times the band rows hold at: the samples, or J uniform times on [0, T]."""
    if settings.times:
        return np.linspace(0.0, system.T, settings.times)
    return system.segment.sample_times


def band_polytope(system: System, q_lo: np.ndarray, q_hi: np.ndarray, times: np.ndarray | None = None,
                  margin: float | np.ndarray = 1e-7, pieces: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """box n {q_k in [q_lo_k, q_hi_k]} n {the chord-slope band of those intervals, |u| <= u_max - margin_k}:
    four rows per time (3 + `pieces` where a side follows sin by chords), inside W_d at every one of
    `times` (default: the samples) by construction (`certify.band_rows`)."""
    from .certify import band_rows, linear_torque_bounds

    base_A, base_b = box_rows(system)
    A, b = band_rows(system, linear_torque_bounds(system, q_lo, q_hi, times=times), margin, pieces)
    return np.vstack([base_A, A]), np.concatenate([base_b, b])


def _grown(system: System, q_lo: np.ndarray, q_hi: np.ndarray, times, margin, solver: str = "clarabel",
           pieces: int = 1, gap: float = 1e-6):
    """(log det B, A, b, centre, B) of the band polytope of the intervals and its MVIE, or None."""
    A, b = band_polytope(system, q_lo, q_hi, times, margin, pieces)
    e = mvie_barrier(A, b, gap=gap) if solver == "barrier" else MVIE_SOLVERS[solver](A, b)
    if e is None:
        return None
    return float(np.linalg.slogdet(e[1])[1]), A, b, e[0], e[1]


def prune_rows(system: System, A: np.ndarray, b: np.ndarray, candidates: np.ndarray, limit: float):
    """Drop, one at a time in order, each candidate row whose removal keeps the exact torque range
    (`certify.fast_torque_range`, the counter-example oracle) within `limit` at every sample. The
    polytope only grows; each step is proved by the oracle, and the stored certificate proves the
    result again on load."""
    from .certify import torque_within

    keep = np.ones(len(b), dtype=bool)
    for i in candidates:
        keep[i] = False
        try:
            within = torque_within(system, A[keep], b[keep], limit)
        except ValueError:  # an LP of the oracle failed (a very thin polytope): not proved, keep the row
            within = False
        if not within:
            keep[i] = True
    return A[keep], b[keep]


def _grow_band(system: System, seed: np.ndarray, settings: BandSettings, times: np.ndarray, margin):
    """IRIS's alternation with band rows (see `band_region`); returns (iterations, A, b, centre, B) or None."""
    seed = np.asarray(seed, float)
    h = system.segment.q_rows(times)
    q_seed = h @ seed

    def grown(lo, hi):
        if settings.contain_seed:
            lo, hi = np.minimum(lo, q_seed), np.maximum(hi, q_seed)
        cand = _grown(system, lo, hi, times, margin, settings.mvie, settings.pieces, settings.mvie_gap)
        if cand is None or (settings.contain_seed and np.any(cand[1] @ seed > cand[2] + 1e-9)):
            return None
        return cand

    best = None
    for w in settings.start_widths:
        cand = grown(q_seed - w, q_seed + w)
        if cand is not None and (best is None or cand[0] > best[0]):
            best = cand
    if best is None:
        return None
    it = 0
    for it in range(1, settings.iterations + 1):
        start = best
        mid, half = h @ start[3], np.linalg.norm(h @ start[4], axis=1)
        for s in settings.scales:
            cand = grown(mid - s * half, mid + s * half)
            if cand is not None and cand[0] > best[0]:
                best = cand
        if best[0] - start[0] < np.log1p(settings.tol):
            break
    return (it, *best[1:])


def _certified_band(system: System, seed: np.ndarray):
    """The `certified-band` polytope of a seed (`decompose.build_one`), as (0, A, b, centre, B) with the
    Chebyshev ball for the ellipsoid, or None."""
    from .decompose import DecomposeSettings, build_one

    done = build_one((system.id, "certified-band", 0, 0, np.asarray(seed, float), DecomposeSettings()))
    if done is None:
        return None
    return 0, done["A"], done["b"], done["centre"], done["radius"] * np.eye(system.n)


def _interpolation_terms(system: System, A: np.ndarray, b: np.ndarray, times: np.ndarray) -> np.ndarray:
    """Per interval [t_j, t_j+1], D^2/8 max|u''| over P (`certify.continuous_bound` with zero bounds at
    the times, which it adds the term to)."""
    from .certify import continuous_bound

    return continuous_bound(system, A, b, times, np.zeros(len(times)))[1]


def _margins_for(terms: np.ndarray) -> np.ndarray:
    """Per time, the larger interpolation term of its two intervals: the margin below u_max at the times
    that makes the torque proved within u_max between them."""
    from .certify import adjacent_max

    return adjacent_max(terms)


def _interval_rows(system: System, A: np.ndarray) -> np.ndarray:
    """Indices of the q-interval rows (+-h_k at a sample) of A: the band rows need them only where the
    polytope's own q range would otherwise be wider than the interval."""
    h = system.segment.sample_q_rows
    unit_h = h / np.linalg.norm(h, axis=1, keepdims=True)
    unit_A = A / np.linalg.norm(A, axis=1, keepdims=True)
    return np.flatnonzero(np.max(np.abs(unit_A @ unit_h.T), axis=1) > 1 - 1e-12)


def band_region(system: System, seed: np.ndarray, settings: BandSettings | None = None) -> dict | None:
    """One `ellipsoid-band` region: IRIS's alternation with the separation replaced by band rows.

    Start (`start` "grow"): the band polytope of q_k(seed) +- w for each start width, keeping the
    largest MVIE ("certified-band": the seed's certified-band polytope, and no growth). Then
    alternate: from the MVIE {d + B v : |v| <= 1}, whose q_k ranges are h_k . d +- |B h_k|, form the
    band polytope of the intervals h_k . d +- s |B h_k| for each scale s, and keep the one whose MVIE is
    largest, until the volume grows by less than `tol`. Last, `prune_rows` drops the rows the exact
    oracle shows are not needed (most are q-interval rows: the band holds on the polytope's own,
    smaller q range). Four rows per sample at most, so d = 11 samples give at most 44 + box rows.

    Continuous mode (`times` = J): band rows at J uniform times with margins mu_j below u_max, where
    mu_j is (10 % above) the interpolation bound D^2/8 max|u''| of the intervals at t_j over the region
    (`certify.continuous_bound`); the region is regrown with those margins until u_max - mu plus the
    interpolation bound is within u_max on every interval, so |u(t)| <= u_max is proved for every t
    in [0, T] from the band rows alone (at most `margin_rounds` rebuilds, else None)."""
    from .certify import fast_torque_range
    from .lp import remove_redundant

    settings = settings or BandSettings()
    times = band_times(system, settings)
    margin = np.full(len(times), 1e-7)
    for _ in range(max(1, settings.margin_rounds if settings.times else 1)):
        grown = _certified_band(system, seed) if settings.start == "certified-band" else \
            _grow_band(system, seed, settings, times, margin)
        if grown is None:
            return None
        it, A, b, centre, B = grown
        if not settings.times:
            break
        # the bound at each time is the band's own, u_max - margin (what the certificate's own rows prove);
        # on each interval `continuous_bound` adds the interpolation term to the larger of its two
        terms = _interpolation_terms(system, A, b, times)
        at = system.u_max - margin + 1e-9
        bound = float(np.max(np.maximum(at[:-1], at[1:]) + terms))
        if bound <= system.u_max * (1.0 - 1e-6):
            break
        margin = np.maximum(margin, 1.1 * _margins_for(terms) + 1e-7)
    else:
        return None
    # once, on the region kept: a redundant row changes no LP value of the interpolation bound above
    A, b = remove_redundant(A, b)
    rows_before = len(b)
    if settings.prune and not settings.times:
        A, b = prune_rows(system, A, b, _interval_rows(system, A), system.u_max - settings.prune_margin)
    try:
        worst = fast_torque_range(system, A, b)[0].worst
    except ValueError:  # the oracle's LPs fail on this polytope (numerically empty or flat): no region
        return None
    out = {"A": A, "b": b, "centre": centre, "B": B, "iterations": it, "rows_before_prune": rows_before,
           "polygon_worst": worst}
    if settings.times:
        out["margins"] = margin
        out["continuous_bound"] = bound
    return out


# ---- coverage-driven seeding: the library ----------------------------------------------------------
@dataclass(frozen=True)
class SeedingSettings:
    """Where the seeds come from and when to stop; stored in the library's meta."""

    pool_all: int = 20_000  # seed sample of W_d (not the held-out reference sample)
    pool_near: int = 5_000  # seed samples near x0 and near xf
    seed_torque_fraction: float = 0.95  # a seed keeps this much torque margin
    max_polytopes: int = 60
    target_all: float = 0.95
    target_near: float = 0.98
    batch: int = 2  # seeds grown in parallel per round
    near_weight: float = 1.0  # a near pool's shortfall counts this many times when the next seed is picked
    # regions from the free-fall seeds (`decompose.seed_omegas`, random order) first: "" none, "grow" grown
    # from them, "certified-band" their certified-band polytopes (pruned, when the regions are band regions)
    free_fall_first: str = ""
    # once every pool meets its target, grow on to the budget (the pool furthest below full coverage
    # first) instead of stopping: the targets order the seeds, the budget ends the growth
    grow_on: bool = False


def _region_job(args):
    system_id, seed, settings = args
    import warnings

    warnings.filterwarnings("ignore", message="Solution may be inaccurate")
    grow = band_region if isinstance(settings, BandSettings) else iris_region
    return grow(get_system(system_id), seed, settings)


def seed_pools(system: System, seed: int, seeding: SeedingSettings, workers: int = 1) -> dict[str, np.ndarray]:
    """The seed samples of W_d (all, near x0, near xf), drawn with the build seed, so disjoint from the
    held-out reference sample (`coverage.REFERENCE_SEED`); only points with a torque margin are kept.
    Drawn in batches of 50 000 proposal points (`coverage.Proposal`: the box up to n = 7, then the
    curvature parallelepiped) on `workers` processes: the same points as one process (the batch size
    changes only how many proposal points are counted as drawn), about 2x faster on 2 cores, where
    batches of 10^6 points gained nothing (the draw is memory-bound)."""
    from .coverage import reference_sample

    pools = {}
    for region, count in (("all", seeding.pool_all), ("x0", seeding.pool_near), ("xf", seeding.pool_near)):
        pts, _ = reference_sample(system, count, region, seed=seed, batch=50_000, workers=workers)
        pools[region] = pts[system.segment.max_abs_torque(pts) <= seeding.seed_torque_fraction * system.u_max]
    return pools


def iris_library(system: System, seed: int = 0, settings: IrisSettings | BandSettings | None = None,
                 seeding: SeedingSettings | None = None, workers: int = 1,
                 progress: bool | None = None) -> tuple[list[dict], dict]:
    """Coverage-driven IRIS: if `free_fall_first`, grow regions from the free-fall seeds first; then from
    seed points no region covers yet, near x0 and xf first (the pool furthest below its target, near
    pools weighted), until every pool meets its target (with `grow_on`, on from the pool furthest below
    full coverage) or the polytope budget is spent; then drop regions that cover no seed point alone.

    Returns the regions (dicts of `iris_region`, with the seed) and build facts."""
    from concurrent.futures import ProcessPoolExecutor

    from .progress import progress_bar

    settings = settings or IrisSettings()
    seeding = seeding or SeedingSettings()
    pools = seed_pools(system, seed, seeding, workers)
    if isinstance(settings, BandSettings) and settings.times and settings.contain_seed:
        # a region must hold its seed at every band time, so the seed needs the torque margin there too
        times = band_times(system, settings)
        limit = seeding.seed_torque_fraction * system.u_max
        pools = {k: v[np.abs(system.segment.torque(v, times)).max(axis=-1) <= limit] for k, v in pools.items()}
    covered = {k: np.zeros(len(v), dtype=bool) for k, v in pools.items()}
    tried = {k: np.zeros(len(v), dtype=bool) for k, v in pools.items()}
    rng = np.random.default_rng([seed, system.id, 7])
    regions: list[dict] = []
    failed = 0
    targets = {"all": seeding.target_all, "x0": seeding.target_near, "xf": seeding.target_near}
    bar = progress_bar(None, total=seeding.max_polytopes, desc=f"iris system {system.id}", enable=progress)
    pool_exec = ProcessPoolExecutor(max_workers=workers) if workers > 1 else None

    def grow(seeds: np.ndarray, how) -> None:
        nonlocal failed
        jobs = [(system.id, sd, how) for sd in seeds]
        results = list(pool_exec.map(_region_job, jobs)) if pool_exec else [_region_job(j) for j in jobs]
        for sd, res in zip(seeds, results):
            if res is None:
                failed += 1
                continue
            res["seed"] = sd
            regions.append(res)
            bar.update(1)
            for k, pts in pools.items():
                covered[k] |= np.all(pts @ res["A"].T <= res["b"] + 1e-9, axis=1)

    try:
        if seeding.free_fall_first:
            # free-fall seeds (u = 0) lie mid-band, where regions grow largest; random points of W_d
            # mostly lie near its boundary, since W_d is thin
            from .decompose import DecomposeSettings, seed_omegas

            first, _ = seed_omegas(system, DecomposeSettings())
            first = first[rng.permutation(len(first))][:seeding.max_polytopes]
            first_settings = settings
            if seeding.free_fall_first == "certified-band" and isinstance(settings, BandSettings):
                first_settings = replace(settings, start="certified-band")
            step = max(seeding.batch, workers)
            for start in range(0, len(first), step):
                grow(first[start:start + step], first_settings)
        while len(regions) < seeding.max_polytopes:
            short = {k: targets[k] - covered[k].mean() for k in pools}
            if seeding.grow_on and max(short.values()) <= 0:
                short = {k: 1.0 - covered[k].mean() for k in pools}
            region = max(short, key=lambda k: short[k] * (1.0 if k == "all" else seeding.near_weight))
            if short[region] <= 0:
                break
            open_ = np.flatnonzero(~covered[region] & ~tried[region])
            if len(open_) == 0:
                break
            picks = rng.choice(open_, size=min(seeding.batch, len(open_), seeding.max_polytopes - len(regions)),
                               replace=False)
            tried[region][picks] = True
            grow(pools[region][picks], settings)
    finally:
        bar.close()
        if pool_exec:
            pool_exec.shutdown()
    # drop regions that cover no seed point alone, smallest first
    member = np.array([np.concatenate([np.all(p @ r["A"].T <= r["b"] + 1e-9, axis=1) for p in pools.values()])
                       for r in regions])
    keep = np.ones(len(regions), dtype=bool)
    for i in np.argsort(member.sum(axis=1)):
        others = member[keep & (np.arange(len(regions)) != i)]
        if not np.any(member[i] & ~others.any(axis=0)):
            keep[i] = False
    facts = {"seed_pool_coverage": {k: round(float(v.mean()), 4) for k, v in covered.items()},
             "regions_grown": len(regions), "regions_dropped": int((~keep).sum()), "seeds_failed": failed}
    return [r for r, k in zip(regions, keep) if k], facts
