"""Coverage of W_d as a first-class statistic: committed reference samples and what a library covers.

A reference sample is uniform on W_d inside the domain box, drawn by exact box rejection
(W_d is 0.016-0.31 % of the box, so a vectorised draw of tens of millions of box points
takes seconds). Two more are uniform on the parts of W_d whose segments start near x0
(start state within 0.5 rad and 1 rad/s of x0: a sub-box of (q0, c_0)) or end near xf
(end state within the same distances of xf: rejection on the end state). They are drawn
once per system with a fixed seed, committed under `results/reference/`, and never used
to build a library (held out): coverage is the fraction of each that the union of
polytopes contains, with its binomial standard error.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .errors import InputError
from .fsutil import atomic_write
from .systems import X0_DEFAULT, XF_DEFAULT, System

REFERENCE_DIR = Path(__file__).resolve().parent.parent / "results" / "reference"
NEAR = (0.5, 1.0)  # rad, rad/s
REFERENCE_SEED = 20261214
REGIONS = ("all", "x0", "xf")


def _end_state(system: System, omega: np.ndarray) -> np.ndarray:
    return omega @ system.segment.HT.T


def _region_box(system: System, region: str) -> tuple[np.ndarray, np.ndarray]:
    """The box a region's points are drawn from (the start-state sub-box for x0, the end-velocity one
    for xf; the end angle is rejected in `_batch_points`)."""
    lo, hi = system.box_lower.copy(), system.box_upper.copy()
    if region == "x0":  # the start state (q0, c_0) is the first two coordinates: a sub-box, still uniform
        lo[:2] = np.maximum(lo[:2], np.asarray(X0_DEFAULT) - NEAR)
        hi[:2] = np.minimum(hi[:2], np.asarray(X0_DEFAULT) + NEAR)
    if region == "xf":  # the end velocity is c_{n-2}; the end angle is rejected below
        lo[-1], hi[-1] = max(lo[-1], XF_DEFAULT[1] - NEAR[1]), min(hi[-1], XF_DEFAULT[1] + NEAR[1])
    return lo, hi


def _batch_points(system: System, region: str, seed: int, index: int, batch: int) -> np.ndarray:
    """The points of W_d in the region among box batch number `index` of the seed's stream. The stream
    is PCG64's, one 64-bit draw per coordinate, so batch `index` starts `index * batch * n` draws in
    (`advance`): any process draws exactly the batch a single sequential loop would."""
    rng = np.random.default_rng([seed, system.id, REGIONS.index(region)])
    rng.bit_generator.advance(index * batch * system.n)
    lo, hi = _region_box(system, region)
    pts = rng.random((batch, system.n))
    pts *= hi - lo  # in place: the same products and sums as lo + (hi - lo) * r, without two copies
    pts += lo
    pts = pts[_may_be_feasible(system, pts)]
    ok = system.feasible(pts)  # the exact membership test decides, on the few points left
    if region == "xf":
        ok &= np.abs(_end_state(system, pts)[:, 0] - XF_DEFAULT[0]) <= NEAR[0]
    return pts[ok]


def _batch_job(args) -> np.ndarray:
    system_id, region, seed, index, batch = args
    from .systems import get_system

    return _batch_points(get_system(system_id), region, seed, index, batch)


def reference_sample(system: System, count: int, region: str = "all", seed: int = REFERENCE_SEED,
                     batch: int = 1_000_000, workers: int = 1) -> tuple[np.ndarray, int]:
    """(count uniform points of W_d in the region, box points drawn), by exact rejection of box batches
    in stream order; with `workers` > 1 the batches are drawn `workers` at a time in processes, and the
    sample (and the count drawn) is the same, bit for bit."""
    if region not in REGIONS:
        raise InputError(f"region {region!r}: one of {REGIONS}")
    kept, drawn, index = [], 0, 0
    pool = None
    if workers > 1:
        from concurrent.futures import ProcessPoolExecutor

        pool = ProcessPoolExecutor(max_workers=workers)
    try:
        while sum(len(k) for k in kept) < count:
            jobs = [(system.id, region, seed, index + i, batch) for i in range(4 * workers if pool else 1)]
            found = list(pool.map(_batch_job, jobs)) if pool else [_batch_points(system, *jobs[0][1:])]
            index += len(jobs)
            for pts in found:  # in stream order, stopping where the sequential loop stops
                if sum(len(k) for k in kept) >= count:
                    break
                kept.append(pts)
                drawn += batch
    finally:
        if pool:
            pool.shutdown()
    return np.vstack(kept)[:count], drawn


def _may_be_feasible(system: System, pts: np.ndarray, slack: float = 1e-9) -> np.ndarray:
    """A necessary condition for `system.feasible`: |u(t_k)| <= u_max (1 + slack) at each sample time,
    tested one time at a time on the points still in (a cascade: one time rejects most of the box,
    so the whole test costs a few vector products instead of d). The slack is far above the rounding
    by which this per-time product can differ from the feasibility test's matrix product, so no point
    of W_d is dropped and the sample is exactly the one the plain test draws."""
    seg = system.segment
    inertia, gravity = seg.pendulum.inertia, seg.pendulum.gravity_torque
    limit = system.u_max * (1.0 + slack)
    order = np.argsort(-np.abs(seg.sample_qdd_rows).sum(axis=1))  # the most restrictive times first
    # first |m l^2 qdd| <= u_max + m g l at the most restrictive time (|sin| <= 1): no sine, no copy of
    # the whole batch, and it already rejects nearly all of the box
    alive = np.flatnonzero(np.abs(inertia * (pts @ seg.sample_qdd_rows[order[0]])) <= limit + gravity)
    for k in order:
        sub = pts[alive]
        u = inertia * (sub @ seg.sample_qdd_rows[k]) + gravity * np.sin(sub @ seg.sample_q_rows[k])
        alive = alive[np.abs(u) <= limit]
    keep = np.zeros(len(pts), dtype=bool)
    keep[alive] = True
    return keep


def reference_path(system_id: int) -> Path:
    return REFERENCE_DIR / f"system-{system_id}-wd.npz"


def write_reference(system: System, count: int = 10_000) -> Path:
    """Draw and save the three reference samples of a system (arrays all, x0, xf; meta JSON)."""
    arrays, meta = {}, {"system": system.id, "seed": REFERENCE_SEED, "near": list(NEAR), "count": count}
    for region in REGIONS:
        arrays[region], drawn = reference_sample(system, count, region)
        meta[f"{region}_box_points_drawn"] = drawn
    REFERENCE_DIR.mkdir(parents=True, exist_ok=True)
    path = reference_path(system.id)
    atomic_write(path, lambda f: np.savez_compressed(f, meta=np.array(json.dumps(meta)), **arrays))
    return path


def load_reference(system: System) -> dict[str, np.ndarray]:
    path = reference_path(system.id)
    if not path.is_file():
        raise InputError(f"{path}: no reference sample (python -m paamp_bench library-stats --system "
                         f"{system.id} --save writes it)")
    with np.load(path, allow_pickle=False) as data:
        out = {k: data[k] for k in REGIONS}
        meta = json.loads(str(data["meta"][()]))
    if meta.get("system") != system.id or any(v.shape[1] != system.n for v in out.values()):
        raise InputError(f"{path}: not the reference sample of system {system.id}")
    return out


def coverage(library, reference: dict[str, np.ndarray]) -> dict:
    """Fraction of each reference sample inside the union of the library's polytopes, with standard errors;
    `by_torque`: the sample of W_d split by its peak torque (`coverage_by_torque`)."""
    out = {}
    for region, pts in reference.items():
        inside = np.zeros(len(pts), dtype=bool)
        for start in range(0, len(pts), 2000):
            inside[start:start + 2000] = library.contains(pts[start:start + 2000]).any(axis=1)
        p = float(inside.mean())
        name = "coverage_of_W_d" if region == "all" else f"coverage_near_{region}"
        out[name] = p
        out[f"{name}_se"] = float(np.sqrt(p * (1 - p) / len(pts)))
        if region == "all":
            out["by_torque"] = coverage_by_torque(library.system, pts, inside)
    out["reference_points"] = int(len(reference["all"]))
    return out


# upper edges of the peak-torque layers (max over t of |u(t)| / u_max) that coverage is split into; the
# last layer, above 1, is outside every library proved for all t
TORQUE_LAYERS = (0.9, 0.95, 0.97, 0.98, 0.99, 1.0)


def coverage_by_torque(system: System, pts: np.ndarray, inside: np.ndarray) -> list[dict]:
    """The reference points of W_d by layer of their peak torque over the segment (`peak_torque_ratio`, at
    `CEILING_TIMES` times): per layer (above, upto], its share of the sample and the fraction of it that
    the library covers (None where the layer is empty). Where a library loses coverage: a margin below
    u_max, or a band that follows sin loosely, shows as coverage falling in the top layers."""
    peak = peak_torque_ratio(system, pts)
    edges = (0.0,) + TORQUE_LAYERS + (np.inf,)
    layers = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        sel = (peak > lo) & (peak <= hi) if lo > 0 else peak <= hi
        layers.append({"above": lo, "upto": None if np.isinf(hi) else hi, "share": float(sel.mean()),
                       "covered": float(inside[sel].mean()) if sel.any() else None})
    return layers


def direct_path(system_id: int) -> Path:
    """Where `direct.write_direct` stores the direct-search horizon of a system."""
    return REFERENCE_DIR / f"system-{system_id}-direct.json"


def read_direct(system_id: int) -> dict | None:
    """The stored direct-search result ({"scale_1": {...}, "scale_0.9": {...}}), or None."""
    try:
        return json.loads(direct_path(system_id).read_text())
    except (OSError, ValueError):
        return None


# ---- the continuous-time ceiling ---------------------------------------------------------------------
CEILING_TIMES = 2001


def ceiling_path(system_id: int) -> Path:
    """Where `write_ceiling` stores a system's continuous-time ceiling."""
    return REFERENCE_DIR / f"system-{system_id}-ceiling.json"


