"""Result records: one file per (cell, repeat), with a key and a provenance apart, and the Results table.

- `Result`: the outcome of one solve; `Result.to_json()` is the solution JSON that
  `solve --json` prints (docs/formats.md, section Solution JSON).
- `CellKey`: what was asked: system, query (x0, xf), method, resolved options (every
  default filled in, normalised by the method's schema), time limit, library role.
- `Provenance`: what answered: the hash of the source files the method runs, the
  library's content hash, solver and version (these four decide whether a record is
  current), and machine, git, Python, package versions, timestamp (which do not).
- `Record`: key + repeat + provenance + result + run facts (calibration LP, wall time).
  One JSON file per record, `<key>-<provenance>-r<repeat>.json`, written atomically.
- `Results`: a results location (a folder of records, or a file exported from one)
  as one typed pandas DataFrame whose columns come from these dataclasses.
"""

from __future__ import annotations

import ast
import hashlib
import json
import math
import types
import typing
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from .errors import InputError
from .fsutil import atomic_write

ROOT = Path(__file__).resolve().parent.parent
CODE_ROOT = ROOT  # where code files are hashed from (tests point it at a copy to edit)
RECORD_SCHEMA = 1
STATUSES = ("solved", "infeasible", "not_found", "timeout", "error")

STATUS_MEANING = {
    "solved": "a trajectory was found and passed the independent verifier",
    "infeasible": "proved: no admissible sequence of at most the stated length exists on this library",
    "not_found": "search exhausted or a candidate/horizon limit reached without a proof either way",
    "timeout": "the time limit was reached before an answer or a proof (the cell counts at its limit)",
    "error": "the solver failed, crashed, or its answer did not pass verification; see message "
             "(the cell counts at its limit)",
}


@dataclass
class Result:
    """Outcome of one formulation on one (library, x0, xf, options)."""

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
    plan_effort: float | None = None
    track: str = ""  # the question the method answers: "first plan" or "minimal horizon" (formulations.base)

    def __post_init__(self) -> None:
        if self.status not in STATUSES:
            raise ValueError(f"status {self.status!r} is not one of {STATUSES}")

    @property
    def solved(self) -> bool:
        return self.status == "solved"

    def to_json(self) -> dict[str, Any]:
        """The solution JSON (docs/formats.md): the plan as `segments`, then every other field."""
        out = {"system": self.system, "method": self.method, "settings": self.settings, "status": self.status,
               "x0": list(map(float, self.x0)), "xf": list(map(float, self.xf)), "k": self.k, "l": self.l,
               "lT": self.lT, "t_solve_ms": self.t_solve_ms, "t_init_ms": self.t_init_ms, "library": self.library,
               "segments": [{"polytope": int(p) if p is not None else None, "omega": list(map(float, w))}
                            for p, w in zip(self.sequence or [None] * len(self.omegas), self.omegas)]}
        extra = asdict(self)
        for key in (*out, "sequence", "omegas"):
            extra.pop(key, None)
        out.update(extra)
        return clean_json(out)

    def dumps(self) -> str:
        return json.dumps(self.to_json(), indent=2)

    @classmethod
    def from_json(cls, data: dict) -> "Result":
        """Inverse of to_json (unknown fields refused)."""
        data = dict(data)
        segments = data.pop("segments", [])
        names = {f.name for f in fields(cls)}
        unknown = set(data) - names
        if unknown:
            raise ValueError(f"unknown result fields {sorted(unknown)}")
        # a library-free plan (direct transcription) names no polytopes: its segments carry polytope null
        data["sequence"] = [int(s["polytope"]) for s in segments if s["polytope"] is not None]
        data["omegas"] = [list(map(float, s["omega"])) for s in segments]
        return cls(**data)


