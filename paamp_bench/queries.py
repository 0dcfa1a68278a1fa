"""Query sets: per system, a committed, seeded set of (x0, xf) pairs that every method of a tier runs.

Query 0 is the paper's swing-up, [0, 0] -> [pi, 0]. Queries 1..P are *planted*: the end states of a
random chain of l segments (l uniform in 2..8) built on W_d itself, with no library, so the set does
not change when a library changes and every planted query has a known admissible plan of l segments
on W_d (an upper bound on its minimal horizon on W_d; a library may need more segments or fail).
The last R queries are *random* pairs of states (q in [-pi, pi], |qd| <= 4), with no plan known: some are solvable on a library,
some are not, and the methods' answers (a plan, or a proof of infeasibility up to the horizon limit)
say which.

A chain pumps energy in, from a state drawn uniformly within 0.5 rad and 1 rad/s of the bottom [0, 0],
or out, from one as near the top [+-pi, 0] (each with probability 1/2), as the swing-up does: each segment is the free-fall fit from
the current state (`SegmentModel.fit_free_fall`, torque about 0) plus the best of 16 random moves that
keep its start state (in the null space of H0), each halved up to eight times until the segment's
torque is at most 0.95 u_max at every sample and its parameters lie in the domain box, for the energy
at its end (free fall if no move gains; a chain whose fit leaves the box is drawn again). Without the
pumping, chains end where free fall nearly goes, and a library plans them in 1-2 segments (measured
on system 8: 19 of 20 queries at l <= 2 against planted l of 2-8). Each
planted plan is re-checked when the set is built and when it is loaded (`check_plan`).

File: results/queries/system-K.json (docs/formats.md, "Query sets").
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import InputError
from .fsutil import atomic_write
from .records import ROOT
from .systems import System, get_system

QUERY_DIR = ROOT / "results" / "queries"
SWING_UP = ((0.0, 0.0), (float(np.pi), 0.0))
FORMAT_VERSION = 1


@dataclass(frozen=True)
class QuerySettings:
    """Knobs of a query set; stored in its file."""

    planted: int = 50
    random: int = 10
    min_segments: int = 2
    max_segments: int = 8
    qd_max: float = 4.0
    start_q: float = 0.5
    start_qd: float = 1.0
    torque_fraction: float = 0.95
    move_scale: float = 2.0
    halvings: int = 8
    candidates: int = 16


def query_path(system_id: int) -> Path:
    return QUERY_DIR / f"system-{system_id}.json"


def check_plan(system: System, x0, xf, omegas, torque_fraction: float = 1.0, tol: float = 1e-7) -> list[str]:
    """What a plan on W_d breaks: its boundary states, continuity between segments, the torque at the
    samples (<= torque_fraction u_max) and the domain box. Empty if it is admissible."""
    seg = system.segment
    W = np.asarray(omegas, dtype=float)
    problems = []
    if W.ndim != 2 or W.shape[1] != system.n or len(W) == 0:
        return ["plan has the wrong shape"]
    starts, ends = W @ seg.H0.T, W @ seg.HT.T
    if np.abs(starts[0] - np.asarray(x0)).max() > tol or np.abs(ends[-1] - np.asarray(xf)).max() > tol:
        problems.append("boundary states differ from x0, xf")
    if len(W) > 1 and np.abs(ends[:-1] - starts[1:]).max() > tol:
        problems.append("segments are not continuous")
    if seg.max_abs_torque(W).max() > torque_fraction * system.u_max + tol:
        problems.append("torque above the limit at a sample")
    if not np.all(system.in_box(W)) or not np.all((ends[:, 0] >= system.box_lower[0] - tol)
                                                  & (ends[:, 0] <= system.box_upper[0] + tol)):
        problems.append("parameters or end states outside the domain box")
    return problems


def energy(system: System, x: np.ndarray) -> float:
    """The pendulum's energy 1/2 m l^2 qd^2 - m g l cos q (J)."""
    p = system.pendulum
    return float(0.5 * p.inertia * x[1] ** 2 - p.gravity_torque * np.cos(x[0]))


def _admissible(system: System, omega: np.ndarray, limit: float) -> bool:
    """Inside the domain box, its end state too (so that the next segment, or xf, is a valid state),
    and |u(t_k)| <= limit at every sample."""
    end_q = float(system.segment.HT[0] @ omega)
    return bool(system.in_box(omega[None, :])[0] and system.box_lower[0] <= end_q <= system.box_upper[0]
                and system.segment.max_abs_torque(omega[None, :])[0] <= limit)


