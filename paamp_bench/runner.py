"""The benchmark grid: systems x methods x settings x repetitions -> results/runs.csv.

- The grid is declarative (`PAPER_GRID`, `QUICK_GRID`, or a JSON file of the
  same shape), filtered by system and method.
- Each cell runs in a forked child process with a hard wall-clock limit
  (the cell's time limit x 1.5 + 30 s): a hang or a crash becomes a row with
  status timeout or error, and the other cells go on.
- Rows are appended to the CSV as each cell finishes, by rewriting the file to
  a temporary name and renaming it (atomic: a SIGKILL leaves the old or the new
  file, never half a row). A rerun skips cells already present for the same
  code version (a hash of the package sources); rows of another code version
  stay in the file but are never mixed into a report.
- Timing is done inside the child by the formulation (monotonic clock around
  what the paper times), after `warmup` untimed solves of the same problem
  (1 for sts, whose millisecond solves would otherwise time cold caches).
  With --workers 2 two cells run at once, one per core.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import multiprocessing as mp
import os
import platform
import subprocess
import sys
import tempfile
import time
import traceback
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from .errors import InputError
from .systems import SYSTEMS, X0_DEFAULT, XF_DEFAULT

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "results"

ALL = sorted(SYSTEMS)
MILP_LIMIT = 60.0
CERTIFIED_BAND = "results/libraries/system-{system}-certified-band.npz"
PAPER_GRID = {
    "description": "reproduces the paper's Tables II/III and compares every formulation on the same libraries",
    "repeats": {"sts": 5, "bnb": 3, "*": 1},
    "warmup": {"sts": 1, "*": 0},
    "time_limit": {"sts": 60.0, "bnb": 120.0, "*": MILP_LIMIT},
    "cells": [
        {"method": "sts", "systems": [1, 3, 5], "options": {"lmax": 1}},
        {"method": "sts", "systems": ALL, "options": {"lmax": 9}},
        {"method": "sts", "systems": ALL, "options": {"lmax": 300}},
        {"method": "sts", "systems": ALL, "options": {"lmax": 9, "precondition": True}},
        {"method": "sts", "systems": ALL, "options": {"lmax": 300, "precondition": True}},
        {"method": "bnb", "systems": ALL, "options": {}},
        # the MILPs: three repetitions where they solve, one where they run into the limit
        *({"method": name, "systems": systems, "options": {}, "repeats": repeats}
          for name in ("bigm-highs", "hull-highs", "bigm-graph-highs", "hull-graph-highs", "bigm-scip", "hull-scip",
                       "bigm-ortools-highs")
          for systems, repeats in (([3, 4, 7, 8], 3), ([1, 2, 5, 6], 1))),
        # what big-M's support rows earn (the textbook big-M beside the default)
        {"method": "bigm-highs", "systems": [3, 4, 7, 8], "options": {"support_rows": False}, "repeats": 1},
        {"method": "bigm-scip", "systems": [3, 4, 7, 8], "options": {"support_rows": False}, "repeats": 1},
        # the readable Pyomo GDP references, on the systems every MILP solves
        *({"method": name, "systems": [3, 4, 7, 8], "options": {}, "repeats": 1}
          for name in ("gdp-bigm-highs", "gdp-hull-highs")),
        # the minimum-effort objective at the minimal horizon
        *({"method": name, "systems": [3, 4, 7, 8], "options": {"objective": "effort"}, "repeats": 1}
          for name in ("bigm-highs", "hull-highs", "bigm-scip")),
        # the second decomposition on the same queries
        {"method": "sts", "systems": ALL, "options": {"lmax": 9}, "library": CERTIFIED_BAND},
        {"method": "bnb", "systems": ALL, "options": {}, "library": CERTIFIED_BAND},
        # which branch-and-bound rule earns its speed
        {"method": "bnb", "systems": [3, 4, 7, 8], "options": {"relax": True}, "repeats": 1, "time_limit": 60.0},
        {"method": "bnb", "systems": [3, 4, 7, 8], "options": {"prefix": False}, "repeats": 1, "time_limit": 60.0},
        {"method": "bnb", "systems": [3, 4, 7, 8], "options": {"distance": False}, "repeats": 1, "time_limit": 60.0},
        {"method": "bnb", "systems": [3, 4, 7, 8], "options": {"graph": False, "distance": False}, "repeats": 1, "time_limit": 60.0},
    ],
}
QUICK_GRID = {
    "description": "the CI grid: deterministic k, l and status, and solve times normalised by a calibration LP",
    "repeats": {"sts": 5, "bnb": 3, "*": 1},
    "warmup": {"sts": 1, "*": 0},
    "time_limit": {"*": 60.0},
    "cells": [
        {"method": "sts", "systems": [3, 8], "options": {"lmax": 9}},
        {"method": "sts", "systems": [3, 8], "options": {"lmax": 300}},
        {"method": "sts", "systems": [2], "options": {"lmax": 9}},
        {"method": "bnb", "systems": [3, 8], "options": {}},
        {"method": "bigm-graph-highs", "systems": [8], "options": {}},
    ],
}


@dataclass(frozen=True)
class Cell:
    system: int
    method: str
    options_json: str
    repeat: int
    time_limit: float
    library: str = ""
    warmup: int = 0

    @property
    def options(self) -> dict:
        return json.loads(self.options_json)

    @property
    def cell_id(self) -> str:
        lib = f"@{Path(self.library).name}" if self.library else ""
        return f"s{self.system}/{self.method}/{self.options_json}{lib}"

    @property
    def key(self) -> tuple:
        return (self.cell_id, self.repeat)


def load_grid(spec: dict | str | Path) -> dict:
    if isinstance(spec, (str, Path)):
        try:
            spec = json.loads(Path(spec).read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise InputError(f"grid config {spec}: {exc}") from None
    if not isinstance(spec, dict) or "cells" not in spec:
        raise InputError("grid config needs a 'cells' list")
    return spec


def expand(grid: dict, systems: list[int] | None = None, methods: list[str] | None = None,
           repeats: int | None = None, time_limit: float | None = None) -> list[Cell]:
    """The cells of a grid, in a stable order, after the filters."""
    from formulations import REGISTRY

    def per_method(table: dict, method: str, default):
        return table.get(method, table.get("*", default))

    if methods:
        unknown = [m for m in methods if m not in REGISTRY]
        if unknown:
            raise InputError(f"unknown method(s) {unknown}: available are {', '.join(sorted(REGISTRY))}")
    if time_limit is not None and not (np.isfinite(time_limit) and time_limit > 0):
        raise InputError(f"time limit must be > 0 seconds, got {time_limit}")
    cells = []
    for entry in grid["cells"]:
        method = entry["method"]
        if method not in REGISTRY:
            raise InputError(f"grid names unknown method {method!r}")
        if methods and method not in methods:
            continue
        opts = json.dumps(entry.get("options", {}), sort_keys=True)
        reps = repeats or int(entry.get("repeats", per_method(grid.get("repeats", {}), method, 1)))
        limit = time_limit or float(entry.get("time_limit", per_method(grid.get("time_limit", {}), method,
                                                                         MILP_LIMIT)))
        warm = int(per_method(grid.get("warmup", {}), method, 0))
        for sid in entry.get("systems", ALL):
            if systems and sid not in systems:
                continue
            library = entry.get("library", "").format(system=sid)
            for r in range(reps):
                cells.append(Cell(int(sid), method, opts, r, limit, library, warm))
    return cells


# ---- environment and code version --------------------------------------------------------------
# modules that only present results: changing them does not change a number
PRESENTATION = {"report.py", "cli.py", "progress.py", "__main__.py"}


def code_version() -> str:
    """sha256 of the sources that produce numbers: what 'same code' means for resuming and reporting."""
    h = hashlib.sha256()
    for pkg in ("paamp_bench", "formulations"):
        for path in sorted((ROOT / pkg).glob("*.py")):
            if pkg == "paamp_bench" and path.name in PRESENTATION:
                continue
            h.update(path.name.encode())
            h.update(path.read_bytes())
    return h.hexdigest()[:16]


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
    from importlib.metadata import PackageNotFoundError, version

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
    return {"machine": f"{platform.node()} | {cpu} | {os.cpu_count()} cores",
            "python": platform.python_version(),
            "versions": json.dumps({k: v(k) for k in ("numpy", "scipy", "highspy", "ortools", "pandas")},
                                   sort_keys=True)}


# ---- the calibration LP ------------------------------------------------------------------------
def calibration_ms(repeats: int = 41) -> float:
    """Median time of one fixed sequence LP (system 8's library, a fixed 4-segment walk): the yardstick.

    Regressions compare t_solve / calibration, so a slower machine does not look like slower code.
    """
    from .builder import FormulationBuilder
    from .library import default_library_path, load_library
    from .lp import new_highs, pass_arrays

    lib = load_library(default_library_path(8), 8)
    fb = FormulationBuilder(lib)
    seqs = [[i, (i + 7) % lib.m, (i + 13) % lib.m, (i + 29) % lib.m] for i in range(10)]
    h = new_highs()
    h.setOptionValue("presolve", "off")
    times = []
    for r in range(repeats):
        t = time.perf_counter()
        for s in seqs:
            M = fb.sequence_lp(s, X0_DEFAULT, XF_DEFAULT)
            pass_arrays(h, M.c, M.A, M.row_lo, M.row_hi, M.col_lo, M.col_hi)
            h.run()
        times.append((time.perf_counter() - t) * 1e3 / len(seqs))
    return float(np.median(times))


# ---- running one cell ---------------------------------------------------------------------------
def run_cell(cell: Cell, solutions_dir: Path | None = None) -> dict:
    """Run one cell in this process and return its row (the child side)."""
    from formulations import Problem, get_method

    from .library import default_library_path, load_library

    t0 = time.perf_counter()
    lib_path = (Path(cell.library) if Path(cell.library).is_absolute() else ROOT / cell.library) \
        if cell.library else default_library_path(cell.system)
    lib = load_library(lib_path, cell.system)
    problem = Problem(lib, X0_DEFAULT, XF_DEFAULT, time_limit=cell.time_limit, options=cell.options)
    method = get_method(cell.method)
    if cell.warmup:
        # untimed: loads caches and code paths, as a long-running planner would have; capped at 1 s
        # because a cold start costs well under a millisecond and cannot matter to slower solves
        warm = Problem(lib, X0_DEFAULT, XF_DEFAULT, time_limit=min(cell.time_limit, 1.0), options=cell.options)
        for _ in range(cell.warmup):
            method.solve(warm)
    result = method.run(problem)
    row = result.row()
    if solutions_dir is not None and cell.repeat == 0 and result.sequence:
        solutions_dir.mkdir(parents=True, exist_ok=True)
        name = hashlib.sha256(cell.cell_id.encode()).hexdigest()[:16] + ".json"
        _atomic_write(solutions_dir / name, result.dumps())
        row["solution_file"] = str((solutions_dir / name).relative_to(ROOT)) if \
            (solutions_dir / name).is_relative_to(ROOT) else str(solutions_dir / name)
    row["cell_wall_s"] = round(time.perf_counter() - t0, 3)
    return row


def _child(cell: Cell, solutions_dir, conn) -> None:
    try:
        conn.send(("ok", run_cell(cell, solutions_dir)))
    except InputError as exc:
        conn.send(("error", f"bad input: {exc}"))
    except BaseException as exc:  # noqa: BLE001 - the parent turns it into an error row
        conn.send(("error", f"{type(exc).__name__}: {exc} | {traceback.format_exc(limit=3).splitlines()[-1]}"))
    finally:
        conn.close()


def hard_limit(cell: Cell) -> float:
    return cell.time_limit * 1.5 + 30.0


def failure_row(cell: Cell, status: str, message: str) -> dict:
    return {"system": cell.system, "method": cell.method, "settings": cell.options_json, "status": status,
            "message": message}


class CellProcess:
    """One cell in a forked child with a hard wall-clock limit."""

    def __init__(self, cell: Cell, solutions_dir: Path | None):
        ctx = mp.get_context("fork")
        self.cell = cell
        self.recv, send = ctx.Pipe(duplex=False)
        self.proc = ctx.Process(target=_child, args=(cell, solutions_dir, send), daemon=True)
        self.start = time.perf_counter()
        self.proc.start()
        send.close()

    def poll(self) -> dict | None:
        """The row once the child is done (or killed at its hard limit); None while it runs."""
        cell = self.cell
        if self.recv.poll():
            try:
                kind, payload = self.recv.recv()
            except (EOFError, OSError):
                kind, payload = "crash", None
            self.proc.join(5)
            if kind == "ok":
                return payload
            if kind == "error":
                return failure_row(cell, "error", payload)
        if not self.proc.is_alive():
            self.proc.join()
            code = self.proc.exitcode
            return failure_row(cell, "error", f"solver process died (exit code {code}) without a result")
        if time.perf_counter() - self.start > hard_limit(cell):
            self.proc.kill()
            self.proc.join()
            return failure_row(cell, "timeout", f"killed at the hard limit of {hard_limit(cell):.0f} s "
                                                f"(the solver ignored its own {cell.time_limit:g} s limit)")
        return None


# ---- the results file --------------------------------------------------------------------------
COLUMNS = ["cell_id", "repeat", "system", "method", "settings", "status", "k", "l", "lT", "t_solve_ms",
           "t_init_ms", "t_build_ms", "t_lp_ms", "nodes", "lps", "sequence", "solver", "solver_version",
           "verified", "max_sample_torque", "dense_max_torque", "replay_error", "rows", "cols", "binaries", "objective",
           "per_horizon_ms", "library_sha256", "message", "solution_file", "cell_wall_s", "calibration_ms",
           "code_version", "git_sha", "machine", "python", "versions", "timestamp"]


def _atomic_write(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    try:
        with os.fdopen(fd, "w", newline="") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def read_rows(path: Path) -> list[dict]:
    if not path.is_file():
        return []
    try:
        with open(path, newline="") as f:
            return list(csv.DictReader(f))
    except (OSError, csv.Error, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: unreadable results file ({exc})") from None


def append_row(path: Path, row: dict) -> None:
    """Append one row by an atomic rewrite (temp file + rename)."""
    existing = read_rows(path)
    if existing and list(existing[0].keys()) != COLUMNS:
        raise InputError(f"{path}: columns differ from this version's; move it aside or choose another --results")
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=COLUMNS, extrasaction="ignore")
    w.writeheader()
    w.writerows(existing)
    w.writerow({k: ("" if row.get(k) is None else row.get(k)) for k in COLUMNS})
    try:
        _atomic_write(path, buf.getvalue())
    except OSError as exc:
        raise OSError(f"cannot write results file {path}: {exc.strerror or exc}") from exc


def results_frame(path: Path | str = RESULTS / "runs.csv", current_only: bool = True):
    """The tidy results as a pandas DataFrame (rows of this code version unless current_only=False)."""
    import pandas as pd

    path = Path(path)
    if not path.is_file():
        return pd.DataFrame(columns=COLUMNS)
    df = pd.read_csv(path, dtype={"code_version": str, "sequence": str, "git_sha": str})
    if current_only and len(df):
        df = df[df["code_version"] == code_version()]
    return df


# ---- the grid loop ----------------------------------------------------------------------------
def run_grid(cells: list[Cell], results_path: Path, workers: int = 1, progress: bool | None = None,
             scheduler: str | None = None, solutions_dir: Path | None = None) -> dict:
    """Run the cells not yet in results_path for this code version; returns counts."""
    from .progress import progress_bar

    version = code_version()
    env = environment()
    sha = git_sha()
    done = {(r["cell_id"], int(r["repeat"])) for r in read_rows(results_path) if r.get("code_version") == version}
    todo = [c for c in cells if c.key not in done]
    counts = {"cells": len(cells), "skipped": len(cells) - len(todo), "ran": 0}
    if not todo:
        return counts
    calibration = calibration_ms()
    if solutions_dir is None:
        solutions_dir = results_path.parent / "solutions"

    def record(cell: Cell, row: dict) -> None:
        row.update(cell_id=cell.cell_id, repeat=cell.repeat, calibration_ms=round(calibration, 5),
                   code_version=version, git_sha=sha, timestamp=datetime.now(timezone.utc).isoformat(
                       timespec="seconds"), **env)
        append_row(results_path, row)
        counts["ran"] += 1

    bar = progress_bar(range(len(todo)), total=len(todo), desc="run-all", enable=progress)
    it = iter(bar)
    if scheduler:
        try:
            from dask.distributed import Client, as_completed
        except ImportError:
            raise InputError("--scheduler needs dask.distributed: pip install 'paamp-bench[dask]'") from None
        with Client(scheduler) as client:
            futures = {client.submit(_run_isolated, c, str(solutions_dir), pure=False): c for c in todo}
            for fut in as_completed(futures):
                record(futures[fut], fut.result())
                next(it, None)
        return counts
    running: list[CellProcess] = []
    queue = list(todo)
    while queue or running:
        while queue and len(running) < workers:
            running.append(CellProcess(queue.pop(0), solutions_dir))
        time.sleep(0.005)
        for cp in list(running):
            row = cp.poll()
            if row is not None:
                running.remove(cp)
                record(cp.cell, row)
                next(it, None)
    return counts


def _run_isolated(cell: Cell, solutions_dir: str) -> dict:
    """For Dask workers: the same forked child with its hard limit, run inside the worker.

    A daemonic worker process may not fork children; there the cell runs in the worker
    itself (the worker is then the isolation, and the hard limit is the solver's own).
    Start workers with the config distributed.worker.daemon = False to keep the hard limit.
    """
    if mp.current_process().daemon:
        try:
            return run_cell(cell, Path(solutions_dir))
        except Exception as exc:  # noqa: BLE001 - an error row, as for a forked child
            return failure_row(cell, "error", f"{type(exc).__name__}: {exc}")
    cp = CellProcess(cell, Path(solutions_dir))
    while True:
        row = cp.poll()
        if row is not None:
            return row
        time.sleep(0.01)


def run_all_cli(args) -> int:
    grid = QUICK_GRID if args.quick else PAPER_GRID
    if getattr(args, "config", None):
        grid = load_grid(args.config)
    cells = expand(grid, args.systems, args.methods, args.repeats, args.time_limit)
    path = Path(args.results)
    t0 = time.perf_counter()
    counts = run_grid(cells, path, workers=args.workers, scheduler=args.scheduler)
    print(f"run-all: {counts['ran']} cells run, {counts['skipped']} already in {path} for this code version "
          f"({time.perf_counter() - t0:.0f} s)")
    if not args.no_report:
        from .report import write_report

        out = write_report(path)
        print(f"report written to {out}")
    return 0


# ---- regression check ---------------------------------------------------------------------------
def compare(baseline, candidate, factor: float):
    """Cells whose status, k or l changed, or whose normalised median t_solve grew by more than factor."""
    import pandas as pd

    def summary(df):
        df = df.copy()
        df["t_norm"] = df["t_solve_ms"].astype(float) / df["calibration_ms"].astype(float)
        g = df.groupby("cell_id")
        return pd.DataFrame({"status": g["status"].agg(lambda s: "/".join(sorted(set(map(str, s))))),
                             "k": g["k"].agg(lambda s: "/".join(sorted(set(map(str, s))))),
                             "l": g["l"].agg(lambda s: "/".join(sorted(set(map(str, s))))),
                             "t_norm": g["t_norm"].median(), "t_solve_ms": g["t_solve_ms"].median()})

    b, c = summary(baseline), summary(candidate)
    problems = []
    for cell in b.index.union(c.index):
        if cell not in c.index:
            problems.append({"cell": cell, "what": "missing in candidate", "baseline": "", "candidate": ""})
            continue
        if cell not in b.index:
            continue  # new cells are not regressions
        for col in ("status", "k", "l"):
            if b.at[cell, col] != c.at[cell, col]:
                problems.append({"cell": cell, "what": f"{col} changed", "baseline": b.at[cell, col],
                                 "candidate": c.at[cell, col]})
        bt, ct = b.at[cell, "t_norm"], c.at[cell, "t_norm"]
        if np.isfinite(bt) and np.isfinite(ct) and ct > factor * max(bt, 1e-9) and \
                c.at[cell, "t_solve_ms"] > 1.0:  # sub-millisecond cells are all noise
            problems.append({"cell": cell, "what": f"t_solve x{ct / bt:.1f} (normalised) > x{factor:g}",
                             "baseline": f"{b.at[cell, 't_solve_ms']:.3f} ms",
                             "candidate": f"{c.at[cell, 't_solve_ms']:.3f} ms"})
    return pd.DataFrame(problems, columns=["cell", "what", "baseline", "candidate"])


def regress_cli(args) -> int:
    import pandas as pd

    if not np.isfinite(args.factor) or args.factor <= 1:
        raise InputError(f"--factor must be > 1, got {args.factor}")
    baseline_path = Path(args.baseline)
    if args.candidate:
        candidate = pd.read_csv(args.candidate)
    else:
        tmp = Path(tempfile.mkdtemp(prefix="paamp-regress-")) / "candidate.csv"
        cells = expand(QUICK_GRID)
        run_grid(cells, tmp, workers=1, solutions_dir=tmp.parent / "solutions")
        candidate = pd.read_csv(tmp)
    if args.write_baseline:
        candidate.to_csv(baseline_path, index=False)
        print(f"baseline written to {baseline_path} ({len(candidate)} rows)")
        return 0
    if not baseline_path.is_file():
        raise InputError(f"baseline {baseline_path} not found (make one with --write-baseline)")
    baseline = pd.read_csv(baseline_path)
    bad = compare(baseline, candidate, args.factor)
    cal_b = baseline["calibration_ms"].astype(float).median()
    cal_c = candidate["calibration_ms"].astype(float).median()
    print(f"calibration LP: baseline {cal_b:.4f} ms, this run {cal_c:.4f} ms; factor {args.factor:g}")
    if len(bad):
        print("REGRESSIONS:")
        print(bad.to_string(index=False))
        return 1
    print(f"no regression in {candidate['cell_id'].nunique()} cells")
    return 0