@dataclass(frozen=True)
class CellKey:
    """What a record answers. Two records with equal keys measured the same question."""

    system: int
    method: str
    options: dict  # resolved by the method's schema: every default filled in
    x0: tuple[float, float]
    xf: tuple[float, float]
    time_limit: float
    library_role: str = "default"
    # `query_set`: the digest of the query set this query is `position` of ("" outside any set);
    # planner "cold": the query alone on a fresh planner, "warm": the set run in order through one
    planner: str = "cold"
    query_set: str = ""
    position: int = -1

    def to_json(self) -> dict:
        out = {"system": int(self.system), "method": self.method, "options": self.options,
               "x0": [float(v) for v in self.x0], "xf": [float(v) for v in self.xf],
               "time_limit": float(self.time_limit), "library_role": self.library_role}
        if self.query_set:  # a key outside any query set has the digest it had before query sets existed
            out.update(planner=self.planner, query_set=self.query_set, position=int(self.position))
        return out

    @property
    def digest(self) -> str:
        return canonical_digest(self.to_json())

    def __hash__(self) -> int:  # options is a dict: hash the canonical form
        return hash(self.digest)

    @property
    def label(self) -> str:
        """A short human label: s8/sts lmax=9 @certified-band (options at their defaults left out)."""
        return (f"s{self.system}/{self.method}" + ("" if self.library_role == "default" else f"@{self.library_role}")
                + ("" if not self.query_set else f" {self.planner}#{self.position}"))


@dataclass(frozen=True)
class Provenance:
    """What produced a record. `identity()` decides whether a record is current; the rest only describes."""

    code_hash: str
    code_files: tuple[str, ...]
    library_sha256: str
    solver: str
    solver_version: str
    machine: str = ""
    git_sha: str = ""
    python: str = ""
    versions: dict = field(default_factory=dict)
    timestamp: str = ""

    def identity(self) -> dict:
        return {"code_hash": self.code_hash, "library_sha256": self.library_sha256, "solver": self.solver,
                "solver_version": self.solver_version}

    @property
    def digest(self) -> str:
        return canonical_digest(self.identity())

    def to_json(self) -> dict:
        d = asdict(self)
        d["code_files"] = list(self.code_files)
        return d


@dataclass
class Record:
    """One (cell, repeat): the key, the provenance, the result and how the run went."""

    key: CellKey
    repeat: int
    provenance: Provenance
    result: Result
    calibration_ms: float | None = None
    cell_wall_s: float | None = None
    warmup: int = 0
    variant: dict = field(default_factory=dict)  # the options that differ from the method's defaults

    @property
    def file_name(self) -> str:
        return record_file_name(self.key, self.provenance, self.repeat)

    def to_json(self) -> dict:
        return {"schema": RECORD_SCHEMA, "key": self.key.to_json(), "repeat": int(self.repeat),
                "provenance": self.provenance.to_json(), "calibration_ms": self.calibration_ms,
                "cell_wall_s": self.cell_wall_s, "warmup": int(self.warmup), "variant": self.variant,
                "result": self.result.to_json()}

    @classmethod
    def from_json(cls, data: dict) -> "Record":
        if not isinstance(data, dict) or data.get("schema") != RECORD_SCHEMA:
            raise ValueError(f"not a record of schema {RECORD_SCHEMA}")
        k = dict(data["key"])
        key = CellKey(int(k["system"]), str(k["method"]), dict(k["options"]), tuple(map(float, k["x0"])),
                      tuple(map(float, k["xf"])), float(k["time_limit"]), str(k["library_role"]),
                      str(k.get("planner", "cold")), str(k.get("query_set", "")), int(k.get("position", -1)))
        p = dict(data["provenance"])
        p["code_files"] = tuple(p["code_files"])
        return cls(key, int(data["repeat"]), Provenance(**p), Result.from_json(data["result"]),
                   data.get("calibration_ms"), data.get("cell_wall_s"), int(data.get("warmup", 0)),
                   dict(data.get("variant", {})))


def record_file_name(key: CellKey, provenance: Provenance, repeat: int) -> str:
    return f"{key.digest[:16]}-{provenance.digest[:12]}-r{int(repeat)}.json"


def canonical_digest(obj: Any) -> str:
    """sha256 of the object's canonical JSON (keys sorted): how keys and provenances are named."""
    return hashlib.sha256(json.dumps(clean_json(obj), sort_keys=True).encode()).hexdigest()


def clean_json(obj):
    """JSON-safe: numpy scalars to Python, tuples to lists, non-finite floats to None."""
    if isinstance(obj, dict):
        return {str(k): clean_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, np.ndarray)):
        return [clean_json(v) for v in obj]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


# ---- code identity ----------------------------------------------------------------------------
# Modules that cannot change a number: presentation, the command line, grid handling and claims, the
# regression check, this module (containers and tables) and atomic writes, the library builders (a library enters by its content hash) the query sets (a query enters a cell's key by value) and the goal sets (facts drawn from records). What a cell runs and how it is timed is in harness.py, which is part of the core.
NOT_CODE = {"report.py", "readme.py", "cli.py", "progress.py", "__main__.py", "leases.py", "runner.py", "regress.py",
            "records.py", "fsutil.py", "decompose.py", "certify.py", "coverage.py", "direct.py",
            "export.py", "iris.py", "queries.py", "reachable.py", "subsets.py", "scaling.py"}


