"""The benchmark grid: a grid file -> cells -> one result record per (cell, repeat).

- A grid is data (`grids/paper.json`, `grids/quick.json`, or any JSON file of the same
  shape): entries of method, systems, options, library role, repeats, time limit and
  queries; per-method defaults for repeats, warm-ups and time limits.
- A cell's key holds everything that changes the question (system, query, method,
  resolved options, time limit, library role); its provenance everything that changes
  the answer (the source files the method runs, the library's content, solver and
  version). A cell is skipped when a record of the same key, provenance and repeat is
  present, so editing one formulation re-runs its cells only, a new library re-runs
  its cells, and a changed grid entry re-runs that entry. `fresh=True` re-measures all.
- Each cell runs in a forked child with a hard wall-clock limit (time limit x 1.5 +
  30 s); a hang or a crash becomes a record with status timeout or error, at its limit.
- Several runners on one location cooperate through leases (`paamp_bench.leases`).
- Timing is done inside the child by the formulation (a monotonic clock around what
  the paper times), after `warmup` untimed solves of another query (x0 to x0, holding
  the start), so that no timed solve is warmed up on the query it times.
"""

from __future__ import annotations

import itertools
import json
import multiprocessing as mp
import os
import platform
import subprocess
import time
from collections import deque
from datetime import datetime, timezone
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

import numpy as np

from .errors import InputError
from .fsutil import atomic_write
from .leases import DEFAULT_TTL_S, Lease, claim
from .harness import Cell, CellProcess, calibration_ms, failure_result, run_cell, variant
from .records import ROOT, CellKey, Provenance, Record, Result, canonical_digest, hash_files, method_code_files, record_file_name
from .systems import ALL_SYSTEMS, SYSTEMS, X0_DEFAULT, XF_DEFAULT

GRID_DIR = ROOT / "grids"
RESULTS = ROOT / "results"
DEFAULT_RECORDS = RESULTS / "records"
DEFAULT_TIME_LIMIT = 60.0
GRID_FIELDS = {"method", "systems", "options", "library", "repeats", "time_limit", "queries", "planner"}
PLANNERS = ("cold", "warm")


# ---- grids --------------------------------------------------------------------------------------
def load_grid(spec: dict | str | Path) -> dict:
    """A grid by name (a file in grids/), by path, or as a dict; checked for shape."""
    if isinstance(spec, (str, Path)):
        path = Path(spec)
        if not path.suffix and (GRID_DIR / f"{spec}.json").is_file():
            path = GRID_DIR / f"{spec}.json"
        try:
            spec = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            names = ", ".join(p.stem for p in sorted(GRID_DIR.glob("*.json")))
            raise InputError(f"grid {spec}: {exc} (named grids: {names})") from None
    if not isinstance(spec, dict) or not isinstance(spec.get("cells"), list):
        raise InputError("a grid is a JSON object with a 'cells' list")
    for entry in spec["cells"]:
        if not isinstance(entry, dict) or "method" not in entry or set(entry) - GRID_FIELDS:
            raise InputError(f"grid entry {entry!r}: needs 'method'; allowed fields are {sorted(GRID_FIELDS)}")
    return spec


def _per_method(table: dict, method: str, default):
    return table.get(method, table.get("*", default))


def _positive(name: str, value, kind=float):
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value) or value <= 0 \
            or (kind is int and int(value) != value):
        raise InputError(f"{name} must be a positive {'integer' if kind is int else 'number'}, got {value!r}")
    return kind(value)


QUERY_SET_FIELDS = {"kinds", "first"}


def _query_set(spec: dict, sid: int) -> list[dict]:
    """A grid entry's {"kinds": [...], "first": N}: the system's committed query set (`queries.py`),
    those kinds (swing-up, planted, random; default all), the first N of them (default all)."""
    from .queries import load_query_set

    unknown = set(spec) - QUERY_SET_FIELDS
    if unknown:
        raise InputError(f"grid query set {spec!r}: unknown field(s) {sorted(unknown)}; allowed: kinds, first")
    kinds = spec.get("kinds", ["swing-up", "planted", "random"])
    if not isinstance(kinds, list) or not set(kinds) <= {"swing-up", "planted", "random"}:
        raise InputError(f"grid query set {spec!r}: kinds is a list of swing-up, planted, random")
    first = spec.get("first")
    if first is not None:
        first = _positive("query set first", first, int)
    return [q for q in load_query_set(sid) if q["kind"] in kinds][:first]