def _segment(system: System, x: np.ndarray, rng: np.random.Generator, settings: QuerySettings,
             pump: float) -> np.ndarray | None:
    """One segment from state x: the free-fall fit moved within its start constraint, the best of
    `candidates` random moves for pump * (energy at the end) (a chain pumps energy in or out, as the
    swing-up does, so that its end is not reachable by falling freely)."""
    seg = system.segment
    base = seg.fit_free_fall(x)
    limit = settings.torque_fraction * system.u_max
    if not _admissible(system, base, limit):
        return None
    null = np.linalg.svd(seg.H0)[2][2:].T  # directions that keep q(0), qd(0)
    best, best_value = base, pump * energy(system, seg.HT @ base)
    for _ in range(settings.candidates):
        move = null @ rng.standard_normal(null.shape[1]) * settings.move_scale
        for _ in range(settings.halvings):
            omega = base + move
            if _admissible(system, omega, limit):
                value = pump * energy(system, seg.HT @ omega)
                if value > best_value:
                    best, best_value = omega, value
                break
            move = move / 2
    return best


def planted_chain(system: System, rng: np.random.Generator, segments: int,
                  settings: QuerySettings) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(x0, xf, omegas) of a random admissible chain of `segments` segments on W_d."""
    seg = system.segment
    while True:
        # pump up from near the bottom (the swing-up's kind of query) or down from near the top
        pump = 1.0 if rng.random() < 0.5 else -1.0
        q = rng.uniform(-settings.start_q, settings.start_q) + (0.0 if pump > 0 else np.pi * rng.choice([-1.0, 1.0]))
        x0 = np.array([q, rng.uniform(-settings.start_qd, settings.start_qd)])
        x, W = x0, []
        for _ in range(segments):
            omega = _segment(system, x, rng, settings, pump)
            if omega is None:
                break
            W.append(omega)
            x = seg.HT @ omega
        if len(W) == segments:
            return x0, x, np.array(W)


def build_query_set(system: System | int, seed: int = 0, settings: QuerySettings | None = None) -> dict:
    """The query set of a system (module docstring), deterministic given (system, seed, settings)."""
    system = system if isinstance(system, System) else get_system(system)
    settings = settings or QuerySettings()
    rng = np.random.default_rng([seed, system.id])
    queries = [{"id": 0, "kind": "swing-up", "x0": list(SWING_UP[0]), "xf": list(SWING_UP[1])}]
    for _ in range(settings.planted):
        l = int(rng.integers(settings.min_segments, settings.max_segments + 1))
        x0, xf, W = planted_chain(system, rng, l, settings)
        problems = check_plan(system, x0, xf, W, settings.torque_fraction, tol=1e-9)
        if problems:  # cannot happen: each segment was checked as it was drawn
            raise RuntimeError(f"planted query {len(queries)} of system {system.id}: {'; '.join(problems)}")
        queries.append({"id": len(queries), "kind": "planted", "x0": x0.tolist(), "xf": xf.tolist(),
                        "planted_l": l, "planted_omegas": W.tolist()})
    for _ in range(settings.random):
        x0, xf = (np.array([rng.uniform(-np.pi, np.pi), rng.uniform(-settings.qd_max, settings.qd_max)])
                  for _ in range(2))
        queries.append({"id": len(queries), "kind": "random", "x0": x0.tolist(), "xf": xf.tolist()})
    return {"format_version": FORMAT_VERSION, "system": system.id, "seed": int(seed),
            "settings": dict(settings.__dict__), "queries": queries}


def write_query_set(system_id: int, seed: int = 0, out: Path | None = None, data: dict | None = None) -> Path:
    """Write the set (`data` if already built by `build_query_set`) to `out` (default: the committed file)."""
    out = Path(out) if out else query_path(system_id)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(out, json.dumps(data or build_query_set(system_id, seed), indent=1) + "\n")
    return out


def load_query_set(system_id: int, path: Path | None = None) -> list[dict]:
    """The committed query set of a system, each planted plan re-checked on W_d."""
    path = Path(path) if path else query_path(system_id)
    if not path.is_file():
        raise InputError(f"{path}: no query set (python -m paamp_bench queries --system {system_id})")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise InputError(f"{path}: not a JSON query set ({e})") from None
    if data.get("format_version") != FORMAT_VERSION or data.get("system") != system_id:
        raise InputError(f"{path}: not a version-{FORMAT_VERSION} query set of system {system_id}")
    system = get_system(system_id)
    for q in data["queries"]:
        if q["kind"] == "planted":
            problems = check_plan(system, q["x0"], q["xf"], q["planted_omegas"])
            if problems:
                raise InputError(f"{path}: query {q['id']}: its planted plan fails: {'; '.join(problems)}")
    return data["queries"]
