"""Decomposition: System -> PolytopeLibrary (paper Sec. V-B; certificate: docs/formats.md, "The certificate").

Seeds. Each seed is an omega fitted to a free-fall (u = 0) trajectory
(`SegmentModel.fit_free_fall`) started from a grid state (q0, qd0) with
q0 in linspace(-pi, pi, 13) and qd0 in linspace(-7, 7, 13) (169 states; the
swing-up needs about 6.3 rad/s at the bottom). A seed is used only if it lies
in the domain box and its sampled torque is at most 0.9 u_max.

Method `paper`, our exact reading of the IRIS-NP variant:

1. P = the domain box (2 n rows); r = r0 = 0.02; the sphere is centred at the seed.
2. Sample K = 64 n points uniformly on the sphere of radius r. Keep those in P.
   If none is in P, the region has stopped growing: go to 4.
3. Every kept point that violates the torque limit at a sample time is a
   counter-example. In random order, for each one still inside P: walk the
   ray from the seed to it (32 steps, then 30 bisection steps) to the last
   feasible point p_b before the first violation, and add the hyperplane
   tangent to the sphere through p_b: a = (p_b - seed)/|p_b - seed|,
   a . omega <= a . p_b (IRIS's separating plane with the ellipsoid held at a
   ball). Then r <- 1.25 r and repeat from 2, until r exceeds the box diagonal.
3b. With ellipsoids (`metric="ellipsoid"`, the default; `"ball"` stops after 3):
   E = {d + B v : |v| <= 1}, the maximum-volume inscribed ellipsoid of P
   (`iris.mvie`, Clarabel); P rebuilt from the box by steps 2-3 on the
   surfaces of s E, s = 1, 1.25, ... (as IRIS rebuilds its polytope from each
   new ellipsoid), each plane tangent to E's level set through p_b,
   a = M (p_b - d), M = (B B^T)^-1, the ray from d where d is feasible (else
   from the seed); repeated while the MVIE's volume grows by 2 % or more (at
   most 6 rounds). P is then the paper's polytope as written: sampling misses
   violations, so it is not sound (`uncut_audit`).
4. Remove redundant rows; certify (chord-band bound, `certify`). With
   ellipsoids, the exact oracle first: while `certify.fast_torque_range` finds
   max |u(t_k)| over P above u_max (1 - 1e-5), for every such sample and sign
   its witness w, bisect from the MVIE's centre toward w to the last point with
   |u| <= 0.5 u_max at every sample (the cut margin: cutting at |u| = u_max
   converges too slowly, measured: 1.04 u_max after 20 rounds on a system-8
   polytope) and cut there, tangent to the ellipsoid's level set; at most 20
   rounds. Where that does not converge (the fallback, and the only step of the
   ball variant) the polytope is cut by the band rows of its own q intervals
   (certified by construction); the cut is iterated `refine` times, each time
   with the intervals of the previous cut, keeping the largest Chebyshev ball.
   A polytope whose ball radius falls below 1e-4 is dropped.

Method `certified-band`: for each seed and width w in (0.15, 0.3, 0.6, 1.2) rad,
P_w = box n band_rows(q_k(seed) +- w), certified by construction; refined as in
4; the w with the largest Chebyshev ball is kept.

Both are deterministic given (system, method, seed): every random draw comes
from numpy's default_rng([seed, seed_index]).
"""

from __future__ import annotations

import os
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from .certify import band_rows, certificate, linear_torque_bounds, q_intervals
from .errors import InputError
from .library import PolytopeLibrary
from .lp import PolytopeLP, chebyshev_ball, remove_redundant
from .systems import System, get_system

METHODS = ("paper", "certified-band", "iris", "ellipsoid-band", "continuous-band")
# the method of the default library (results/libraries/system-K.npz): the largest library proved inside W_d
# at the samples with the fewest rows per polytope (README, "The libraries on the same queries")
DEFAULT_METHOD = "ellipsoid-band"


def library_role(method: str) -> str:
    """The library role (file name, `library.library_path`) a method's build is committed under."""
    return {DEFAULT_METHOD: "default", "continuous-band": "continuous"}.get(method, method)