def peak_torque_ratio(system: System, pts: np.ndarray, times: int = CEILING_TIMES) -> np.ndarray:
    """Per point, max of |u(t)| / u_max over `times` uniform times on [0, T] (a lower bound on the peak
    over all t, exact to the grid's resolution)."""
    seg, t = system.segment, np.linspace(0.0, system.T, times)
    Q, G = seg.q_rows(t), seg.qdd_rows(t)
    p = seg.pendulum
    peak = np.empty(len(pts))
    for start in range(0, len(pts), 500):
        x = pts[start:start + 500]
        u = p.inertia * (x @ G.T) + p.gravity_torque * np.sin(x @ Q.T)
        peak[start:start + 500] = np.abs(u).max(axis=1)
    return peak / system.u_max


def continuous_share(system: System, pts: np.ndarray, times: int = CEILING_TIMES) -> float:
    """Fraction of the points with |u(t)| <= u_max at `times` uniform times on [0, T]. A point that fails
    at one of them is outside {omega : |u(t, omega)| <= u_max for all t}, so on a uniform sample of W_d
    this is an upper bound (up to the sample's error) on the share of W_d that any library proved for
    all t can cover."""
    return float(np.mean(peak_torque_ratio(system, pts, times) <= 1.0 + 1e-12))


def write_ceiling(system: System, times: int = CEILING_TIMES) -> Path:
    """Store the continuous-time ceiling of the committed reference samples (all, near x0, near xf)."""
    ref = load_reference(system)
    facts = {"system": system.id, "grid_times": int(times), "reference_points": int(len(ref["all"])),
             **{f"share_{region}": continuous_share(system, ref[region], times) for region in REGIONS}}
    path = ceiling_path(system.id)
    return atomic_write(path, json.dumps(facts, indent=1) + "\n")


def read_ceiling(system_id: int) -> dict | None:
    """The stored continuous-time ceiling of a system, or None."""
    try:
        return json.loads(ceiling_path(system_id).read_text())
    except (OSError, ValueError):
        return None