def _queries(entry: dict, sid: int) -> list[tuple[tuple[float, float], tuple[float, float]]]:
    queries = entry.get("queries", [{"x0": list(X0_DEFAULT), "xf": list(XF_DEFAULT)}])
    if isinstance(queries, dict):
        queries = _query_set(queries, sid)
    out = []
    for q in queries:
        try:
            x0, xf = tuple(map(float, q["x0"])), tuple(map(float, q["xf"]))
        except (TypeError, KeyError, ValueError):
            raise InputError(f"grid query {q!r}: needs x0 and xf, two numbers each") from None
        if len(x0) != 2 or len(xf) != 2 or not np.all(np.isfinite(x0 + xf)):
            raise InputError(f"grid query {q!r}: x0 and xf are two finite numbers each")
        out.append((x0, xf))
    return out


def expand(grid: dict, systems: list[int] | None = None, methods: list[str] | None = None,
           repeats: int | None = None, time_limit: float | None = None) -> list[Cell]:
    """The cells of a grid after the filters, options resolved by each method's schema (bad ones refused)."""
    from formulations import REGISTRY

    if methods:
        unknown = [m for m in methods if m not in REGISTRY]
        if unknown:
            raise InputError(f"unknown method(s) {unknown}: available are {', '.join(sorted(REGISTRY))}")
    if time_limit is not None:
        _positive("time limit (s)", time_limit)
    cells = []
    for entry in grid["cells"]:
        method = entry["method"]
        if method not in REGISTRY:
            raise InputError(f"grid names unknown method {method!r}")
        if methods and method not in methods:
            continue
        options = REGISTRY[method].resolve_options(entry.get("options", {}))
        reps = repeats or _positive("repeats", entry.get("repeats", _per_method(grid.get("repeats", {}), method,
                                                                              1)), int)
        limit = time_limit or _positive("time_limit", entry.get("time_limit", _per_method(
            grid.get("time_limit", {}), method, DEFAULT_TIME_LIMIT)))
        warm = int(_per_method(grid.get("warmup", {}), method, 0))
        role = entry.get("library", "default")
        planner = entry.get("planner", "cold")
        if planner not in PLANNERS:
            raise InputError(f"grid entry {entry!r}: planner is cold (each query alone, the default) or warm "
                             "(the whole query list through one planner, in order)")
        chosen = [s for s in entry.get("systems", sorted(SYSTEMS)) if not systems or s in systems]
        for sid in chosen:
            if sid not in ALL_SYSTEMS:
                raise InputError(f"grid names unknown system {sid!r}: valid ids are {sorted(ALL_SYSTEMS)}")
            queries = _queries(entry, sid)
            if not queries:
                raise InputError(f"grid entry {entry!r}: no query for system {sid} (an empty query list or set)")
            if planner == "warm" and not isinstance(entry.get("queries"), dict):
                raise InputError(f"grid entry {entry!r}: planner warm runs a query set: give queries as "
                                 '{"kinds": [...], "first": N}')
            keys = _query_keys(int(sid), method, options, queries, float(limit), role, planner,
                               isinstance(entry.get("queries"), dict))
            if isinstance(entry.get("queries"), dict):  # a query set: one process per set and repeat
                cells.extend(Cell(keys[0], r, warm, queries=tuple(keys)) for r in range(reps))
                continue
            for key, r in itertools.product(keys, range(reps)):
                cells.append(Cell(key, r, warm))
    return cells


def merge_cells(*cell_lists: list[Cell]) -> list[Cell]:
    """The cells of several grids in order, each (keys, repeat) once: tiers share their common cells."""
    seen, out = set(), []
    for cells in cell_lists:
        for cell in cells:
            ident = (tuple(k.digest for k in cell.keys), cell.repeat)
            if ident not in seen:
                seen.add(ident)
                out.append(cell)
    return out