@dataclass(frozen=True)
class DecomposeSettings:
    """Knobs of the decomposition; stored in the library's meta."""

    q0_grid: int = 13
    qd0_grid: int = 13
    qd0_max: float = 7.0
    seed_torque_fraction: float = 0.9
    r0: float = 0.02
    growth: float = 1.25
    samples_per_dim: int = 64
    refine: int = 3
    min_radius: float = 1e-4
    band_widths: tuple[float, ...] = (0.15, 0.3, 0.6, 1.2)
    # method `paper` with ellipsoids (steps 3b and 4 of the module docstring); margins are fractions of u_max
    metric: str = "ellipsoid"
    ellipsoid_rounds: int = 6
    volume_tol: float = 0.02
    oracle_cuts: int = 20
    oracle_margin: float = 1e-5
    cut_margin: float = 0.5


def box_rows(system: System) -> tuple[np.ndarray, np.ndarray]:
    n = system.n
    return np.vstack([np.eye(n), -np.eye(n)]), np.concatenate([system.box_upper, -system.box_lower])


def grid_states(settings: DecomposeSettings) -> np.ndarray:
    q0 = np.linspace(-np.pi, np.pi, settings.q0_grid)
    qd0 = np.linspace(-settings.qd0_max, settings.qd0_max, settings.qd0_grid)
    return np.array([(a, b) for a in q0 for b in qd0])


def seed_omegas(system: System, settings: DecomposeSettings) -> tuple[np.ndarray, np.ndarray]:
    """Free-fall seeds of the grid states that lie in the box and well inside W_d."""
    seg = system.segment
    states = grid_states(settings)
    seeds = np.array([seg.fit_free_fall(x) for x in states])
    ok = system.in_box(seeds) & (seg.max_abs_torque(seeds) <= settings.seed_torque_fraction * system.u_max)
    return seeds[ok], states[ok]


def _first_violation(system: System, seed: np.ndarray, p: np.ndarray, tol: float = 0.0) -> np.ndarray:
    """Last feasible point (|u(t_k)| <= u_max + tol) on the segment seed -> p before its first violation."""
    ts = np.linspace(0.0, 1.0, 33)[1:]
    pts = seed + ts[:, None] * (p - seed)
    bad = ~system.feasible(pts, tol)
    j = int(np.argmax(bad))
    lo, hi = (ts[j - 1] if j > 0 else 0.0), ts[j]
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        if system.feasible(seed + mid * (p - seed), tol):
            lo = mid
        else:
            hi = mid
    return seed + lo * (p - seed)


def _tangent_row(centre: np.ndarray, shape_inv: np.ndarray | None, pb: np.ndarray) -> tuple[np.ndarray, float] | None:
    """The half-space tangent at pb to the level set through pb of the ellipsoid {(x-c)^T M (x-c) <= 1}
    (M = shape_inv; a ball if None): a . x <= a . pb with a = M (pb - c) / |M (pb - c)| (IRIS's
    separating plane); None if pb is the centre."""
    a = pb - centre if shape_inv is None else shape_inv @ (pb - centre)
    norm = np.linalg.norm(a)
    if norm < 1e-12:
        return None
    a /= norm
    return a, float(a @ pb)


def _expand(system: System, centre: np.ndarray, B: np.ndarray | None, rows_A: list, rows_b: list,
            rng: np.random.Generator, settings: DecomposeSettings, origin: np.ndarray) -> int:
    """Steps 2-3 on the ball of radius r0 at the centre (B None) or on the ellipsoid E = {centre + B v :
    |v| <= 1}: counter-examples on the surfaces of s E, s growing by `growth` per round (from r0 for the
    ball, from 1 for E) until no sample is left inside P or s E outgrows the box; each counter-example
    still inside P becomes the plane tangent to E's level set at the last feasible point of the ray from
    `origin`. Appends the planes to rows_A, rows_b; returns the number of surfaces sampled."""
    n = system.n
    k = settings.samples_per_dim * n
    diagonal = float(np.linalg.norm(system.box_upper - system.box_lower))
    if B is None:
        shape_inv, s, s_max = None, settings.r0, diagonal
    else:
        shape_inv, s = np.linalg.inv(B @ B.T), 1.0
        s_max = diagonal / float(np.linalg.eigvalsh(B @ B.T)[0]) ** 0.5
    rounds = 0
    while s <= s_max:
        rounds += 1
        u = rng.standard_normal((k, n))
        pts = (centre + s * u / np.linalg.norm(u, axis=1, keepdims=True) if B is None
               else centre + s * (u / np.linalg.norm(u, axis=1, keepdims=True)) @ B.T)
        Acur, bcur = np.vstack(rows_A), np.concatenate(rows_b)
        inside = np.all(pts @ Acur.T <= bcur, axis=1)
        if not inside.any():
            break
        for p in pts[inside & ~system.feasible(pts)]:
            Acur, bcur = np.vstack(rows_A), np.concatenate(rows_b)
            if np.any(Acur @ p > bcur):
                continue  # already separated by a plane added this round
            row = _tangent_row(centre, shape_inv, _first_violation(system, origin, p))
            if row is not None:
                rows_A.append(row[0][None, :])
                rows_b.append(np.array([row[1]]))
        s *= settings.growth
    return rounds


