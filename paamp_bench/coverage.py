"""Coverage of W_d as a first-class statistic: committed reference samples and what a library covers.

A reference sample is uniform on W_d inside the domain box, drawn by exact rejection from a
proposal region that contains it (`PROPOSALS`): the domain box itself up to n = 7 (W_d is 0.016-0.31 %
of the box at n = 5, 6, so a vectorised draw of tens of millions of box points takes seconds), and from
n = 8 a parallelepiped on the curvature (`Proposal`), since the box's acceptance falls to about 1e-6
there. Two more are uniform on the parts of W_d whose segments start near x0 (start state within
0.5 rad and 1 rad/s of x0: a sub-box of (q0, c_0)) or end near xf (end state within the same distances
of xf: rejection on the end state). They are drawn once per system with a fixed seed, committed under
`results/reference/`, and never used to build a library (held out): coverage is the fraction of each
that the union of polytopes contains, with its binomial standard error.
"""

from __future__ import annotations

import json
from itertools import combinations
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
    """The box a region's points lie in (the start-state sub-box for x0, the end-velocity one for xf;
    the end angle is rejected in `_batch_points`)."""
    lo, hi = system.box_lower.copy(), system.box_upper.copy()
    if region == "x0":  # the start state (q0, c_0) is the first two coordinates: a sub-box, still uniform
        lo[:2] = np.maximum(lo[:2], np.asarray(X0_DEFAULT) - NEAR)
        hi[:2] = np.minimum(hi[:2], np.asarray(X0_DEFAULT) + NEAR)
    if region == "xf":  # the end velocity is c_{n-2}; the end angle is rejected below
        lo[-1], hi[-1] = max(lo[-1], XF_DEFAULT[1] - NEAR[1]), min(hi[-1], XF_DEFAULT[1] + NEAR[1])
    return lo, hi


# the proposal regions of the rejection draw; the box up to this order (the committed samples of n <= 7 and
# the seed pools of their libraries were drawn from it, so they are redrawn bit for bit), the
# parallelepiped above it. Acceptance of the `all` region measured on one seed: n = 5 1.4e-3 (box) against
# 2.7e-2 (parallelepiped), n = 7 1.7e-5 against 2.7e-3
PROPOSALS = ("box", "parallelepiped")
BOX_PROPOSAL_MAX_N = 7


def proposal_name(system: System) -> str:
    """The proposal a system's samples are drawn from (`PROPOSALS`)."""
    return "box" if system.n <= BOX_PROPOSAL_MAX_N else "parallelepiped"


class Proposal:
    """A region that contains the points of W_d in the region box, uniform points in it, and its volume.

    `box`: the region's box. `parallelepiped`: omega = L v with v = (q0, c_0, y), y_i = c_{i+1} - c_i
    (L is unit lower triangular, so uniform in v is uniform in omega). qdd(t_k) = (M y)_k depends on y
    alone, and a point of W_d has u_max >= |m l^2 qdd_k + m g l sin q_k|, so |(M y)_k| <= beta =
    (u_max + m g l) / (m l^2) at every sample k. With S the n - 2 sample rows of M of largest |det M_S|,
    the proposal is (q0, c_0) in the region's box in those coordinates and w = M_S y in [-beta, beta]^(n-2):
    a parallelepiped that contains every point of W_d in the region box (W_d is inside it by the bound
    above), so rejection from it is exact. Points outside the region box are rejected with the rest."""

    def __init__(self, system: System, region: str, name: str | None = None) -> None:
        self.name = name or proposal_name(system)
        if self.name not in PROPOSALS:
            raise InputError(f"proposal {self.name!r}: one of {PROPOSALS}")
        self.lo, self.hi = _region_box(system, region)
        n = system.n
        if self.name == "box":
            self.v_lo, self.v_hi, self.map = self.lo, self.hi, None
            return
        L = np.tril(np.ones((n, n)))
        L[:, 0] = 0.0
        L[0] = 0.0
        L[0, 0] = 1.0  # omega_0 = q0; c_j = c_0 + y_0 + ... + y_{j-1}
        M = (system.segment.sample_qdd_rows @ L)[:, 2:]
        rows = max(combinations(range(len(M)), n - 2), key=lambda r: abs(np.linalg.det(M[list(r)])))
        beta = (system.u_max + system.segment.pendulum.gravity_torque) / system.segment.pendulum.inertia
        to_y = np.linalg.inv(M[list(rows)])
        self.map = L @ np.block([[np.eye(2), np.zeros((2, n - 2))], [np.zeros((n - 2, 2)), to_y]])
        self.v_lo = np.concatenate([self.lo[:2], np.full(n - 2, -beta)])
        self.v_hi = np.concatenate([self.hi[:2], np.full(n - 2, beta)])

    @property
    def volume(self) -> float:
        """Its volume in omega space (the box's, or the v box's times |det| of the map)."""
        vol = float(np.prod(self.v_hi - self.v_lo))
        return vol if self.map is None else vol * abs(float(np.linalg.det(self.map)))

    def points(self, unit: np.ndarray) -> np.ndarray:
        """Map uniform [0, 1)^n points (modified in place) to uniform points of the proposal."""
        unit *= self.v_hi - self.v_lo  # in place: the same products and sums as lo + (hi - lo) * r
        unit += self.v_lo
        return unit if self.map is None else unit @ self.map.T


