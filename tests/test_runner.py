"""run-all: cells isolated in children, one record per (cell, repeat), re-run exactly when key or provenance changes."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

import paamp_bench.library as library_module
import paamp_bench.records as records_module
from formulations import REGISTRY
from formulations.base import Formulation
from paamp_bench.cli import main
from paamp_bench.records import Record, Results, read_records
from paamp_bench.regress import compare
from paamp_bench.runner import expand, grid_status, load_grid, run_grid

TINY = {"repeats": {"*": 2}, "time_limit": {"*": 30},
        "cells": [{"method": "sts", "systems": [3, 8], "options": {"lmax": 9}},
                  {"method": "bnb", "systems": [3], "options": {}}]}


def records_in(folder):
    return sorted(p.name for p in folder.glob("*.json"))


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    path = tmp_path_factory.mktemp("tiny") / "records"
    run_grid(expand(TINY), path, workers=1, progress=False)
    return path


def test_records_are_complete_typed_and_verified(tiny_run):
    recs = read_records(tiny_run)
    assert len(recs) == 6
    assert {(r.key, r.repeat) for r in recs} == {(c.key, c.repeat) for c in expand(TINY)}
    for r in recs:
        assert r.result.status == "solved" and r.result.verification["ok"]
        assert r.provenance.code_hash and r.provenance.machine and r.provenance.versions["highspy"]
        assert r.calibration_ms > 0 and r.key.time_limit == 30.0
        assert r.key.options == REGISTRY[r.key.method].resolve_options({"lmax": 9} if r.key.method == "sts" else {})
    df = Results.load(tiny_run).frame
    assert str(df["t_solve_ms"].dtype) == "float64" and str(df["l"].dtype) == "Int64"
    assert str(df["repeat"].dtype) == "Int64" and df["options"].map(type).eq(dict).all()


def test_record_json_round_trip(tiny_run):
    for path in tiny_run.glob("*.json"):
        data = json.loads(path.read_text())
        assert Record.from_json(data).to_json() == data


def test_resume_skips_finished_cells(tiny_run):
    before = {n: (tiny_run / n).read_bytes() for n in records_in(tiny_run)}
    counts = run_grid(expand(TINY), tiny_run, workers=1, progress=False)
    assert counts["ran"] == 0 and counts["skipped"] == 6
    assert {n: (tiny_run / n).read_bytes() for n in records_in(tiny_run)} == before


def test_k_l_deterministic_across_repeats(tiny_run):
    cells = records_module.summarise(Results.load(tiny_run).frame)
    assert cells["stable"].all() and (cells["repeats"] == 2).all()


def test_time_limit_is_part_of_the_key(tiny_run, tmp_path):
    work = tmp_path / "records"
    shutil.copytree(tiny_run, work)
    counts = run_grid(expand(TINY, time_limit=29.0), work, workers=1, progress=False)
    assert counts["ran"] == 6 and counts["skipped"] == 0
    assert len(records_in(work)) == 12


def test_a_replaced_library_reruns_its_cells_only(tiny_run, tmp_path, monkeypatch):
    libs = tmp_path / "libraries"
    shutil.copytree(library_module.LIBRARY_DIR, libs)
    monkeypatch.setattr(library_module, "LIBRARY_DIR", libs)
    work = tmp_path / "records"
    shutil.copytree(tiny_run, work)
    assert run_grid(expand(TINY), work, workers=1, progress=False)["ran"] == 0
    shutil.copy(libs / "system-3-certified-band.npz", libs / "system-3.npz")  # same path, other content
    counts = run_grid(expand(TINY), work, workers=1, progress=False)
    assert counts["ran"] == 4  # sts and bnb on system 3, two repeats each; system 8 reused
    shas = {}
    for r in read_records(work):
        shas.setdefault(r.key.system, set()).add(r.provenance.library_sha256)
    assert len(shas[3]) == 2 and len(shas[8]) == 1


def test_grid_status_says_what_the_next_run_would_do(tiny_run, tmp_path, monkeypatch):
    """`run-all --plan`: current cells are skipped, a replaced library makes its cells pending (with the
    old records' walls as the estimate), a changed key makes a cell new; and run_grid agrees."""
    libs = tmp_path / "libraries"
    shutil.copytree(library_module.LIBRARY_DIR, libs)
    monkeypatch.setattr(library_module, "LIBRARY_DIR", libs)
    work = tmp_path / "records"
    shutil.copytree(tiny_run, work)
    cells = expand(TINY) + expand({**TINY, "cells": TINY["cells"][1:]}, time_limit=29.0)
    bnb_walls = sum(r.cell_wall_s for r in read_records(work) if r.key.method == "bnb")  # its 2 records
    st = grid_status(cells, work).set_index("method")
    assert st.loc["sts", ["cells", "current", "pending", "new"]].tolist() == [4, 4, 0, 0]
    assert st.loc["bnb", ["cells", "current", "pending", "new"]].tolist() == [4, 2, 0, 2]
    assert bnb_walls > 0 and st.loc["bnb", "current worker-min"] == pytest.approx(bnb_walls / 60)
    shutil.copy(libs / "system-3-certified-band.npz", libs / "system-3.npz")  # same path, other content
    st = grid_status(cells, work).set_index("method")
    assert st.loc["sts", ["current", "pending", "new"]].tolist() == [2, 2, 0]  # system 8 stays current
    assert st.loc["bnb", ["current", "pending", "new"]].tolist() == [0, 2, 2]
    assert st.loc["bnb", "pending worker-min (est.)"] == pytest.approx(bnb_walls / 60)
    counts = run_grid(cells[:6], work, workers=1, progress=False)
    assert counts["ran"] == 4 and counts["skipped"] == 2
    assert grid_status(cells[:6], work)[["current", "pending", "new"]].sum().tolist() == [6, 0, 0]


def test_run_all_plan_runs_nothing(tiny_run, tmp_path, capsys):
    grid = tmp_path / "tiny.json"
    grid.write_text(json.dumps({**TINY, "cells": TINY["cells"] + [{"method": "sts", "systems": [4]}]}))
    before = records_in(tiny_run)
    assert main(["run-all", "--grid", str(grid), "--results", str(tiny_run), "--plan"]) == 0
    out = capsys.readouterr().out
    assert "8 cells: 6 current" in out and "2 never measured" in out
    assert records_in(tiny_run) == before


def _code_copy(tmp_path, monkeypatch) -> Path:
    """A copy of the package's code that the records hash instead of the real one (to edit it)."""
    code = tmp_path / "code"
    for pkg in ("paamp_bench", "formulations"):
        shutil.copytree(records_module.CODE_ROOT / pkg, code / pkg)
    monkeypatch.setattr(records_module, "CODE_ROOT", code)
    return code


def test_editing_one_formulation_reruns_its_cells_only(tiny_run, tmp_path, monkeypatch):
    code = _code_copy(tmp_path, monkeypatch)
    work = tmp_path / "records"
    shutil.copytree(tiny_run, work)
    assert run_grid(expand(TINY), work, workers=1, progress=False)["ran"] == 0
    with open(code / "formulations" / "bnb.py", "a") as f:
        f.write("\n# an edit that changes no number\n")
    counts = run_grid(expand(TINY), work, workers=1, progress=False)
    assert counts["ran"] == 2 and counts["skipped"] == 4  # bnb's two repeats only
    with open(code / "formulations" / "milp.py", "a") as f:  # bnb imports its horizon helpers, outside its classes
        f.write("\n# an edit to a module bnb imports\n")
    counts = run_grid(expand(TINY), work, workers=1, progress=False)
    assert counts["ran"] == 2 and counts["skipped"] == 4  # bnb's cells only
    with open(code / "paamp_bench" / "report.py", "a") as f:
        f.write("\n# presentation: changes no record\n")
    assert run_grid(expand(TINY), work, workers=1, progress=False)["ran"] == 0
    # regress matches on the key alone: the rerun after the edit passes against the original
    assert main(["regress", "--baseline", str(tiny_run), "--candidate", str(work)]) == 0
    assert len(Results.load(work).current()) == 6
    (code / "paamp_bench" / "newcore.py").write_text("X = 1\n")  # a new core module: every cell is stale
    assert len(Results.load(work).current()) == 0
    assert run_grid(expand(TINY), work, workers=1, progress=False)["ran"] == 6


def test_a_cell_remeasured_under_another_solver_version_counts_once(tiny_run, tmp_path):
    """The runner re-measures a cell when its solver's version changes; the report's view then holds
    the newer record only, not both as two repeats."""
    work = tmp_path / "records"
    shutil.copytree(tiny_run, work)
    before = Results.load(work).current().frame
    first = sorted(work.glob("*.json"))[0]
    data = json.loads(first.read_text())
    data["provenance"]["solver_version"] = "9.9.9"  # the same cell and repeat under another version
    data["provenance"]["timestamp"] = "2999-01-01T00:00:00+00:00"
    data["result"]["t_solve_ms"] = 123456.0
    (work / "remeasured.json").write_text(json.dumps(data))
    after = Results.load(work).current().frame
    assert len(after) == len(before)
    rec = Record.from_json(data)
    again = after[(after.key == rec.key.digest[:16]) & (after.repeat == rec.repeat)]
    assert len(again) == 1 and again.solver_version.iloc[0] == "9.9.9" and again.t_solve_ms.iloc[0] == 123456.0
    assert not after.duplicated(["key", "repeat"]).any()


def test_prune_removes_exactly_the_superseded_records(tiny_run, tmp_path, monkeypatch):
    """`results --prune` deletes the records the report no longer reads (an older code version's, and
    one replaced by a newer record of the same cell and repeat) and keeps every current one."""
    code = _code_copy(tmp_path, monkeypatch)
    work = tmp_path / "records"
    shutil.copytree(tiny_run, work)
    with open(code / "formulations" / "bnb.py", "a") as f:
        f.write("\n# an edit: bnb's two records go stale and are re-measured\n")
    assert run_grid(expand(TINY), work, workers=1, progress=False)["ran"] == 2
    replaced = next(p for p in sorted(work.glob("*.json")) if json.loads(p.read_text())["key"]["method"] == "sts")
    newer = json.loads(replaced.read_text())  # a current record (sts's code is unchanged)
    newer["provenance"]["timestamp"] = "2999-01-01T00:00:00+00:00"
    (work / "newer.json").write_text(json.dumps(newer))  # replaces that cell's and repeat's record
    before = Results.load(work).current().frame
    assert len(list(work.glob("*.json"))) == 9 and len(before) == 6
    assert main(["results", "--prune", "--results", str(work)]) == 0
    left = sorted(p.name for p in work.glob("*.json"))
    assert len(left) == 6 and "newer.json" in left and replaced.name not in left
    after = Results.load(work)
    assert len(after.current()) == len(after) == 6
    assert sorted(after.frame.key + after.frame.repeat.astype(str)) == sorted(before.key + before.repeat.astype(str))
    assert main(["results", "--prune", "--results", str(work / "newer.json")]) == 2  # a folder only


def test_prune_replaced_only_keeps_the_stale_records_of_cells_not_re_measured(tiny_run, tmp_path, monkeypatch):
    """`results --prune --replaced-only` deletes a record only when a current one of the same cell and repeat
    replaces it: after an edit to bnb.py its two stale records stay (nothing replaces them yet, and
    `run-all --plan` estimates from them) while an sts record with a newer twin goes; once bnb is re-measured
    the two old ones go too (bnb's one cell has two repeats)."""
    code = _code_copy(tmp_path, monkeypatch)
    work = tmp_path / "records"
    shutil.copytree(tiny_run, work)
    with open(code / "formulations" / "bnb.py", "a") as f:
        f.write("\n# an edit: bnb's two records go stale\n")
    replaced = next(p for p in sorted(work.glob("*.json")) if json.loads(p.read_text())["key"]["method"] == "sts")
    newer = json.loads(replaced.read_text())
    newer["provenance"]["timestamp"] = "2999-01-01T00:00:00+00:00"
    (work / "newer.json").write_text(json.dumps(newer))
    bnb_files = sorted(p.name for p in work.glob("*.json") if json.loads(p.read_text())["key"]["method"] == "bnb")
    assert len(bnb_files) == 2 and len(list(work.glob("*.json"))) == 7  # bnb's one cell, two repeats
    assert main(["results", "--prune", "--replaced-only", "--results", str(work)]) == 0
    left = sorted(p.name for p in work.glob("*.json"))
    assert len(left) == 6 and replaced.name not in left and set(bnb_files) <= set(left)
    assert run_grid(expand(TINY), work, workers=1, progress=False)["ran"] >= 2  # bnb's (and the renamed sts)
    assert main(["results", "--prune", "--replaced-only", "--results", str(work)]) == 0
    left = sorted(p.name for p in work.glob("*.json"))
    assert len(left) == 6 and not set(bnb_files) & set(left)
    assert len(Results.load(work).current()) == 6


def test_regress_detects_doctored_baselines(tiny_run, tmp_path):
    base = Results.load(tiny_run).frame
    assert compare(base, base, 3.0).empty
    s8 = (base.system == 8) & (base.method == "sts")
    slow_candidate = base.copy()
    slow_candidate.loc[s8, "t_solve_ms"] = base.loc[s8, "t_solve_ms"] * 20 + 5
    bad = compare(base, slow_candidate, 3.0)
    assert len(bad) == 1 and "t_solve" in bad.iloc[0]["what"] and bad.iloc[0]["cell"].startswith("s8/sts")
    changed = base.copy()
    s3 = (changed.system == 3) & (changed.method == "sts")
    changed.loc[s3, "k"] = changed.loc[s3, "k"] + 1
    assert list(compare(changed, base, 3.0)["what"]) == ["k changed"]
    # a uniformly slower machine (calibration LP slower by the same factor) is not a regression
    machine = base.copy()
    machine["t_solve_ms"] *= 5
    machine["calibration_ms"] *= 5
    assert compare(base, machine, 3.0).empty
    # the CLI: exit 1 with a table against a doctored baseline file (20x faster, k changed)
    doctored = Results(changed.assign(t_solve_ms=lambda d: d.t_solve_ms / 20))
    doctored.export(tmp_path / "doctored.csv", "csv")
    assert main(["regress", "--baseline", str(tmp_path / "doctored.csv"), "--candidate", str(tiny_run)]) == 1
    # an honest export of the same records passes
    Results.load(tiny_run).export(tmp_path / "honest.csv", "csv")
    assert main(["regress", "--baseline", str(tmp_path / "honest.csv"), "--candidate", str(tiny_run)]) == 0


def test_export_round_trips_every_format(tiny_run, tmp_path):
    frame = Results.load(tiny_run).frame
    for fmt in ("csv", "json", "parquet"):
        if fmt == "parquet":
            pytest.importorskip("pyarrow")
        out = tmp_path / f"all.{fmt}"
        assert main(["results", "--results", str(tiny_run), "--format", fmt, "--out", str(out)]) == 0
        back = Results.load(out).frame
        assert list(back.columns) == list(frame.columns)
        assert back.dtypes.astype(str).tolist() == frame.dtypes.astype(str).tolist()
        assert back.sort_values(["key", "repeat"]).reset_index(drop=True)[["key", "repeat", "status", "k", "l"]] \
            .equals(frame.sort_values(["key", "repeat"]).reset_index(drop=True)[["key", "repeat", "status", "k", "l"]])
        assert back["options"].tolist() == frame["options"].tolist()


def _cli(*args, timeout=600):
    return subprocess.run([sys.executable, "-m", "paamp_bench", *args], capture_output=True, text=True,
                          timeout=timeout)


def test_two_concurrent_quick_runs_share_the_work(tmp_path):
    """Two run-all --quick started together on one location: every (cell, repeat) once, none lost."""
    work = tmp_path / "records"
    cmd = [sys.executable, "-m", "paamp_bench", "run-all", "--quick", "--results", str(work), "--no-report",
           "--workers", "1"]
    procs = [subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    outs = [p.communicate(timeout=600) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    cells = expand(load_grid("quick"))
    keys = {(k, c.repeat) for c in cells for k in c.keys}  # a query-set cell records each of its queries
    recs = read_records(work)
    assert len(recs) == len(keys) == len({(r.key, r.repeat) for r in recs})
    assert keys == {(r.key, r.repeat) for r in recs}
    ran = [int(o.split("run-all: ")[1].split(" cells run")[0]) for o, _ in outs]
    assert sum(ran) == len(cells) and min(ran) > 0  # each did part of the work, nothing twice
    assert not list((work / "leases").glob("*.lease"))


def test_sigkill_midway_loses_nothing_and_the_next_run_takes_over(tmp_path):
    grid = {"repeats": {"*": 12}, "time_limit": {"*": 30},
            "cells": [{"method": "sts", "systems": [3], "options": {"lmax": 9}}]}
    cfg = tmp_path / "grid.json"
    cfg.write_text(json.dumps(grid))
    work = tmp_path / "records"
    cmd = [sys.executable, "-m", "paamp_bench", "run-all", "--grid", str(cfg), "--results", str(work),
           "--no-report", "--workers", "1"]
    proc = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and len(records_in(work) if work.is_dir() else []) < 3:
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    first = {n: (work / n).read_bytes() for n in records_in(work)}
    assert 3 <= len(first) < 12
    # whatever the kill left, make sure an unexpired claim of the dead runner stands on an unfinished cell
    import socket

    from paamp_bench.records import record_file_name
    from paamp_bench.runner import ProvenanceOf

    prov = ProvenanceOf()
    names = [record_file_name(c.key, prov(c.key), c.repeat) for c in expand(load_grid(str(cfg)))]
    todo = [n for n in names if n not in first]
    (work / "leases").mkdir(exist_ok=True)
    (work / "leases" / f"{todo[0]}.lease").write_text(json.dumps(
        {"host": socket.gethostname(), "pid": proc.pid, "token": "dead", "expires": time.time() + 3600}))
    done = _cli("run-all", "--grid", str(cfg), "--results", str(work), "--no-report", "--workers", "1")
    assert done.returncode == 0, done.stderr
    final = read_records(work)
    assert len(final) == len({(r.key, r.repeat) for r in final}) == 12
    assert all((work / n).read_bytes() == b for n, b in first.items())  # finished records untouched
    assert not list((work / "leases").glob("*.lease"))  # the dead runner's claims were taken over


# ---- faults: a method that raises, hangs or kills its process -----------------------------------
class _Raises(Formulation):
    name = "test-raises"

    def solve(self, problem):
        raise RuntimeError("backend exploded")


class _Hangs(Formulation):
    name = "test-hangs"

    def solve(self, problem):
        time.sleep(3600)


class _Crashes(Formulation):
    name = "test-crashes"

    def solve(self, problem):
        os._exit(7)


class _CrashesOnSecond(Formulation):
    """Answers (not solved) until its second query of a process, then kills the process."""
    name = "test-crashes-second"
    calls = 0

    def solve(self, problem):
        type(self).calls += 1
        if type(self).calls == 2:
            os._exit(9)
        return self.base_result(problem, "not_found", {}, message="answered")


FAULTY = (_Raises, _Hangs, _Crashes, _CrashesOnSecond)


@pytest.fixture
def faulty_methods():
    for cls in FAULTY:
        REGISTRY[cls.name] = cls
    yield
    for cls in FAULTY:
        REGISTRY.pop(cls.name, None)


def test_a_query_set_cell_that_dies_keeps_the_answers_it_gave(tmp_path, faulty_methods):
    """The child streams each query's result: when it dies at the second query, the first keeps its
    answer, the second is the crash, and the third says it was never run."""
    grid = {"time_limit": {"*": 5}, "cells": [
        {"method": "test-crashes-second", "systems": [3], "queries": {"first": 3}, "planner": "warm"}]}
    work = tmp_path / "records"
    run_grid(expand(grid), work, workers=1, progress=False)
    recs = sorted(read_records(work), key=lambda r: r.key.position)
    assert [r.result.status for r in recs] == ["not_found", "error", "error"]
    assert recs[0].result.message == "answered" and "exit code 9" in recs[1].result.message
    assert "not run" in recs[2].result.message


def test_faulty_cells_become_records_at_their_limit(tmp_path, faulty_methods, monkeypatch):
    import paamp_bench.harness as harness

    monkeypatch.setattr(harness, "hard_limit", lambda key: 3.0)
    grid = {"repeats": {"*": 1}, "time_limit": {"*": 1},
            "cells": [{"method": m, "systems": [3]} for m in ("test-raises", "test-hangs", "test-crashes")]
            + [{"method": "sts", "systems": [3], "options": {"lmax": 9}}]}
    work = tmp_path / "records"
    run_grid(expand(grid), work, workers=2, progress=False)
    recs = {r.key.method: r for r in read_records(work)}
    assert recs["test-raises"].result.status == "error" and "backend exploded" in recs["test-raises"].result.message
    assert recs["test-hangs"].result.status == "timeout" and "hard limit" in recs["test-hangs"].result.message
    assert recs["test-crashes"].result.status == "error" and "exit code 7" in recs["test-crashes"].result.message
    assert recs["sts"].result.status == "solved"
    cells = records_module.summarise(Results.load(work).frame).set_index("method")
    for m in ("test-raises", "test-hangs", "test-crashes"):
        assert cells.at[m, "t_eff_ms"] == 1000.0  # counted at the 1 s limit in every aggregate


def test_unwritable_results_are_reported(tmp_path, monkeypatch):
    import errno

    from paamp_bench.fsutil import atomic_write

    good = tmp_path / "r.json"
    atomic_write(good, "old")

    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(OSError, match="No space left on device"):
        atomic_write(good, "new")
    assert good.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.json"]


@pytest.mark.parametrize("daemon", [False, True])
def test_dask_executor_runs_the_same_cells(tmp_path, daemon):
    """--scheduler: the grid through a local Dask cluster gives the same records as the local executor."""
    dask = pytest.importorskip("dask")
    from distributed import LocalCluster

    grid = {"repeats": {"*": 1}, "cells": [{"method": "sts", "systems": [3, 8], "options": {"lmax": 9}}]}
    work = tmp_path / "records"
    with dask.config.set({"distributed.worker.daemon": daemon}):
        with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
            counts = run_grid(expand(grid), work, scheduler=cluster.scheduler_address, progress=False)
    assert counts["ran"] == 2
    got = sorted((r.key.system, r.result.status, r.result.k, r.result.l) for r in read_records(work))
    # the same answers as sts run here in-process on the same committed libraries
    import numpy as np

    from formulations import Problem, get_method
    from paamp_bench.library import default_library_path, load_library

    direct = []
    for sid in (3, 8):
        r = get_method("sts").run(Problem(load_library(default_library_path(sid), sid), [0, 0], [np.pi, 0],
                                          options={"lmax": 9}))
        direct.append((sid, r.status, r.k, r.l))
    assert got == direct and all(s == "solved" for _, s, _, _ in direct)