def iris_sphere(system: System, seed: np.ndarray, rng: np.random.Generator,
                settings: DecomposeSettings) -> tuple[np.ndarray, np.ndarray, dict]:
    """Steps 1-3 (and 3b with ellipsoids) of the `paper` method: separating planes from an expanding sphere
    at the seed; then, if settings.metric is "ellipsoid", rounds of the same expansion on the polytope's
    maximum-volume inscribed ellipsoid (`iris.mvie`) until its volume grows by less than volume_tol."""
    A, b = box_rows(system)
    rows_A, rows_b = [A], [b]
    rounds = _expand(system, seed, None, rows_A, rows_b, rng, settings, seed)
    info = {"rounds": rounds, "ellipsoid_rounds": 0}
    if settings.metric != "ellipsoid":
        return np.vstack(rows_A), np.concatenate(rows_b), info
    from .iris import mvie

    log_det = -np.inf
    for _ in range(settings.ellipsoid_rounds):
        A, b = remove_redundant(np.vstack(rows_A), np.concatenate(rows_b))
        found = mvie(A, b)
        if found is None:
            break
        centre, B = found
        new = float(np.linalg.slogdet(B)[1])
        if new - log_det < np.log1p(settings.volume_tol):
            break
        log_det = new
        # bisect toward the ellipsoid's centre where it is feasible (IRIS-NP), else toward the seed;
        # IRIS rebuilds the polytope from the box with each new ellipsoid (P_{j+1} from E_j alone), so
        # that it can grow along the ellipsoid's long axes, which the ball's planes had cut short
        origin = centre if system.feasible(centre[None, :])[0] else seed
        rows_A, rows_b = list(box_rows(system)[0:1]), list(box_rows(system)[1:2])
        info["rounds"] += _expand(system, centre, B, rows_A, rows_b, rng, settings, origin)
        info["ellipsoid_rounds"] += 1
    return np.vstack(rows_A), np.concatenate(rows_b), info


def oracle_cuts(system: System, A: np.ndarray, b: np.ndarray, centre: np.ndarray, B: np.ndarray,
                settings: DecomposeSettings) -> tuple[np.ndarray, np.ndarray, int, bool]:
    """Step 4 with the exact oracle: while `certify.fast_torque_range` finds max |u(t_k)| over P above
    u_max (1 - oracle_margin) at some samples, take for each such sample and sign its witness w
    (`certify.worst_point`), bisect from the ellipsoid's centre toward w to the last point with
    |u| <= u_max (1 - oracle_margin) at every sample, and cut there, tangent to the ellipsoid's level set;
    at most oracle_cuts rounds. Returns (A, b, rounds, proved): proved means the oracle's last answer is
    within the margin (the stored certificate proves it again)."""
    from .certify import fast_torque_range, worst_point

    limit = system.u_max * (1.0 - settings.oracle_margin)
    shape_inv = np.linalg.inv(B @ B.T)
    if not system.feasible(centre[None, :], limit - system.u_max)[0]:
        return A, b, 0, False
    for rounds in range(settings.oracle_cuts + 1):
        tr = fast_torque_range(system, A, b)[0]
        over = [(k, up) for k in range(len(tr.times)) for up, v in ((True, tr.u_hi[k]), (False, -tr.u_lo[k]))
                if v > limit]
        if not over:
            return A, b, rounds, True
        if rounds == settings.oracle_cuts:
            break
        new_A, new_b = [A], [b]
        for k, up in over:
            w = worst_point(system, A, b, float(tr.times[k]), float(tr.theta_hi[k] if up else tr.theta_lo[k]), up)
            row = None if w is None else _tangent_row(
                centre, shape_inv, _first_violation(system, centre, w, -settings.cut_margin * system.u_max))
            if row is not None:
                new_A.append(row[0][None, :])
                new_b.append(np.array([row[1]]))
        if len(new_A) == 1:
            break
        A, b = remove_redundant(np.vstack(new_A), np.concatenate(new_b))
    return A, b, rounds, False


