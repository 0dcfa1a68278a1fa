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
4. Remove redundant rows; certify (chord-band bound, `certify`).
   An uncertified polytope is cut by the band rows of its own q intervals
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
from dataclasses import dataclass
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


def _first_violation(system: System, seed: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Last feasible point on the segment seed -> p before its first torque violation."""
    ts = np.linspace(0.0, 1.0, 33)[1:]
    pts = seed + ts[:, None] * (p - seed)
    bad = ~system.feasible(pts)
    j = int(np.argmax(bad))
    lo, hi = (ts[j - 1] if j > 0 else 0.0), ts[j]
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        if system.feasible(seed + mid * (p - seed)):
            lo = mid
        else:
            hi = mid
    return seed + lo * (p - seed)


def iris_sphere(system: System, seed: np.ndarray, rng: np.random.Generator,
                settings: DecomposeSettings) -> tuple[np.ndarray, np.ndarray, dict]:
    """Steps 1-3 of the `paper` method: separating planes from an expanding sphere."""
    A, b = box_rows(system)
    rows_A, rows_b = [A], [b]
    n = system.n
    r = settings.r0
    r_max = float(np.linalg.norm(system.box_upper - system.box_lower))
    k = settings.samples_per_dim * n
    rounds = 0
    while r <= r_max:
        rounds += 1
        u = rng.standard_normal((k, n))
        pts = seed + r * u / np.linalg.norm(u, axis=1, keepdims=True)
        Acur, bcur = np.vstack(rows_A), np.concatenate(rows_b)
        inside = np.all(pts @ Acur.T <= bcur, axis=1)
        if not inside.any():
            break
        bad = pts[inside & ~system.feasible(pts)]
        for p in bad:
            Acur, bcur = np.vstack(rows_A), np.concatenate(rows_b)
            if np.any(Acur @ p > bcur):
                continue  # already separated by a plane added this round
            pb = _first_violation(system, seed, p)
            a = pb - seed
            norm = np.linalg.norm(a)
            if norm < 1e-12:
                continue
            a /= norm
            rows_A.append(a[None, :])
            rows_b.append(np.array([a @ pb]))
        r *= settings.growth
    return np.vstack(rows_A), np.concatenate(rows_b), {"rounds": rounds, "final_radius": r}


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


def build_one(args) -> dict | None:
    """Build (and certify) the polytope of one seed; runs in a worker process."""
    system_id, method, seed_value, index, seed, settings = args
    system = get_system(system_id)
    rng = np.random.default_rng([seed_value, index])
    t0 = time.perf_counter()
    base_A, base_b = box_rows(system)
    info: dict = {}
    if method == "paper":
        A, b, info = iris_sphere(system, seed, rng, settings)
        A, b = remove_redundant(A, b)
        done = finish_polytope(system, A, b, settings)
        info["cut"] = False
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
        return None
    A, b, centre, radius, cert, slopes = done
    return {"index": index, "A": A, "b": b, "centre": centre, "radius": radius, "certificate": cert,
            "slopes": slopes,
            "seed": seed, "seconds": time.perf_counter() - t0, **info}


def decompose(system: System | int, method: str = DEFAULT_METHOD, seed: int = 0,
              settings: DecomposeSettings | None = None, workers: int | None = None,
              progress: bool | None = None) -> PolytopeLibrary:
    """Build the certified polytope library of a system (parallel over seeds)."""
    from .progress import progress_bar

    system = system if isinstance(system, System) else get_system(system)
    if method not in METHODS:
        raise InputError(f"unknown decomposition method {method!r}: choose from {', '.join(METHODS)}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise InputError(f"seed must be a non-negative integer, got {seed!r}")
    if method in ("iris", "ellipsoid-band", "continuous-band"):
        return _decompose_iris(system, method, int(seed), workers or min(2, os.cpu_count() or 1), progress)
    settings = settings or DecomposeSettings()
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
    kept = [r for r in results if r is not None]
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
        "build_seconds": round(build_seconds, 3),
        "workers": workers,
        "seed_states": states[[r["index"] for r in kept]].tolist(),
    }
    return PolytopeLibrary(
        system, A, b, row_start, meta,
        seeds=np.array([r["seed"] for r in kept]),
        centres=np.array([r["centre"] for r in kept]),
        radii=np.array([r["radius"] for r in kept]),
        certificates=np.array([r["certificate"] for r in kept]),
        band_slopes=np.array([r["slopes"] for r in kept]),
    )


# the region budgets of the band methods (`iris.SeedingSettings`), and the continuous method's times:
# 41 uniform times need margins of about 2 % of u_max for the interpolation bound (docs/formats.md)
ELLIPSOID_BAND_SEEDING = {"max_polytopes": 200, "free_fall_first": "certified-band"}
CONTINUOUS_BAND_SEEDING = {"max_polytopes": 60, "free_fall_first": "grow", "pool_all": 5000, "pool_near": 2000}
CONTINUOUS_BAND_TIMES = 41


def _decompose_iris(system: System, method: str, seed: int, workers: int, progress: bool | None) -> PolytopeLibrary:
    """Methods `iris`, `ellipsoid-band` and `continuous-band` (`paamp_bench.iris`): ellipsoid IRIS with
    exact separation; ellipsoid-grown band polytopes pruned by the exact oracle; the same band polytopes
    at 41 times with the margins that prove them for all t. All with coverage-driven seeds."""
    from .iris import BandSettings, IrisSettings, SeedingSettings, iris_library

    try:
        import clarabel  # noqa: F401
        import cvxpy  # noqa: F401
    except ImportError:
        raise InputError(f"method {method} needs cvxpy and Clarabel for its ellipsoids: "
                         "pip install 'paamp-bench[build]'") from None
    if method == "iris":
        settings, seeding = IrisSettings(), SeedingSettings()
    elif method == "ellipsoid-band":
        settings, seeding = BandSettings(), SeedingSettings(**ELLIPSOID_BAND_SEEDING)
    else:
        settings = BandSettings(times=CONTINUOUS_BAND_TIMES, prune=False)
        seeding = SeedingSettings(**CONTINUOUS_BAND_SEEDING)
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
            "mvie_solver": "Clarabel (through cvxpy): log-det cone program", **facts,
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


def uncut_audit(system: System, seed: int = 0, settings: DecomposeSettings | None = None,
                points: int = 2000) -> dict:
    """What the paper's method as written would give: the `paper` polytopes before the band cut
    (steps 1-3 of the module docstring, the same seeds and random streams as `build_one`), each
    audited by the exact oracle (max |u| at the samples, `certify.fast_torque_range`) and by `points`
    hit-and-run points (the fraction of its volume where the torque limit fails at a sample)."""
    from .certify import fast_torque_range
    from .library import sample_polytope

    settings = settings or DecomposeSettings()
    seeds, _ = seed_omegas(system, settings)
    worst, violating = [], []
    for i, sd in enumerate(seeds):
        rng = np.random.default_rng([seed, i])
        A, b, _ = iris_sphere(system, sd, rng, settings)
        A, b = remove_redundant(A, b)
        centre, radius = chebyshev_ball(A, b)
        if centre is None or radius < settings.min_radius:
            continue
        worst.append(fast_torque_range(system, A, b)[0].worst / system.u_max)
        pts = sample_polytope(A, b, points, np.random.default_rng([seed, i, 1]), centre)
        violating.append(float(np.mean(system.segment.max_abs_torque(pts) > system.u_max)))
    worst, violating = np.array(worst), np.array(violating)
    return {"polytopes": int(len(worst)), "unsound_polytopes": int(np.sum(worst > 1.0)),
            "worst_ratio_max": float(worst.max()), "worst_ratio_median": float(np.median(worst)),
            "violating_volume_mean": float(violating.mean()), "violating_volume_max": float(violating.max()),
            "points_per_polytope": int(points),
            "worst_ratio": np.round(worst, 6).tolist(), "violating_volume": np.round(violating, 6).tolist()}


def _continuous_facts(library: PolytopeLibrary) -> dict:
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
    if audit:
        facts["torque_audit"] = torque_audit(library)
    elif old and "torque_audit" in old:
        facts["torque_audit"] = old["torque_audit"]  # the same library: its audit still holds
    keep = not audit and old and "continuous_bound" in old
    facts["continuous_bound"] = old["continuous_bound"] if keep else _continuous_facts(library)
    if library.meta.get("method") == "paper":  # the same seeds, before the band cut
        kept = not audit and old and "uncut_audit" in old
        facts["uncut_audit"] = old["uncut_audit"] if kept else uncut_audit(library.system, int(library.meta["seed"]))
    return write_facts(library, facts)