def core_files() -> list[str]:
    """The shared core every method runs: the package's modules less presentation, plus the method base."""
    files = [p for p in sorted((CODE_ROOT / "paamp_bench").glob("*.py")) if p.name not in NOT_CODE]
    return [str(p.relative_to(CODE_ROOT)) for p in files] + ["formulations/base.py"]


def method_code_files(method_cls: type) -> tuple[str, ...]:
    """The core, the formulation modules of the method's class hierarchy (gdp's includes milp's), every
    formulation module those import (bnb imports milp's horizon helpers), transitively, and
    the modules the class declares in `code_files`."""
    own = []
    for cls in method_cls.__mro__:
        module = typing.cast(types.ModuleType, __import__(cls.__module__, fromlist=["_"]))
        path = Path(getattr(module, "__file__", "") or "")
        if path.is_file() and path.resolve().parent == (ROOT / "formulations").resolve() and path.name != "base.py":
            own.append(f"formulations/{path.name}")
    return tuple(sorted(set(core_files()) | _with_imports(own) | set(getattr(method_cls, "code_files", ()))))


def _with_imports(files: typing.Iterable[str]) -> set[str]:
    """The formulation modules and the formulation modules they import by relative import, transitively."""
    todo, seen = list(files), set()
    while todo:
        rel = todo.pop()
        path = CODE_ROOT / rel
        if rel in seen or not path.is_file():
            continue
        seen.add(rel)
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.level == 1 and node.module:
                name = f"formulations/{node.module.split('.')[0]}.py"
                if name != "formulations/base.py":  # the base is in the core
                    todo.append(name)
    return seen


def hash_files(files: typing.Iterable[str]) -> str:
    """sha256 over the named files (path and bytes, in sorted order); a missing file hashes as 'missing'."""
    h = hashlib.sha256()
    for rel in sorted(files):
        path = CODE_ROOT / rel
        h.update(rel.encode())
        h.update(path.read_bytes() if path.is_file() else b"missing")
    return h.hexdigest()[:16]


# ---- the typed table --------------------------------------------------------------------------
RESULT_IN_KEY = {"system", "method", "x0", "xf", "solver", "solver_version", "library_sha256"}
RUN_FIELDS = ("calibration_ms", "cell_wall_s", "warmup", "variant")


def _dtype(hint) -> str:
    """pandas dtype of a dataclass field's type hint: nullable ints, floats, strings, JSON objects."""
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    base = args[0] if args and isinstance(hint, types.UnionType) else hint
    origin = typing.get_origin(base) or base
    if origin is bool:
        return "boolean"
    if origin is int:
        return "Int64"
    if origin is float:
        return "float64"
    if origin is str:
        return "string"
    return "object"  # dicts, lists, tuples: kept as Python objects, exported as JSON text


def schema() -> dict[str, str]:
    """Column -> dtype of the Results table, in order: key, repeat, provenance, run facts, result."""
    cols: dict[str, str] = {"key": "string"}
    for name, hint in typing.get_type_hints(CellKey).items():
        cols[name] = _dtype(hint)
    cols["repeat"] = "Int64"
    for name, hint in typing.get_type_hints(Provenance).items():
        cols[name] = _dtype(hint)
    rec = typing.get_type_hints(Record)
    for name in RUN_FIELDS:
        cols[name] = _dtype(rec[name])
    for name, hint in typing.get_type_hints(Result).items():
        if name not in RESULT_IN_KEY:
            cols[name] = _dtype(hint)
    return cols


def flatten(record: Record) -> dict:
    """One row of the Results table."""
    key = record.key
    row = {"key": key.digest[:16], **key.to_json(), "planner": key.planner, "query_set": key.query_set,
           "position": int(key.position), "repeat": record.repeat,
           **record.provenance.to_json()}
    row.update({name: getattr(record, name) for name in RUN_FIELDS})
    res = asdict(record.result)
    row.update({k: v for k, v in res.items() if k not in RESULT_IN_KEY})
    return row