def refine_certified(system: System, base_A: np.ndarray, base_b: np.ndarray,
                     A: np.ndarray, b: np.ndarray, settings: DecomposeSettings):
    """Iterate P_{t+1} = base n band_rows(intervals(P_t)); keep the largest certified ball.

    Each P_{t+1} is certified by construction. (A, b) is the starting P_0, which
    need not be certified itself.
    """
    best = None
    cur_A, cur_b = A, b
    for _ in range(settings.refine):
        lp = PolytopeLP(cur_A, cur_b)
        lo, hi = q_intervals(system, lp)
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            break
        bounds = linear_torque_bounds(system, lo, hi)
        extra_A, extra_b = band_rows(system, bounds)
        cur_A, cur_b = np.vstack([base_A, extra_A]), np.concatenate([base_b, extra_b])
        centre, radius = chebyshev_ball(cur_A, cur_b)
        if centre is None or radius < settings.min_radius:
            break
        if best is None or radius > best[3]:
            best = (cur_A, cur_b, centre, radius, bounds.slopes)
    return best


def finish_polytope(system: System, A: np.ndarray, b: np.ndarray, settings: DecomposeSettings,
                    slopes: np.ndarray | None = None):
    """Redundancy removal, Chebyshev ball and certificate; None if degenerate or uncertified."""
    A, b = remove_redundant(A, b)
    centre, radius = chebyshev_ball(A, b)
    if centre is None or not np.isfinite(radius) or radius < settings.min_radius:
        return None
    cert, slopes = certificate(system, A, b, slopes)
    if not cert <= system.u_max:
        return None
    return A, b, centre, radius, cert, slopes


def _oracle_finish(system: System, A: np.ndarray, b: np.ndarray, settings: DecomposeSettings, info: dict):
    """Step 4 with ellipsoids: the oracle's cuts from the polytope's maximum-volume inscribed ellipsoid
    (`oracle_cuts`); the finished polytope, or None where they do not converge (the band cut follows)."""
    from .certify import fast_torque_range
    from .iris import mvie

    found = mvie(A, b)
    if found is None:
        return None
    A, b, info["oracle_cuts"], proved = oracle_cuts(system, A, b, *found, settings)
    if not proved:
        return None
    A, b = remove_redundant(A, b)
    centre, radius = chebyshev_ball(A, b)
    if centre is None or not np.isfinite(radius) or radius < settings.min_radius:
        return None
    # the oracle's bound; `certify.library_certificate` then derives the stored, checkable certificate
    return A, b, centre, radius, fast_torque_range(system, A, b)[0].worst, None


UNCUT_AUDIT_POINTS = 2000


def audit_uncut(system: System, A: np.ndarray, b: np.ndarray, seed_value: int, index: int,
                points: int = UNCUT_AUDIT_POINTS) -> tuple[float, float] | None:
    """One uncut `paper` polytope audited: the exact oracle's max |u| at the samples over u_max
    (`certify.fast_torque_range`) and the fraction of `points` hit-and-run points (stream
    [seed, index, 1]) where |u(t_k)| > u_max at some sample; None if it is degenerate."""
    from .certify import fast_torque_range
    from .library import sample_polytope

    centre, radius = chebyshev_ball(A, b)
    if centre is None or radius < DecomposeSettings.min_radius:
        return None
    worst = fast_torque_range(system, A, b)[0].worst / system.u_max
    pts = sample_polytope(A, b, points, np.random.default_rng([seed_value, index, 1]), centre)
    return float(worst), float(np.mean(system.segment.max_abs_torque(pts) > system.u_max))