def _query_keys(sid: int, method: str, options: dict, queries: list, limit: float, role: str, planner: str,
                query_set: bool) -> list[CellKey]:
    """One key per query. A query set's keys carry its digest (of the ordered query list) and each
    query's position, so they never merge with the swing-up cells of the paper's tables; "warm" keys are
    answered in that order by one planner (the same query at another place is another question)."""
    if not query_set:
        return [CellKey(sid, method, options, x0, xf, limit, role) for x0, xf in queries]
    digest = canonical_digest([[list(x0), list(xf)] for x0, xf in queries])[:16]
    return [CellKey(sid, method, options, x0, xf, limit, role, planner, digest, i)
            for i, (x0, xf) in enumerate(queries)]


# ---- provenance -----------------------------------------------------------------------------------
def git_sha() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                             timeout=10)
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "paamp_bench", "formulations"], cwd=ROOT,
                               capture_output=True, text=True, timeout=10).stdout.strip()
        return out.stdout.strip() + ("-dirty" if dirty else "") if out.returncode == 0 else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def environment() -> dict:
    """Machine, git, Python and package versions: described in each record, never part of its identity."""
    def v(name):
        try:
            return version(name)
        except PackageNotFoundError:
            return "missing"

    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"machine": f"{platform.node()} | {cpu} | {os.cpu_count()} cores", "git_sha": git_sha(),
            "python": platform.python_version(),
            "versions": {k: v(k) for k in ("numpy", "scipy", "highspy", "ortools", "pandas", "pyomo")}}


class ProvenanceOf:
    """The expected provenance of a cell before it runs (code hash, library hash, solver version), memoised."""

    def __init__(self) -> None:
        from formulations import REGISTRY

        self.registry = REGISTRY
        self.env = environment()
        self._code: dict[str, tuple[str, tuple[str, ...]]] = {}
        self._solver: dict[str, tuple[str, str]] = {}
        self._library: dict[tuple[int, str], str] = {}

    def __call__(self, key: CellKey) -> Provenance:
        from .library import library_path, library_sha256

        cls = self.registry[key.method]
        if key.method not in self._code:
            files = method_code_files(cls)
            self._code[key.method] = (hash_files(files), files)
            method = cls()
            self._solver[key.method] = (method.solver, method.solver_version())
        lib = (key.system, key.library_role)
        if lib not in self._library:
            try:
                self._library[lib] = library_sha256(library_path(*lib))
            except InputError:
                self._library[lib] = "missing"  # the cell runs and records the error
        code_hash, files = self._code[key.method]
        solver, solver_version = self._solver[key.method]
        return Provenance(code_hash, files, self._library[lib], solver, solver_version, **self.env)


# ---- what a grid still needs --------------------------------------------------------------------
STATUS_COLUMNS = ("method", "cells", "current", "pending", "new", "current worker-min", "pending worker-min (est.)")


def grid_status(cells: list[Cell], location: Path) -> "pd.DataFrame":  # noqa: F821
    """Per method, what `run_grid` would do with these cells now: `current` cells have a record of their
    present provenance (every query of a replanning cell), so they are skipped; `pending` ones have only
    records of another provenance (the code, library or solver changed since: re-measured by the next
    run), `new` ones none. `current worker-min` sums the current cells' cell_wall_s; `pending worker-min
    (est.)` the cell walls of the pending cells' newest older records, an estimate of the re-measure."""
    import pandas as pd

    location = Path(location)
    prov = ProvenanceOf()
    older: dict[tuple[str, int], list[Path]] = {}
    for path in location.glob("*-*-r*.json") if location.is_dir() else ():
        key_part, _, rest = path.name.partition("-")
        older.setdefault((key_part, int(rest.rsplit("-r", 1)[1][:-5])), []).append(path)
    rows: dict[str, dict] = {}
    for cell in cells:
        p = prov(cell.key)
        row = rows.setdefault(cell.key.method, dict.fromkeys(STATUS_COLUMNS[1:], 0))
        row["cells"] += 1
        files = [location / record_file_name(k, p, cell.repeat) for k in cell.keys]
        if all(f.is_file() for f in files):
            row["current"] += 1
            row["current worker-min"] += (_cell_wall(files[0]) or 0.0) / 60.0
            continue
        earlier = sorted(older.get((cell.key.digest[:16], cell.repeat), []), key=lambda f: f.stat().st_mtime)
        if earlier:
            row["pending"] += 1
            row["pending worker-min (est.)"] += (_cell_wall(earlier[-1]) or 0.0) / 60.0
        else:
            row["new"] += 1
    # unrounded: the tier totals sum these; the tables round what they show
    return pd.DataFrame([{"method": m, **r} for m, r in sorted(rows.items())], columns=list(STATUS_COLUMNS))


def tier_table(location: Path) -> "pd.DataFrame":  # noqa: F821
    """Per tier (the main job; the extended tier's cells beyond it), the cells by state (`grid_status`)
    and the methods with cells that are not current."""
    import pandas as pd

    main = expand(load_grid("paper"))
    extended = merge_cells(main, expand(load_grid("extended")))[len(merge_cells(main)):]
    rows = []
    for tier, cells in (("main (`run-all`)", main), ("extended (`run-all --extended`, beyond the main job)", extended)):
        st = grid_status(cells, location)
        total = st.drop(columns="method").sum()
        short = st[st.current < st.cells]
        rows.append({"tier": tier, **{c: total[c].item() for c in st.columns if c != "method"},
                     "methods not current": ", ".join(f"{r.method} ({r.pending} pending, {r.new} new)"
                                                      for r in short.itertuples()) or "none"})
    out = pd.DataFrame(rows).astype({c: int for c in ("cells", "current", "pending", "new")})
    return out.round({"current worker-min": 1, "pending worker-min (est.)": 1})


def status_text(status: "pd.DataFrame", location: Path) -> str:  # noqa: F821
    """`run-all --plan`'s answer: the per-method table and its totals."""
    total = status.drop(columns="method").sum()
    shown = status.round({"current worker-min": 1, "pending worker-min (est.)": 1})
    return (shown.to_string(index=False) + "\n" + f"{int(total['cells'])} cells: {int(total['current'])} current "
            f"in {location} ({total['current worker-min']:.1f} worker-min), {int(total['pending'])} pending "
            f"re-measure (about {total['pending worker-min (est.)']:.1f} worker-min by their last records), "
            f"{int(total['new'])} never measured; `run-all` without --plan runs the pending and new ones")


def _cell_wall(path: Path) -> float | None:
    """A record file's cell_wall_s (None if unreadable or absent)."""
    try:
        return json.loads(path.read_text()).get("cell_wall_s")
    except (OSError, ValueError):
        return None


# ---- the grid loop --------------------------------------------------------------------------------
def check_location(location: Path) -> Path:
    """A results folder: it may be new, but its parent must exist (a mistyped path is not created)."""
    location = Path(location)
    if location.exists() and not location.is_dir():
        raise InputError(f"--results {location}: is a file; results are a folder of record files")
    if not location.parent.is_dir():
        raise InputError(f"--results {location}: its folder {location.parent} does not exist")
    return location