def typed_frame(rows: list[dict]):
    """A DataFrame with exactly the schema's columns and dtypes."""
    import pandas as pd

    cols = schema()
    df = pd.DataFrame(rows, columns=list(cols))
    for name, dtype in cols.items():
        if dtype == "object":
            continue
        if dtype == "float64":
            df[name] = pd.to_numeric(df[name], errors="raise").astype("float64")
        else:
            df[name] = df[name].astype(dtype)
    return df


class Results:
    """A results location as one typed table (`frame`); load, select current records, export."""

    def __init__(self, frame):
        self.frame = frame

    def __len__(self) -> int:
        return len(self.frame)

    @classmethod
    def from_records(cls, records: typing.Iterable[Record]) -> "Results":
        return cls(typed_frame([flatten(r) for r in records]))

    @classmethod
    def load(cls, location: str | Path, allow_empty: bool = False) -> "Results":
        """A folder of record files, or a file exported by `results` (.csv, .json, .parquet)."""
        location = Path(location)
        if location.is_dir():
            out = cls.from_records(read_records(location))
        elif location.is_file():
            out = cls(_read_export(location))
        else:
            raise InputError(f"{location}: no results there (run `python -m paamp_bench run-all` first)")
        if not len(out) and not allow_empty:
            raise InputError(f"{location}: holds no records")
        return out

    def current(self) -> "Results":
        """Records whose code files and library hash are those on disk now (the report's and regress' view)."""
        keep = self.current_mask()
        return Results(self.frame[keep].reset_index(drop=True))

    def current_mask(self) -> np.ndarray:
        """Row by row, whether a record is current: its code files hash as they do now (and no core module
        was added since: the runner would rerun it), its library is the one on disk, and no newer record
        of the same cell and repeat exists."""
        from .library import library_path, library_sha256

        df = self.frame
        if not len(df):
            return np.zeros(0, dtype=bool)
        core = set(core_files())
        code_now = {files: hash_files(files) if core <= set(files) else None
                    for files in {tuple(f) for f in df["code_files"]}}
        lib_now = {}
        for system, role in {(int(s), str(r)) for s, r in zip(df["system"], df["library_role"])}:
            try:
                lib_now[(system, role)] = library_sha256(library_path(system, role))
            except InputError:
                lib_now[(system, role)] = None
        keep = np.array([code_now[tuple(f)] == c and lib_now[(int(s), str(r))] == sha
                         for f, c, s, r, sha in zip(df["code_files"], df["code_hash"], df["system"],
                                                    df["library_role"], df["library_sha256"])], dtype=bool)
        # the solver's version is part of a record's identity (the runner re-measures a cell when it
        # changes) but not checked here, so that a report reads records of solvers it has not installed:
        # of the records left for one (cell, repeat), only the newest counts, never two as two repeats
        kept = df[keep].reset_index().sort_values("timestamp", kind="stable")
        newest = set(kept.drop_duplicates(["key", "repeat"], keep="last")["index"])
        return np.array([i in newest for i in df.index], dtype=bool)

    def export(self, path: str | Path | None, fmt: str) -> str | None:
        """Write CSV, JSON (records) or Parquet; object columns as JSON text. Returns the text if path is None."""
        df = self.frame.copy()
        for name, dtype in schema().items():
            if dtype == "object":
                df[name] = [json.dumps(clean_json(v), sort_keys=True) for v in df[name]]
        if fmt == "csv":
            text = df.to_csv(index=False)
        elif fmt == "json":
            text = df.to_json(orient="records", indent=1)
        elif fmt == "parquet":
            if path is None:
                raise InputError("--format parquet needs --out FILE")
            try:
                import pyarrow  # noqa: F401
            except ImportError:
                raise InputError("--format parquet needs pyarrow: pip install 'paamp-bench[parquet]'") from None
            atomic_write(path, lambda f: df.to_parquet(f, index=False))
            return None
        else:
            raise InputError(f"unknown format {fmt!r}: choose csv, json or parquet")
        if path is None:
            return text
        atomic_write(path, text)
        return None


def read_records(folder: Path) -> list[Record]:
    """Every record file in a folder; a file that is not a record is an InputError naming it."""
    return [record for _, record in record_files(folder)]


def record_files(folder: Path) -> list[tuple[Path, Record]]:
    """Every record file in a folder with its record, in file-name order."""
    out = []
    for path in sorted(folder.glob("*.json")):
        try:
            out.append((path, Record.from_json(json.loads(path.read_text()))))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError, ValueError, KeyError, TypeError) as exc:
            raise InputError(f"{path}: not a result record ({type(exc).__name__}: {exc})") from None
    return out


