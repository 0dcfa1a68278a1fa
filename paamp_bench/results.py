"""The Result record: one tidy row per solve (DESIGN.md sections 2 and 4).

`Result.to_json()` is the solution JSON that `solve --json` prints; `row()`
is the flat dictionary that run-all appends to results/runs.csv.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

STATUSES = ("solved", "infeasible", "not_found", "timeout", "error")

STATUS_MEANING = {
    "solved": "a trajectory was found and passed the independent verifier",
    "infeasible": "proved: no admissible sequence of at most the stated length exists on this library",
    "not_found": "search exhausted or a candidate/horizon limit reached without a proof either way",
    "timeout": "the time limit was reached before an answer or a proof",
    "error": "the solver failed or the answer did not pass verification; see message",
}


@dataclass
class Result:
    """Outcome of one formulation on one (library, x0, xf, settings)."""

    system: dict
    method: str
    settings: dict
    status: str
    x0: list[float]
    xf: list[float]
    k: int | None = None
    l: int | None = None
    lT: float | None = None
    t_solve_ms: float | None = None
    t_init_ms: float | None = None
    t_build_ms: float | None = None
    library: str = ""
    library_sha256: str = ""
    sequence: list[int] = field(default_factory=list)
    omegas: list[list[float]] = field(default_factory=list)
    solver: str = ""
    solver_version: str = ""
    nodes: int | None = None
    lps: int | None = None
    t_lp_ms: float | None = None
    message: str = ""
    verification: dict = field(default_factory=dict)
    per_horizon: list[dict] = field(default_factory=list)
    model_size: dict = field(default_factory=dict)
    objective: float | None = None

    def __post_init__(self) -> None:
        if self.status not in STATUSES:
            raise ValueError(f"status {self.status!r} is not one of {STATUSES}")

    @property
    def solved(self) -> bool:
        return self.status == "solved"

    def to_json(self) -> dict[str, Any]:
        """The solution JSON of DESIGN.md section 4, plus the extra fields of this row."""
        out = {
            "system": self.system,
            "method": self.method,
            "settings": self.settings,
            "status": self.status,
            "x0": list(map(float, self.x0)),
            "xf": list(map(float, self.xf)),
            "k": self.k,
            "l": self.l,
            "lT": self.lT,
            "t_solve_ms": self.t_solve_ms,
            "t_init_ms": self.t_init_ms,
            "library": self.library,
            "segments": [{"polytope": int(p), "omega": list(map(float, w))}
                         for p, w in zip(self.sequence, self.omegas)],
        }
        extra = asdict(self)
        for key in ("system", "method", "settings", "status", "x0", "xf", "k", "l", "lT", "t_solve_ms",
                    "t_init_ms", "library", "sequence", "omegas"):
            extra.pop(key)
        out.update(extra)
        return _clean(out)

    def dumps(self) -> str:
        return json.dumps(self.to_json(), indent=2)

    def row(self) -> dict[str, Any]:
        """Flat columns for the tidy results table."""
        v = self.verification or {}
        return {
            "system": self.system.get("id"),
            "method": self.method,
            "settings": json.dumps(self.settings, sort_keys=True),
            "status": self.status,
            "k": self.k,
            "l": self.l,
            "lT": self.lT,
            "t_solve_ms": self.t_solve_ms,
            "t_init_ms": self.t_init_ms,
            "t_build_ms": self.t_build_ms,
            "nodes": self.nodes,
            "lps": self.lps,
            "t_lp_ms": self.t_lp_ms,
            "sequence": " ".join(map(str, self.sequence)),
            "solver": self.solver,
            "solver_version": self.solver_version,
            "verified": bool(v.get("ok", False)),
            "max_sample_torque": v.get("max_sample_torque"),
            "dense_max_torque": v.get("dense_max_torque"),
            "replay_error": v.get("replay_error"),
            "rows": self.model_size.get("rows"),
            "cols": self.model_size.get("cols"),
            "binaries": self.model_size.get("binaries"),
            "objective": self.objective,
            "per_horizon_ms": json.dumps([round(h.get("t_solve_ms", 0.0), 3) for h in self.per_horizon]),
            "library_sha256": self.library_sha256[:16],
            "message": self.message,
        }


def _clean(obj):
    """JSON-safe: numpy scalars to Python, non-finite floats to None."""
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj
