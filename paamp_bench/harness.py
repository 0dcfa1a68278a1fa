"""The timing harness: what a cell runs and how it is timed (part of every record's code identity).

- `run_cell`: loads the cell's library, makes `warmup` untimed solves of another query
  (x0 to x0, holding the start: no timed solve is warmed up on the query it times), then
  one `Formulation.run` (solve + independent verification), timed inside the method by a
  monotonic clock around what the paper times.
- `CellProcess`: the cell in a forked child with a hard wall-clock limit (time limit x 1.5
  + 30 s); a hang or a crash becomes a result with status timeout or error.
- `calibration_ms`: the yardstick LP that regressions divide by.
"""

from __future__ import annotations

import ctypes
import json
import multiprocessing as mp
import signal
import time
import traceback
from dataclasses import dataclass

import numpy as np

from .errors import InputError
from .records import CellKey, Result
from .systems import SYSTEMS, X0_DEFAULT, XF_DEFAULT


@dataclass(frozen=True)
class Cell:
    key: CellKey
    repeat: int
    warmup: int = 0

    @property
    def label(self) -> str:
        opts = ",".join(f"{k}={json.dumps(v)}" for k, v in variant(self.key).items())
        return f"{self.key.label}{f' [{opts}]' if opts else ''} r{self.repeat}"


def variant(key: CellKey) -> dict:
    """The options of a key that differ from its method's defaults: how tables name a configuration."""
    from formulations import REGISTRY

    defaults = REGISTRY[key.method].resolve_options({})
    return {k: v for k, v in key.options.items() if defaults.get(k) != v}


# ---- the calibration LP ----------------------------------------------------------------------------
def calibration_ms(repeats: int = 41) -> float:
    """Median time of one fixed sequence LP (system 8's library, fixed 4-segment walks): the yardstick.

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
    for _ in range(repeats):
        t = time.perf_counter()
        for s in seqs:
            M = fb.sequence_lp(s, X0_DEFAULT, XF_DEFAULT)
            pass_arrays(h, M.c, M.A, M.row_lo, M.row_hi, M.col_lo, M.col_hi)
            h.run()
        times.append((time.perf_counter() - t) * 1e3 / len(seqs))
    return float(np.median(times))


# ---- one cell -------------------------------------------------------------------------------------
def run_cell(cell: Cell) -> tuple[dict, float]:
    """Run one cell in this process: (the result's JSON, wall seconds). The child side."""
    from formulations import Problem, get_method

    from .library import library_path, load_library

    t0 = time.perf_counter()
    key = cell.key
    lib = load_library(library_path(key.system, key.library_role), key.system)
    method = get_method(key.method)
    if cell.warmup:
        # untimed, on another query (hold x0): loads caches and code paths as a running planner has them;
        # capped at 1 s because a cold start costs well under a millisecond and cannot matter to slower solves
        warm = Problem(lib, key.x0, key.x0, time_limit=min(key.time_limit, 1.0), options=key.options)
        for _ in range(cell.warmup):
            method.solve(warm)
    problem = Problem(lib, key.x0, key.xf, time_limit=key.time_limit, options=key.options)
    result = method.run(problem)
    return result.to_json(), time.perf_counter() - t0


def failure_result(key: CellKey, status: str, message: str) -> Result:
    """The result of a cell that produced none (killed, crashed, bad input): at its time limit in every table."""
    return Result(system=SYSTEMS[key.system].to_json(), method=key.method,
                  settings=dict(key.options, time_limit=key.time_limit), status=status, x0=list(key.x0),
                  xf=list(key.xf), message=message)


def _die_with_parent() -> None:
    """Linux: the child gets SIGKILL when its runner dies (a killed run-all leaves no orphans behind)."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _child(cell: Cell, conn) -> None:
    _die_with_parent()
    try:
        conn.send(("ok", run_cell(cell)))
    except InputError as exc:
        conn.send(("error", f"bad input: {exc}"))
    except BaseException as exc:  # noqa: BLE001 - the parent turns it into an error record
        conn.send(("error", f"{type(exc).__name__}: {exc} | {traceback.format_exc(limit=3).splitlines()[-1]}"))
    finally:
        conn.close()


def hard_limit(key: CellKey) -> float:
    return key.time_limit * 1.5 + 30.0


class CellProcess:
    """One cell in a forked child with a hard wall-clock limit."""

    def __init__(self, cell: Cell):
        ctx = mp.get_context("fork")
        self.cell = cell
        self.recv, send = ctx.Pipe(duplex=False)
        self.proc = ctx.Process(target=_child, args=(cell, send), daemon=True)
        self.start = time.perf_counter()
        self.proc.start()
        send.close()

    def poll(self) -> tuple[Result, float | None] | None:
        """(result, wall seconds) once the child is done or killed at its hard limit; None while it runs."""
        key = self.cell.key
        if self.recv.poll():
            try:
                kind, payload = self.recv.recv()
            except (EOFError, OSError):
                kind, payload = "crash", None
            self.proc.join(5)
            if kind == "ok":
                return Result.from_json(payload[0]), payload[1]
            if kind == "error":
                return failure_result(key, "error", payload), None
        if not self.proc.is_alive():
            self.proc.join()
            return failure_result(key, "error", f"solver process died (exit code {self.proc.exitcode}) "
                                                "without a result"), None
        if time.perf_counter() - self.start > hard_limit(key):
            self.proc.kill()
            self.proc.join()
            return failure_result(key, "timeout", f"killed at the hard limit of {hard_limit(key):.0f} s (the solver "
                                                  f"ignored its own {key.time_limit:g} s limit)"), None
        return None
