"""The timing harness: what a cell runs and how it is timed (part of every record's code identity).

- `run_cell`: loads the cell's library into a fresh `Planner`, makes `warmup` untimed
  solves of another query (x0 to x0, holding the start: no timed solve is warmed up on the
  query it times) and forgets them, then one `Formulation.run` (solve + independent
  verification) per query, timed inside the method by a monotonic clock around what the
  paper times. A query-set cell runs the whole set in one process: warm through that one
  planner, cold with a fresh planner per query.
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
from .systems import X0_DEFAULT, XF_DEFAULT, get_system


@dataclass(frozen=True)
class Cell:
    """One unit of work in one process: a key (one query), or the keys of a query set (`queries`, in
    order): planner "warm" runs them through one planner, "cold" gives each a fresh one."""

    key: CellKey
    repeat: int
    warmup: int = 0
    queries: tuple[CellKey, ...] = ()

    @property
    def keys(self) -> tuple[CellKey, ...]:
        return self.queries or (self.key,)

    @property
    def label(self) -> str:
        opts = ",".join(f"{k}={json.dumps(v)}" for k, v in variant(self.key).items())
        what = f"{self.key.label}{f' [{opts}]' if opts else ''} r{self.repeat}"
        return what if not self.queries else f"{what} ({len(self.queries)} queries)"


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
def run_cell(cell: Cell, emit=None) -> tuple[list[dict], float]:
    """Run one cell in this process: (each query's result JSON, wall seconds). The child side;
    `emit(i, result_json)` is called as each query's answer is ready (the child streams them, so a
    crash or a kill later in a query set loses none of the answers already given).

    Every query is answered by a planner that starts cold: compiled, warmed up untimed on another
    query (x0 to x0) and made to forget what that taught it. A warm cell's queries then go in order
    through that one planner, which keeps what it learns (`Planner`); a cold cell gives each query a
    planner of its own (a cold query-set cell is only a batch: one process, one library load).
    """
    from .library import library_path, load_library

    t0 = time.perf_counter()
    key = cell.key
    lib = load_library(library_path(key.system, key.library_role), key.system)
    warm = key.planner == "warm"
    planner = None
    results = []
    for k in cell.keys:
        if planner is None or not warm:
            planner = _cold_planner(lib, k, cell.warmup)
        results.append(planner.plan(k.x0, k.xf, time_limit=k.time_limit, remember=warm).to_json())
        if emit is not None:
            emit(len(results) - 1, results[-1])
    return results, time.perf_counter() - t0


def _cold_planner(lib, key: CellKey, warmup: int):
    """A fresh planner for `key`'s method, after `warmup` untimed solves of another query (hold x0):
    they load caches and code paths as a running planner has them (capped at 1 s: a cold start costs
    well under a millisecond and cannot matter to slower solves); what they taught it is forgotten."""
    from .planner import Planner

    planner = Planner(lib, key.method, key.options)
    for _ in range(warmup):
        planner.plan(key.x0, key.x0, time_limit=min(key.time_limit, 1.0), remember=False)
    planner.forget()
    return planner


def failure_result(key: CellKey, status: str, message: str) -> Result:
    """The result of a cell that produced none (killed, crashed, bad input): at its time limit in every table,
    in its method's track."""
    from formulations import REGISTRY

    track = REGISTRY[key.method].track if key.method in REGISTRY else ""
    return Result(system=get_system(key.system).to_json(), method=key.method,
                  settings=dict(key.options, time_limit=key.time_limit), status=status, x0=list(key.x0),
                  xf=list(key.xf), message=message, track=track)


def _die_with_parent() -> None:
    """Linux: the child gets SIGKILL when its runner dies (a killed run-all leaves no orphans behind)."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _child(cell: Cell, conn) -> None:
    _die_with_parent()
    try:
        _, wall = run_cell(cell, emit=lambda i, result: conn.send(("result", i, result)))
        conn.send(("done", wall))
    except InputError as exc:
        conn.send(("error", f"bad input: {exc}"))
    except BaseException as exc:  # noqa: BLE001 - the parent turns it into an error record
        conn.send(("error", f"{type(exc).__name__}: {exc} | {traceback.format_exc(limit=3).splitlines()[-1]}"))
    finally:
        conn.close()


def hard_limit(cell: Cell) -> float:
    """The wall-clock limit of a cell's child: 1.5 x the time limits of its queries + 30 s."""
    return sum(k.time_limit for k in cell.keys) * 1.5 + 30.0


class CellProcess:
    """One cell in a forked child with a hard wall-clock limit; the child streams each query's result."""

    def __init__(self, cell: Cell):
        ctx = mp.get_context("fork")
        self.cell = cell
        self.results: dict[int, Result] = {}
        self.recv, send = ctx.Pipe(duplex=False)
        self.proc = ctx.Process(target=_child, args=(cell, send), daemon=True)
        self.start = time.perf_counter()
        self.proc.start()
        send.close()

    def _rest(self, status: str, message: str) -> list[Result]:
        """The results received, and for every query without one a failure: the query that was running
        gets `message`, the ones after it were never started."""
        keys, out = self.cell.keys, []
        first = len(self.results)
        for i, k in enumerate(keys):
            if i in self.results:
                out.append(self.results[i])
            elif i == first:
                out.append(failure_result(k, status, message))
            else:
                out.append(failure_result(k, "error", f"not run: the cell's process ended at query {first} "
                                                      f"({status})"))
        return out

    def poll(self) -> tuple[list[Result], float | None] | None:
        """(one result per key of the cell, wall seconds) once the child is done or killed at its hard
        limit; None while it runs. A query-set cell that fails keeps the answers it gave before."""
        while self.recv.poll():
            try:
                kind, *payload = self.recv.recv()
            except (EOFError, OSError):
                break  # the child closed the pipe: its exit is handled below
            if kind == "result":
                self.results[payload[0]] = Result.from_json(payload[1])
            elif kind == "done":
                self.proc.join(5)
                return self._rest("error", "no result"), payload[0]
            else:
                self.proc.join(5)
                return self._rest("error", payload[0]), None
        if not self.proc.is_alive():
            self.proc.join()
            return self._rest("error", f"solver process died (exit code {self.proc.exitcode}) without a result"), None
        limit = hard_limit(self.cell)
        if time.perf_counter() - self.start > limit:
            self.proc.kill()
            self.proc.join()
            k = self.cell.keys[min(len(self.results), len(self.cell.keys) - 1)]
            return self._rest("timeout", f"killed at the cell's hard limit of {limit:.0f} s (the solver ignored "
                                         f"its own {k.time_limit:g} s limit)"), None
        return None
