"""Portable instances: the exact model a method solves, written as MPS or LP with a JSON manifest.

For a MILP method at horizon l it is the one builder's model of that method (its form,
graph rows and options, paper eq. (7) with pi free); for sts the fixed-sequence LP of the
sequence it finds (eq. (7) with pi fixed). Columns are the l omegas (l x n, segment by
segment), then the binaries z_si (l x m) and any auxiliary columns; the manifest says
where each block starts, so a plan can be read back from any solver's solution. Where
the results records prove the minimal horizon l* of this method on this library, the
manifest states the known answer: infeasible for l < l*, feasible at l*.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from .errors import InputError
from .fsutil import atomic_write

FORMATS = ("mps", "lp")


def _known_answer(system_id: int, method: str, l: int) -> str:
    """From the current records of the default swing-up: 'infeasible' below l*, 'feasible' at l*, else ''."""
    from .records import Results
    from .runner import DEFAULT_RECORDS

    try:
        df = Results.load(DEFAULT_RECORDS).current().frame
    except InputError:
        return ""
    hit = df[(df.system == system_id) & (df.method == method) & (df.library_role == "default")
             & (df.status == "solved") & df.variant.map(lambda v: not v)]
    if hit.empty:
        return ""
    best = int(hit["l"].min())
    return "infeasible (proved by the horizon sweep)" if l < best else ("feasible" if l == best else "")


def export_instance(library, method_name: str, horizon: int | None, x0, xf, fmt: str, out: Path,
                    options: dict | None = None) -> dict:
    """Write the model and `<out>.json`; returns the manifest."""
    from formulations import Problem, get_method
    from formulations.layered import LayeredHighs
    from formulations.milp import MilpFormulation

    from .lp import new_highs, pass_arrays, quiet_stdout

    if fmt not in FORMATS:
        raise InputError(f"--format must be one of {FORMATS}, got {fmt!r}")
    out = Path(out)
    if out.is_dir() or not out.parent.is_dir():
        raise InputError(f"--out {out}: give a file name in an existing folder")
    method = get_method(method_name)
    opts = method.resolve_options(options or {})
    problem = Problem(library, x0, xf, options=opts)
    if isinstance(method, LayeredHighs):  # one model over L layers (--horizon, else max_horizon)
        horizon = horizon or opts["max_horizon"]
        model = method.compiled(library).milp(horizon, problem.x0, problem.xf, "bigm",
                                              predecessors=problem.graph.predecessors, objective=method.objective,
                                              support_rows=True, free_end=True)
        kind, known = "layered-milp", ""
    elif isinstance(method, MilpFormulation) and not method.name.startswith("gdp-"):
        if horizon is None or horizon < 1:
            raise InputError("--horizon L (a positive number of segments) is needed for a MILP method")
        pred = problem.graph.predecessors if method.graph_aware else None
        model = method.compiled(library).milp(horizon, problem.x0, problem.xf, method.form, predecessors=pred,
                                              objective=opts["objective"],
                                              support_rows=opts.get("support_rows", False))
        kind, known = "milp", _known_answer(library.system.id, method.name, horizon)
    elif method.name == "sts":
        result = method.run(problem)
        if result.status != "solved":
            raise InputError(f"sts found no sequence to export ({result.status}: {result.message})")
        model = method.compiled(library).sequence_lp(result.sequence, problem.x0, problem.xf)
        horizon, kind, known = len(result.sequence), "sequence-lp", "feasible"
    else:
        raise InputError(f"{method_name}: export writes the builder's MILPs and sts's sequence LP; a Pyomo GDP "
                         "model is exported through its builder twin (gdp-bigm-highs -> bigm-highs)")
    h = new_highs()
    pass_arrays(h, model.c, model.A, model.row_lo, model.row_hi, model.col_lo, model.col_hi, model.integrality)
    path = out if out.suffix == f".{fmt}" else out.with_name(out.name + f".{fmt}")
    tmp = path.with_name(f".{path.stem}.tmp.{fmt}")  # HiGHS writes by path and reads the format from the suffix
    try:
        with quiet_stdout():
            h.writeModel(str(tmp))
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    manifest = {"file": path.name, "format": fmt, "kind": kind, "system": library.system.to_json(),
                "method": method.name, "options": opts, "horizon": int(horizon),
                "x0": problem.x0.tolist(), "xf": problem.xf.tolist(),
                "library": str(library.path or ""), "library_sha256": library.sha256,
                "columns": {"omega": [0, int(horizon) * library.n],
                            "z": [int(model.z_cols.min()), int(model.z_cols.max()) + 1]
                            if model.z_cols is not None and model.z_cols.size else None,
                            "ended": [int(model.stop_cols[0]), int(model.stop_cols[-1]) + 1]
                            if model.stop_cols is not None else None,
                            "total": int(model.A.shape[1])},
                "rows": int(model.A.shape[0]), "binaries": int(np.count_nonzero(model.integrality)),
                "sense": "minimise", "known_answer": known}
    if kind == "sequence-lp":
        manifest["sequence"] = model.info.get("sequence")
    atomic_write(path.with_name(path.name + ".json"), json.dumps(manifest, indent=1) + "\n")
    return manifest


def export_set(out_dir: Path, systems: list[int], methods: list[str], horizons: list[int], fmt: str,
               kinds: list[str] | None = None, first: int | None = None, options: dict | None = None,
               progress=None) -> list[dict]:
    """A whole instance collection (MIPLIB-style): for every system, query of its committed query set
    (those kinds, the first N) and method, the exact model (a MILP at each horizon; for sts the
    fixed-sequence LP of the sequence it finds), with its manifest, plus `index.json` and `index.csv`
    listing them all. A query sts finds no plan for is listed with the reason and no file."""
    import pandas as pd

    from .library import default_library_path, load_library
    from .queries import load_query_set

    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(f"--set {out_dir}: is a file; an instance set is a folder")
    if not out_dir.parent.is_dir():
        raise InputError(f"--set {out_dir}: its folder {out_dir.parent} does not exist")
    if any(h < 1 for h in horizons):
        raise InputError(f"--horizons must be positive numbers of segments, got {horizons}")
    out_dir.mkdir(exist_ok=True)
    kinds = kinds or ["swing-up", "planted", "random"]
    index = []
    for sid in systems:
        lib = load_library(default_library_path(sid), sid)
        queries = [q for q in load_query_set(sid) if q["kind"] in kinds][:first]
        for q in queries:
            for method in methods:
                for l in ([None] if method == "sts" else horizons):
                    name = f"s{sid}-q{q['id']:03d}-{method}" + ("" if l is None else f"-l{l}")
                    entry = {"system": sid, "query": q["id"], "query_kind": q["kind"], "method": method,
                             "planted_l": q.get("planted_l")}
                    try:
                        manifest = export_instance(lib, method, l, q["x0"], q["xf"], fmt, out_dir / name, options)
                    except InputError as exc:
                        if method != "sts" or "found no sequence" not in str(exc):
                            raise
                        entry.update(file=None, note=str(exc))
                    else:
                        entry.update({k: manifest[k] for k in ("file", "kind", "horizon", "rows", "binaries",
                                                               "known_answer", "library_sha256")},
                                     columns=manifest["columns"]["total"])
                    index.append(entry)
                    if progress is not None:
                        progress(entry)
    atomic_write(out_dir / "index.json", json.dumps({"format": fmt, "instances": index}, indent=1) + "\n")
    atomic_write(out_dir / "index.csv", pd.DataFrame(index).to_csv(index=False))
    return index