def superseded_files(folder: Path, replaced_only: bool = False) -> tuple[list[Path], int]:
    """The record files of a folder that are not current (`Results.current_mask`), and how many are.

    replaced_only: only those whose cell and repeat have a current record; a stale record of a cell not
    re-measured yet stays, since `run-all --plan` estimates the pending work from its wall time.
    """
    pairs = record_files(folder)
    mask = Results.from_records([r for _, r in pairs]).current_mask() if pairs else np.zeros(0, dtype=bool)
    stale = [(path, r) for (path, r), keep in zip(pairs, mask) if not keep]
    if replaced_only:
        fresh = {(r.key.digest, r.repeat) for (_, r), keep in zip(pairs, mask) if keep}
        stale = [(path, r) for path, r in stale if (r.key.digest, r.repeat) in fresh]
    return [path for path, _ in stale], int(mask.sum())


def _read_export(path: Path):
    import pandas as pd

    cols = schema()
    try:
        if path.suffix == ".parquet":
            df = pd.read_parquet(path)
        elif path.suffix == ".json":
            df = pd.read_json(path, orient="records", dtype=False)
        else:
            df = pd.read_csv(path, dtype=str, keep_default_na=False)
    except Exception as exc:  # noqa: BLE001 - any reader failure is a bad file
        raise InputError(f"{path}: unreadable results file ({type(exc).__name__}: {exc})") from None
    missing = [c for c in cols if c not in df.columns]
    if missing:
        raise InputError(f"{path}: not a results export (missing columns {missing[:5]}"
                         f"{' ...' if len(missing) > 5 else ''})")
    required = ["key", "system", "method", "repeat", "status", "time_limit", "code_hash", "library_sha256"]
    blank = df[required].isna() | (df[required].astype(str) == "")
    if blank.any(axis=None):
        line = int(np.flatnonzero(blank.any(axis=1).to_numpy())[0]) + 2
        raise InputError(f"{path}: row {line} is incomplete (truncated or damaged export)")
    rows = df.to_dict("records")
    try:
        for row in rows:
            for name, dtype in cols.items():
                v = row[name]
                if isinstance(v, str) and (dtype == "object"):
                    row[name] = json.loads(v)
                elif isinstance(v, str) and dtype != "string" and v == "":
                    row[name] = None
                elif dtype == "boolean" and isinstance(v, str):
                    row[name] = {"True": True, "False": False}[v]
        return typed_frame(rows)
    except (ValueError, KeyError, TypeError) as exc:
        raise InputError(f"{path}: a row does not fit the results schema ({type(exc).__name__}: {exc})") from None


# ---- per key: what the tables and regress compare ----------------------------------------------
def summarise(frame):
    """One row per key: the key's columns, status/k/l (joined if repeats differ), stable, repeats,
    and the median and quartiles of the effective time t_eff (t_solve if solved, else the time limit)."""
    import pandas as pd

    if not len(frame):
        return pd.DataFrame()
    df = frame.copy()
    df["t_eff_ms"] = np.where(df["status"] == "solved", df["t_solve_ms"].astype(float),
                              df["time_limit"].astype(float) * 1e3)
    g = df.groupby("key", sort=False)

    def joined(col):
        return g[col].agg(lambda s: "/".join(sorted({"" if pd.isna(v) else str(v) for v in s})))

    out = g.first()
    out["status"] = joined("status")
    out["k_all"] = joined("k")
    out["l_all"] = joined("l")
    out["stable"] = ~(out["status"].str.contains("/") | out["k_all"].str.contains("/")
                      | out["l_all"].str.contains("/"))
    out["repeats"] = g.size()
    out["t_eff_ms"] = g["t_eff_ms"].median()
    out["t_q1_ms"] = g["t_eff_ms"].quantile(0.25)
    out["t_q3_ms"] = g["t_eff_ms"].quantile(0.75)
    for col in ("t_solve_ms", "t_init_ms", "t_build_ms", "t_lp_ms", "calibration_ms"):
        out[col] = g[col].median()
    out["t_norm"] = out["t_eff_ms"] / out["calibration_ms"]
    out["machines"] = g["machine"].agg(lambda s: "; ".join(sorted(set(map(str, s)))))
    return out.reset_index()