def _batch_points(system: System, region: str, seed: int, index: int, batch: int,
                  proposal: str | None = None) -> np.ndarray:
    """The points of W_d in the region among proposal batch number `index` of the seed's stream. The
    stream is PCG64's, one 64-bit draw per coordinate, so batch `index` starts `index * batch * n` draws
    in (`advance`): any process draws exactly the batch a single sequential loop would."""
    rng = np.random.default_rng([seed, system.id, REGIONS.index(region)])
    rng.bit_generator.advance(index * batch * system.n)
    proposal = Proposal(system, region, proposal)
    pts = proposal.points(rng.random((batch, system.n)))
    if proposal.map is not None:
        pts = pts[np.all((pts >= proposal.lo) & (pts <= proposal.hi), axis=1)]
    pts = pts[_may_be_feasible(system, pts)]
    ok = system.feasible(pts)  # the exact membership test decides, on the few points left
    if region == "xf":
        ok &= np.abs(_end_state(system, pts)[:, 0] - XF_DEFAULT[0]) <= NEAR[0]
    return pts[ok]


def _batch_job(args) -> np.ndarray:
    system_id, region, seed, index, batch, proposal = args
    from .systems import get_system

    return _batch_points(get_system(system_id), region, seed, index, batch, proposal)


def reference_sample(system: System, count: int, region: str = "all", seed: int = REFERENCE_SEED,
                     batch: int = 1_000_000, workers: int = 1,
                     proposal: str | None = None) -> tuple[np.ndarray, int]:
    """(count uniform points of W_d in the region, proposal points drawn), by exact rejection of batches
    of the proposal (default the system's, `proposal_name`) in stream order; with `workers` > 1 the
    batches are drawn `workers` at a time in processes, and the sample (and the count drawn) is the
    same, bit for bit."""
    if region not in REGIONS:
        raise InputError(f"region {region!r}: one of {REGIONS}")
    kept, drawn, index = [], 0, 0
    pool = None
    if workers > 1:
        from concurrent.futures import ProcessPoolExecutor

        pool = ProcessPoolExecutor(max_workers=workers)
    try:
        while sum(len(k) for k in kept) < count:
            jobs = [(system.id, region, seed, index + i, batch, proposal)
                    for i in range(4 * workers if pool else 1)]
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
    name = proposal_name(system)
    arrays, meta = {}, {"system": system.id, "seed": REFERENCE_SEED, "near": list(NEAR), "count": count,
                        "proposal": name}
    for region in REGIONS:
        arrays[region], drawn = reference_sample(system, count, region)
        # "box_points_drawn" as the samples drawn from the box have always said it
        meta[f"{region}_{'box' if name == 'box' else 'proposal'}_points_drawn"] = drawn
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
