"""The goal states a found sequence reaches (the paper's Fig. 9 idea): its forward reachable set.

For a fixed sequence pi = (p_1, ..., p_l) and start x0, the states reachable at the end of the plan are
R(pi, x0) = {H_T omega_l : omega_s in S_{p_s}, H_0 omega_1 = x0, H_T omega_s = H_0 omega_{s+1}}, the
projection of the sequence LP's feasible set (eq. (7) with pi fixed and the xf rows left out) onto the
last segment's end state: a convex polygon in (q, qd), computed exactly by support-function refinement
(`graph.project_polygon`). Every goal in it is reached by the same sequence with one more LP, no search;
sts's found sequence for the swing-up reaches xf = [pi, 0] by construction, and R shows how far around it
the same plan extends.

`write_goal_sets` stores, per system, the polygon of the sequence that sts (the paper's configuration,
l_max 9) found for the swing-up on the default library, read from the current records; the report draws
it (results/reference/system-K-goalset.json; docs/formats.md, "Goal sets").
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from .builder import FormulationBuilder
from .fsutil import atomic_write
from .graph import project_polygon
from .library import PolytopeLibrary
from .records import ROOT

REFERENCE_DIR = ROOT / "results" / "reference"


def as_inequalities(model) -> tuple[np.ndarray, np.ndarray]:
    """{x : row_lo <= A x <= row_hi, col_lo <= x <= col_hi} as {x : G x <= h} (dense; infinite sides dropped)."""
    A = sp.csr_matrix(model.A).toarray()
    n = A.shape[1]
    eye = np.eye(n)
    hi, lo = np.isfinite(model.row_hi), np.isfinite(model.row_lo)
    G = np.vstack([A[hi], -A[lo], eye, -eye])
    h = np.concatenate([model.row_hi[hi], -model.row_lo[lo], model.col_hi, -model.col_lo])
    return G, h


def goal_set(library: PolytopeLibrary, sequence, x0) -> np.ndarray:
    """Vertices (CCW, (q, qd)) of R(pi, x0), the states the sequence reaches at its end from x0."""
    builder = FormulationBuilder(library)
    model = builder.sequence_lp(list(sequence), np.asarray(x0, float), None)
    G, h = as_inequalities(model)
    l, n = len(sequence), library.n
    M = np.zeros((2, l * n))
    M[:, (l - 1) * n:] = library.system.segment.HT
    return project_polygon(G, h, M)


def goal_set_path(system_id: int) -> Path:
    return REFERENCE_DIR / f"system-{system_id}-goalset.json"


def write_goal_sets(frame, library_for) -> list[Path]:
    """For each system, the goal set of the sequence sts (l_max 9, default options) found for the swing-up
    on the default library in the current records `frame`; `library_for(system)` loads the library."""
    paths = []
    sel = frame[(frame.method == "sts") & (frame.library_role == "default") & (frame.status == "solved")]
    for sid, grp in sel.groupby("system"):
        grp = grp[grp.options.map(lambda o: o.get("lmax") == 9.0 and not o.get("precondition")
                                  and not o.get("learn"))
                  & grp.x0.map(lambda v: list(v) == [0.0, 0.0]) & grp.xf.map(lambda v: list(v) == [np.pi, 0.0])]
        if not len(grp):
            continue
        r = grp.iloc[0]
        lib = library_for(int(sid))
        poly = goal_set(lib, r.sequence, r.x0)
        out = goal_set_path(int(sid))
        atomic_write(out, json.dumps({"system": int(sid), "library_sha256": lib.sha256, "x0": list(r.x0),
                                      "sequence": [int(i) for i in r.sequence],
                                      "polygon": np.round(poly, 6).tolist()}) + "\n")
        paths.append(out)
    return paths


def read_goal_set(system_id: int) -> dict | None:
    path = goal_set_path(system_id)
    return json.loads(path.read_text()) if path.is_file() else None