def build_one(args) -> dict | None:
    """Build (and certify) the polytope of one seed; runs in a worker process. For `paper` the result
    also holds the audit of the polytope before step 4 (`audit_uncut`), and a seed whose polytope is
    dropped returns only that (`dropped`)."""
    system_id, method, seed_value, index, seed, settings = args
    system = get_system(system_id)
    rng = np.random.default_rng([seed_value, index])
    t0 = time.perf_counter()
    base_A, base_b = box_rows(system)
    info: dict = {}
    if method == "paper":
        A, b, info = iris_sphere(system, seed, rng, settings)
        A, b = remove_redundant(A, b)
        info["uncut"] = audit_uncut(system, A, b, seed_value, index)
        done = finish_polytope(system, A, b, settings)
        info["cut"] = False
        if done is None and settings.metric == "ellipsoid":
            done = _oracle_finish(system, A, b, settings, info)
        if done is None:
            best = refine_certified(system, A, b, A, b, settings)
            info["cut"] = True
            done = None if best is None else finish_polytope(system, best[0], best[1], settings, best[4])
    elif method == "certified-band":
        q_seed = system.segment.sample_q_rows @ seed
        best = None
        for w in settings.band_widths:
            start_bounds = linear_torque_bounds(system, q_seed - w, q_seed + w)
            start_A, start_b = band_rows(system, start_bounds)
            start_A, start_b = np.vstack([base_A, start_A]), np.concatenate([base_b, start_b])
            centre, radius = chebyshev_ball(start_A, start_b)
            cand = (start_A, start_b, centre, radius, start_bounds.slopes) if centre is not None else None
            refined = refine_certified(system, base_A, base_b, start_A, start_b, settings)
            for c in (cand, refined):
                if c is not None and c[3] >= settings.min_radius and (best is None or c[3] > best[3]):
                    best = c
        done = None if best is None else finish_polytope(system, best[0], best[1], settings, best[4])
    else:
        raise InputError(f"unknown decomposition method {method!r}: choose from {METHODS}")
    if done is None:
        return {"index": index, "dropped": True, "uncut": info["uncut"]} if "uncut" in info else None
    A, b, centre, radius, cert, slopes = done
    return {"index": index, "A": A, "b": b, "centre": centre, "radius": radius, "certificate": cert,
            "slopes": slopes,
            "seed": seed, "seconds": time.perf_counter() - t0, **info}