def run_grid(cells: list[Cell], location: Path, workers: int = 1, progress: bool | None = None,
             scheduler: str | None = None, fresh: bool = False, lease_ttl: float = DEFAULT_TTL_S) -> dict:
    """Run the cells that have no record of their current provenance in `location`; returns counts."""
    from .progress import CellProgress

    location = check_location(location)
    location.mkdir(exist_ok=True)
    leases = location / "leases"
    prov = ProvenanceOf()
    planned = [(c, prov(c.key)) for c in cells]

    def done(cell: Cell, p: Provenance) -> bool:  # a replanning cell is done when every query of it is
        return all((location / record_file_name(k, p, cell.repeat)).is_file() for k in cell.keys)

    todo = planned if fresh else [(c, p) for c, p in planned if not done(c, p)]
    counts = {"cells": len(cells), "skipped": len(cells) - len(todo), "ran": 0, "by_others": 0}
    if not todo:
        return counts
    calibration = calibration_ms()
    bar = CellProgress(len(todo), enable=progress)

    def record(cell: Cell, p: Provenance, results: list[Result], wall: float | None, lease: Lease | None) -> None:
        """One record per query of the cell (cell_wall_s: the whole cell's wall time, for a replanning
        cell its whole sequence)."""
        stamped = Provenance(**{**p.to_json(), "code_files": p.code_files,
                                "timestamp": datetime.now(timezone.utc).isoformat(timespec="seconds")})
        for key, result in zip(cell.keys, results, strict=True):
            rec = Record(key, cell.repeat, stamped, result, round(calibration, 5),
                         None if wall is None else round(wall, 3), cell.warmup, variant(key))
            atomic_write(location / rec.file_name, json.dumps(rec.to_json(), indent=1) + "\n")
        if lease is not None:
            lease.release()
        counts["ran"] += 1
        bar.finished(cell.label, results[-1])

    if scheduler:
        _run_dask(todo, scheduler, record, leases, lease_ttl)
        bar.close()
        return counts
    pending = deque(todo)
    waiting: list = []  # held by another runner: retried until its record appears or its lease goes stale
    running: list[tuple[CellProcess, Provenance, Lease]] = []
    last_renew = time.monotonic()
    while pending or running or waiting:
        while pending and len(running) < workers:
            cell, p = pending.popleft()
            name = record_file_name(cell.key, p, cell.repeat)
            if done(cell, p) and not fresh:
                counts["by_others"] += 1
                bar.skipped()
                continue
            lease = claim(leases, name, lease_ttl)
            if lease is None:
                waiting.append((cell, p))
                continue
            if done(cell, p) and not fresh:  # finished by another runner between the look and the claim
                lease.release()
                counts["by_others"] += 1
                bar.skipped()
                continue
            running.append((CellProcess(cell), p, lease))
        time.sleep(0.005)
        for entry in list(running):
            cp, p, lease = entry
            out = cp.poll()
            if out is not None:
                running.remove(entry)
                record(cp.cell, p, *out, lease)
        if time.monotonic() - last_renew > lease_ttl / 4:
            for _, _, lease in running:
                lease.renew()
            last_renew = time.monotonic()
        if not pending and waiting and len(running) < workers:
            time.sleep(0.2)
            fresh = False  # a cell another runner holds is done by it: wait for its record, do not redo it
            pending.extend(waiting)
            waiting.clear()
    bar.close()
    return counts


def _run_dask(todo, scheduler: str, record, leases: Path, lease_ttl: float) -> None:
    """Cells on a Dask cluster; this process claims, renews and writes (records land in one place)."""
    try:
        from dask.distributed import Client, as_completed
    except ImportError:
        raise InputError("--scheduler needs dask.distributed: pip install 'paamp-bench[dask]'") from None
    with Client(scheduler) as client:
        futures = {}
        for cell, p in todo:
            lease = claim(leases, record_file_name(cell.key, p, cell.repeat), lease_ttl)
            if lease is not None:
                futures[client.submit(_run_isolated, cell, pure=False)] = (cell, p, lease)
        for fut in as_completed(futures):
            cell, p, lease = futures[fut]
            results, wall = fut.result()
            record(cell, p, [Result.from_json(r) for r in results], wall, lease)
            for _, _, other in futures.values():
                other.renew()


def _run_isolated(cell: Cell) -> tuple[list[dict], float | None]:
    """For Dask workers: the same forked child with its hard limit, run inside the worker.

    A daemonic worker process may not fork children; there the cell runs in the worker
    itself (the worker is then the isolation, and the hard limit is the solver's own).
    Start workers with the config distributed.worker.daemon = False to keep the hard limit.
    """
    if mp.current_process().daemon:
        try:
            return run_cell(cell)
        except Exception as exc:  # noqa: BLE001 - an error record, as for a forked child
            return [failure_result(k, "error", f"{type(exc).__name__}: {exc}").to_json() for k in cell.keys], None
    cp = CellProcess(cell)
    while True:
        out = cp.poll()
        if out is not None:
            return [r.to_json() for r in out[0]], out[1]
        time.sleep(0.01)
