"""The eight systems of the paper's Table I, and the scaling families' systems, as immutable data.

Table I is written here (`SYSTEMS`, ids 1-8). Further systems are data: `systems.json` beside this
module lists them (id, n, T, u_max, optionally d and a note), so that a family (the Bezier orders
n = 4..8 at Table I's (T, u_max) pairs) grows by a file entry and a library build, not by code.
`get_system` answers for both; `ALL_SYSTEMS` holds both.

A system fixes the segment model (n, T, d), the torque limit u_max and the
bounded domain box in which polytopes live. W_d is periodic in q0, so the box
bounds q0 to [-pi - q_margin, pi + q_margin]; the velocity control points are
bounded by |c_i| <= c_max (the swing-up needs about sqrt(4 g / l) = 6.3 rad/s
at the bottom).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from .errors import InputError, require_finite
from .model import Pendulum, SegmentModel

X0_DEFAULT = (0.0, 0.0)
XF_DEFAULT = (float(np.pi), 0.0)


@dataclass(frozen=True)
class System:
    """One Table-I system: segment (n, T, d), torque limit and domain box."""

    id: int
    n: int
    T: float
    u_max: float
    d: int = 11
    q_margin: float = 0.5
    c_max: float = 8.0
    pendulum: Pendulum = field(default_factory=Pendulum)

    def __post_init__(self) -> None:
        require_finite("u_max", self.u_max)
        if self.u_max <= 0:
            raise InputError(f"u_max must be > 0, got {self.u_max}")
        for name in ("q_margin", "c_max"):
            require_finite(name, getattr(self, name))
        if self.q_margin < 0:
            raise InputError(f"q_margin must be >= 0, got {self.q_margin}")
        if self.c_max <= 0:
            raise InputError(f"c_max must be > 0, got {self.c_max}")
        self.segment  # validates n, T, d

    @cached_property
    def segment(self) -> SegmentModel:
        return SegmentModel(self.n, float(self.T), self.d, self.pendulum)

    @property
    def sample_times(self) -> np.ndarray:
        return self.segment.sample_times

    @cached_property
    def box_lower(self) -> np.ndarray:
        lo = np.full(self.n, -self.c_max)
        lo[0] = -np.pi - self.q_margin
        return lo

    @cached_property
    def box_upper(self) -> np.ndarray:
        hi = np.full(self.n, self.c_max)
        hi[0] = np.pi + self.q_margin
        return hi

    def in_box(self, omega: np.ndarray, tol: float = 1e-9) -> np.ndarray:
        omega = np.asarray(omega, dtype=float)
        return np.all((omega >= self.box_lower - tol) & (omega <= self.box_upper + tol), axis=-1)

    def feasible(self, omega: np.ndarray, tol: float = 0.0) -> np.ndarray:
        """Membership of W_d: |u(t_k, omega)| <= u_max at every sample time."""
        return self.segment.max_abs_torque(omega) <= self.u_max + tol

    def to_json(self) -> dict:
        """The `system` object of the solution JSON (docs/formats.md, "Solution JSON")."""
        return {
            "id": self.id,
            "n": self.n,
            "T": float(self.T),
            "u_max": float(self.u_max),
            "n_samples": self.d,
            "sample_times": [float(t) for t in self.sample_times],
            "domain": {"q0": [float(self.box_lower[0]), float(self.box_upper[0])],
                       "c": [-float(self.c_max), float(self.c_max)]},
            "pendulum": asdict(self.pendulum),
        }


# Table I of the paper: (n, T, u_max). d = 11 samples for every system.
SYSTEMS: dict[int, System] = {
    sid: System(sid, n, T, u)
    for sid, (n, T, u) in {
        1: (5, 0.5, 0.5),
        2: (5, 0.5, 0.6),
        3: (5, 1.0, 0.5),
        4: (5, 1.0, 0.6),
        5: (6, 0.5, 0.5),
        6: (6, 0.5, 0.6),
        7: (6, 1.0, 0.5),
        8: (6, 1.0, 0.6),
    }.items()
}


FAMILY_FILE = Path(__file__).with_name("systems.json")


def load_family_systems(path: Path = FAMILY_FILE) -> dict[int, System]:
    """The systems listed in `path` (`{"systems": [{"id", "n", "T", "u_max", "d"?, "note"?}, ...]}`).

    Ids must be integers above Table I's and unique; a missing file lists none. Every entry is
    checked as a System is (n, T, d, u_max), so a bad file fails on import with its entry named.
    """
    if not path.is_file():
        return {}
    try:
        entries = json.loads(path.read_text())["systems"]
    except (ValueError, KeyError, TypeError) as exc:
        raise InputError(f"{path}: not a systems file ({exc})") from None
    out: dict[int, System] = {}
    for entry in entries:
        sid = entry.get("id") if isinstance(entry, dict) else None
        if isinstance(sid, bool) or not isinstance(sid, int) or sid in SYSTEMS or sid in out or sid < 1:
            raise InputError(f"{path}: system id {sid!r} must be a new positive integer (Table I holds 1-8)")
        unknown = set(entry) - {"id", "n", "T", "u_max", "d", "note"}
        if unknown:
            raise InputError(f"{path}: system {sid} has unknown fields {sorted(unknown)}")
        try:
            out[sid] = System(sid, int(entry["n"]), float(entry["T"]), float(entry["u_max"]), int(entry.get("d", 11)))
        except KeyError as exc:
            raise InputError(f"{path}: system {sid} lacks {exc}") from None
    return out


FAMILY_SYSTEMS: dict[int, System] = load_family_systems()
ALL_SYSTEMS: dict[int, System] = {**SYSTEMS, **FAMILY_SYSTEMS}


def get_system(system_id: int | str) -> System:
    """The system with this id (Table I or `systems.json`); InputError naming the valid ids otherwise."""
    valid = f"valid ids are {sorted(ALL_SYSTEMS)}"
    try:
        key = int(system_id)
    except (TypeError, ValueError):
        raise InputError(f"unknown system {system_id!r}: {valid}") from None
    if key not in ALL_SYSTEMS or str(system_id).strip() not in {str(key), f"{key}.0"}:
        raise InputError(f"unknown system {system_id!r}: {valid}")
    return ALL_SYSTEMS[key]


def order_family(system: System) -> list[System]:
    """The Bezier-order family of `system`: every known system with its (T, u_max, d), by n."""
    same = [s for s in ALL_SYSTEMS.values() if (s.T, s.u_max, s.d) == (system.T, system.u_max, system.d)]
    return sorted(same, key=lambda s: s.n)


def systems_table(systems: "dict[int, System] | None" = None) -> "list[dict]":
    """Systems as rows (id, n, T, u_max, d, domain): Table I unless `systems` is given."""
    return [
        {"id": s.id, "n": s.n, "T": s.T, "u_max": s.u_max, "d": s.d,
         "q0_range": f"[{s.box_lower[0]:.3f}, {s.box_upper[0]:.3f}]", "c_max": s.c_max}
        for s in (SYSTEMS if systems is None else systems).values()
    ]