def decompose(system: System | int, method: str = DEFAULT_METHOD, seed: int = 0,
              settings: DecomposeSettings | None = None, workers: int | None = None,
              progress: bool | None = None, max_polytopes: int | None = None,
              coverage_target: float | None = None) -> PolytopeLibrary:
    """Build the certified polytope library of a system (parallel over seeds). For the coverage-seeded
    methods (iris, ellipsoid-band, continuous-band) `max_polytopes` replaces the region budget and
    `coverage_target` the seed pools' coverage targets (all and near x0/xf alike; 1 grows until the
    budget or the pools run out); both are stored in the library's meta with the other seeding settings."""
    from .progress import progress_bar

    system = system if isinstance(system, System) else get_system(system)
    if method not in METHODS:
        raise InputError(f"unknown decomposition method {method!r}: choose from {', '.join(METHODS)}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise InputError(f"seed must be a non-negative integer, got {seed!r}")
    if max_polytopes is not None and (isinstance(max_polytopes, bool) or not isinstance(max_polytopes, (int, np.integer))
                                      or max_polytopes < 1):
        raise InputError(f"max_polytopes must be a positive integer, got {max_polytopes!r}")
    if coverage_target is not None and not (isinstance(coverage_target, (int, float, np.floating))
                                            and 0 < coverage_target <= 1):
        raise InputError(f"coverage_target must be in (0, 1], got {coverage_target!r}")
    if method in ("iris", "ellipsoid-band", "continuous-band"):
        return _decompose_iris(system, method, int(seed), workers or min(2, os.cpu_count() or 1), progress,
                               max_polytopes, coverage_target)
    if max_polytopes is not None or coverage_target is not None:
        raise InputError(f"method {method} has no region budget (its seeds are a fixed grid): --max-polytopes "
                         "and --coverage-target apply to iris, ellipsoid-band and continuous-band")
    settings = settings or DecomposeSettings()
    if method == "paper" and settings.metric == "ellipsoid":
        _require_conic(method)
    t0 = time.perf_counter()
    seeds, states = seed_omegas(system, settings)
    jobs = [(system.id, method, int(seed), i, s, settings) for i, s in enumerate(seeds)]
    workers = workers or min(len(jobs), os.cpu_count() or 1)
    results: list[dict | None] = []
    if workers > 1:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            it = pool.map(build_one, jobs, chunksize=1)
            results = list(progress_bar(it, total=len(jobs), desc=f"decompose system {system.id}", enable=progress))
    else:
        results = [build_one(j) for j in progress_bar(jobs, desc=f"decompose system {system.id}", enable=progress)]
    kept = [r for r in results if r is not None and not r.get("dropped")]
    uncut = [(r["index"], *r["uncut"]) for r in results if r is not None and r.get("uncut") is not None]
    if not kept:
        raise RuntimeError(f"decomposition of system {system.id} produced no certified polytope")
    A = np.vstack([r["A"] for r in kept])
    b = np.concatenate([r["b"] for r in kept])
    row_start = np.concatenate([[0], np.cumsum([len(r["b"]) for r in kept])]).astype(np.int64)
    build_seconds = time.perf_counter() - t0
    meta = {
        "method": method,
        "seed": int(seed),
        "settings": {k: (list(v) if isinstance(v, tuple) else v) for k, v in settings.__dict__.items()},
        "seeds_tried": len(jobs),
        "seeds_dropped": len(jobs) - len(kept),
        "cut_polytopes": int(sum(bool(r.get("cut")) for r in kept)),
        "oracle_cut_polytopes": int(sum(r.get("oracle_cuts") is not None and not r.get("cut") for r in kept)),
        "oracle_cuts_median": float(np.median([r["oracle_cuts"] for r in kept if "oracle_cuts" in r] or [0])),
        "build_seconds": round(build_seconds, 3),
        "workers": workers,
        "seed_states": states[[r["index"] for r in kept]].tolist(),
    }
    if uncut:
        meta["uncut_audit"] = _uncut_summary(uncut, UNCUT_AUDIT_POINTS)
    return PolytopeLibrary(
        system, A, b, row_start, meta,
        seeds=np.array([r["seed"] for r in kept]),
        centres=np.array([r["centre"] for r in kept]),
        radii=np.array([r["radius"] for r in kept]),
        certificates=np.array([r["certificate"] for r in kept]),
        band_slopes=(None if any(r["slopes"] is None for r in kept) else np.array([r["slopes"] for r in kept])),
    )


# the region budgets of the band methods (`iris.SeedingSettings`), and the continuous method's times:
# 41 uniform times need margins of about 2 % of u_max for the interpolation bound (docs/formats.md)
ELLIPSOID_BAND_SEEDING = {"max_polytopes": 200, "free_fall_first": "certified-band"}
# grow to the budget: the seed pool holds only points with a 5 % torque margin, and the held-out coverage
# missing at its 0.95 target lies mostly outside it (system 4, chords: 10.5 of the 15.1 points not covered
# have |u| > 0.95 u_max at a sample; growing on to 200 regions gave 0.849 -> 0.875). `grow_on` seeds to the
# targets first and only then on to the budget: `target_all` 1 starved the near pools (near x0 and xf fell
# by up to 5.7 points on systems 3, 4, 7, 8)
# The budget: 400 regions. System 7, the slowest to cover: 300 regions (246 kept) cover 83.5 % of the
# held-out W_d in 230 s with the certificate, 350 (279 kept) 84.4 % in 250 s, 400 (301 kept) 85.3 % in 295 s
# (these two trials had short profiling runs beside them; the committed build, alone: 270 s); seeding 4
# regions per round instead of 2 was 14 s faster but covered 84.9 %. Systems 3 and 4 run out of uncovered
# seed points at 380 and 367 regions, systems 1, 2, 5 and 6 before 300
CONTINUOUS_BAND_SEEDING = {"max_polytopes": 400, "free_fall_first": "grow", "grow_on": True}
CONTINUOUS_BAND_TIMES = 41
# chords per band side where sin keeps one curvature (`certify.band_rows`): measured on 10 committed seeds of
# system 7, a region holds 1.15 % of W_d with the single band row, 2.19 % with 2 chords, 2.40 % with 3
CONTINUOUS_BAND_PIECES = 3
CONTINUOUS_BAND_MVIE_GAP = 1e-4  # `BandSettings.mvie_gap`
MVIE_SOLVER_NAMES = {"clarabel": "Clarabel (through cvxpy): log-det cone program",
                     "barrier": "iris.mvie_barrier: log-det and second-order-cone barrier, damped Newton (numpy)"}


def _require_conic(method: str) -> None:
    try:
        import clarabel  # noqa: F401
        import cvxpy  # noqa: F401
    except ImportError:
        raise InputError(f"method {method} needs cvxpy and Clarabel for its ellipsoids: "
                         "pip install 'paamp-bench[build]'") from None


def _decompose_iris(system: System, method: str, seed: int, workers: int, progress: bool | None,
                    max_polytopes: int | None = None, coverage_target: float | None = None) -> PolytopeLibrary:
    """Methods `iris`, `ellipsoid-band` and `continuous-band` (`paamp_bench.iris`): ellipsoid IRIS with
    exact separation; ellipsoid-grown band polytopes pruned by the exact oracle; the same band polytopes
    at 41 times with the margins that prove them for all t. All with coverage-driven seeds."""
    from .iris import BandSettings, IrisSettings, SeedingSettings, iris_library

    _require_conic(method)
    if method == "iris":
        settings, seeding = IrisSettings(), SeedingSettings()
    elif method == "ellipsoid-band":
        settings, seeding = BandSettings(), SeedingSettings(**ELLIPSOID_BAND_SEEDING)
    else:
        settings = BandSettings(times=CONTINUOUS_BAND_TIMES, prune=False, mvie="barrier", contain_seed=True,
                                pieces=CONTINUOUS_BAND_PIECES, mvie_gap=CONTINUOUS_BAND_MVIE_GAP)
        seeding = SeedingSettings(**CONTINUOUS_BAND_SEEDING)
    if max_polytopes is not None:  # a larger (or smaller) budget of the same method: the library-size family
        seeding = replace(seeding, max_polytopes=int(max_polytopes))
    if coverage_target is not None:  # 1: grow until the budget (or the seed pools) run out
        seeding = replace(seeding, target_all=float(coverage_target), target_near=float(coverage_target))
    t0 = time.perf_counter()
    regions, facts = iris_library(system, seed, settings, seeding, workers, progress)
    if not regions:
        raise RuntimeError(f"{method} decomposition of system {system.id} produced no polytope")
    balls = [chebyshev_ball(r["A"], r["b"]) for r in regions]
    A = np.vstack([r["A"] for r in regions])
    b = np.concatenate([r["b"] for r in regions])
    row_start = np.concatenate([[0], np.cumsum([len(r["b"]) for r in regions])]).astype(np.int64)
    settings_meta = {k: (list(v) if isinstance(v, tuple) else v)
                     for k, v in {**settings.__dict__, **seeding.__dict__}.items()}
    meta = {"method": method, "seed": seed, "settings": settings_meta,
            "mvie_solver": MVIE_SOLVER_NAMES[getattr(settings, "mvie", "clarabel")], **facts,
            "build_seconds": round(time.perf_counter() - t0, 3), "workers": workers}
    if "rows_before_prune" in regions[0]:
        meta["rows_before_prune_median"] = float(np.median([r["rows_before_prune"] for r in regions]))
    if method == "continuous-band":  # the certificate must be derived at these times (cmd_decompose, certify)
        from .iris import band_times

        meta["certified_times"] = band_times(system, settings).tolist()
        meta["margin_max_over_u_max"] = float(max(r["margins"].max() for r in regions) / system.u_max)
    return PolytopeLibrary(
        system, A, b, row_start, meta,
        seeds=np.array([r["seed"] for r in regions]),
        centres=np.array([c for c, _ in balls]), radii=np.array([r for _, r in balls]),
        certificates=np.array([r["polygon_worst"] for r in regions]))


def drop_uncertified(library: PolytopeLibrary) -> PolytopeLibrary:
    """The library without the polytopes its stored certificate does not prove inside W_d (bound > u_max +
    1e-9, the load check's tolerance): the exact oracle accepted them, but the certificate, the proof a
    user re-checks on every load, does not (first seen on an n = 4 system: a polytope at u_max to 5e-7).
    They are dropped, not kept unproved, and meta["uncertified_dropped"] names them with their bounds."""
    from .certificate import check_certificate
    from .subsets import select_polytopes

    bound = check_certificate(library.certificate, library.system, library.A, library.b, library.row_start)
    bad = bound > library.system.u_max + 1e-9
    if not bad.any():
        return library
    if bad.all():
        raise RuntimeError(f"no polytope of system {library.system.id}'s library is proved by its certificate")
    kept = select_polytopes(library, np.flatnonzero(~bad))
    kept.meta["uncertified_dropped"] = {"polytopes": np.flatnonzero(bad).tolist(),
                                        "bounds": [float(v) for v in bound[bad]]}
    return kept


def _uncut_summary(rows: list[tuple[int, float, float]], points: int) -> dict:
    """The `uncut_audit` facts from (seed index, worst ratio, violating fraction) per uncut polytope."""
    index, worst, violating = (np.array(c) for c in zip(*rows))
    return {"polytopes": int(len(worst)), "unsound_polytopes": int(np.sum(worst > 1.0)),
            "worst_ratio_max": float(worst.max()), "worst_ratio_median": float(np.median(worst)),
            "violating_volume_mean": float(violating.mean()), "violating_volume_max": float(violating.max()),
            "points_per_polytope": int(points), "seed_index": index.astype(int).tolist(),
            "worst_ratio": np.round(worst, 6).tolist(), "violating_volume": np.round(violating, 6).tolist()}


def uncut_audit(system: System, seed: int = 0, settings: DecomposeSettings | None = None,
                points: int = UNCUT_AUDIT_POINTS, indices=None) -> dict:
    """What the paper's method as written would give: the `paper` polytopes before step 4 (the oracle's
    cuts or the band cut; the same seeds and random streams as `build_one`, which stores the same audit
    in the library's meta), each audited by `audit_uncut`; `indices`: only those seeds."""
    settings = settings or DecomposeSettings()
    seeds, _ = seed_omegas(system, settings)
    rows = []
    for i in (range(len(seeds)) if indices is None else indices):
        A, b, _ = iris_sphere(system, seeds[i], np.random.default_rng([seed, i]), settings)
        found = audit_uncut(system, *remove_redundant(A, b), seed, i, points)
        if found is not None:
            rows.append((i, *found))
    return _uncut_summary(rows, points)


def continuous_facts(library: PolytopeLibrary) -> dict:
    """What the stored certificate proves for every t in [0, T] (`certify.continuous_bound`)."""
    from .certify import library_continuous_bounds

    if library.certificate is None:
        return {}
    bounds = library_continuous_bounds(library)
    u = library.system.u_max
    return {"proved_max_ratio": float(bounds.max() / u), "proved_median_ratio": float(np.median(bounds) / u),
            "polytopes_proved_sound": int((bounds <= u).sum()), "m": int(library.m)}


def write_library_facts(library: PolytopeLibrary, samples: int = 100_000, audit: bool = True) -> Path:
    """Store, beside the library file, the facts the report shows: its statistics (coverage of W_d
    from `samples` uniform box points, rows, boundary sets), the X_0/X_f polygons of every polytope and
    the exact-oracle audit of its torque (`certify.torque_audit`). The report reads them and never
    recomputes (it solves nothing)."""
    from .certify import torque_audit
    from .graph import mode_graph
    from .library import library_stats, read_facts, write_facts

    stats = library_stats(library, samples=samples).iloc[0].to_dict()
    graph = mode_graph(library)
    facts = {"stats": {k: (v.item() if hasattr(v, "item") else v) for k, v in stats.items()},
             "coverage_samples": int(samples),
             "X0": [np.round(p, 5).tolist() for p in graph.X0], "Xf": [np.round(p, 5).tolist() for p in graph.Xf],
             "graph_edges": int(len(graph.edges))}
    from .coverage import coverage, load_reference, reference_path, write_reference

    if not reference_path(library.system.id).is_file():
        write_reference(library.system)
    facts["coverage"] = coverage(library, load_reference(library.system))
    old = read_facts(library.path) if library.path else None
    seconds = library.meta.get("certificate_seconds", (old or {}).get("certificate_seconds"))
    if seconds is not None:  # the certificate's derivation, timed by `decompose` or `certify --time-only`
        facts["certificate_seconds"] = seconds
    if audit:
        facts["torque_audit"] = torque_audit(library)
    elif old and "torque_audit" in old:
        facts["torque_audit"] = old["torque_audit"]  # the same library: its audit still holds
    keep = not audit and old and "continuous_bound" in old
    facts["continuous_bound"] = old["continuous_bound"] if keep else continuous_facts(library)
    if library.meta.get("method") == "paper":  # the same seeds, before step 4: from the build, else redone
        kept = not audit and old and "uncut_audit" in old
        facts["uncut_audit"] = (library.meta["uncut_audit"] if "uncut_audit" in library.meta else
                                old["uncut_audit"] if kept else uncut_audit(library.system, int(library.meta["seed"])))
    return write_facts(library, facts)
