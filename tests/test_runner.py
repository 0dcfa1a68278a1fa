"""run-all: cells isolated in children, atomic resumable results, regressions detected."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pandas as pd
import pytest

from formulations import REGISTRY
from formulations.base import Formulation
from paamp_bench.cli import main
from paamp_bench.runner import compare, expand, read_rows, run_grid

TINY = {"repeats": {"*": 2}, "time_limit": {"*": 30},
        "cells": [{"method": "sts", "systems": [3, 8], "options": {"lmax": 9}},
                  {"method": "bnb", "systems": [3], "options": {}}]}


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    path = tmp_path_factory.mktemp("tiny") / "runs.csv"
    run_grid(expand(TINY), path, workers=1, progress=False)
    return path


def test_rows_are_tidy_and_complete(tiny_run):
    rows = read_rows(tiny_run)
    assert len(rows) == 6
    assert {(r["cell_id"], r["repeat"]) for r in rows} == {(c.cell_id, str(c.repeat)) for c in expand(TINY)}
    for r in rows:
        assert r["status"] == "solved" and r["verified"] == "True"
        assert r["code_version"] and r["machine"] and json.loads(r["versions"])["highspy"]
        assert float(r["calibration_ms"]) > 0


def test_resume_skips_finished_cells(tiny_run):
    before = read_rows(tiny_run)
    counts = run_grid(expand(TINY), tiny_run, workers=1, progress=False)
    assert counts["ran"] == 0 and counts["skipped"] == 6
    assert read_rows(tiny_run) == before


def test_k_l_deterministic_across_repeats(tiny_run):
    df = pd.read_csv(tiny_run)
    assert (df.groupby("cell_id")[["k", "l", "status"]].nunique(dropna=False) == 1).all().all()


def test_regress_detects_doctored_candidates(tiny_run, tmp_path):
    base = pd.read_csv(tiny_run)
    assert compare(base, base, 3.0).empty
    slow = base.copy()
    slow.loc[slow.cell_id.str.startswith("s8/sts"), "t_solve_ms"] *= 20
    slow.loc[slow.cell_id.str.startswith("s8/sts"), "t_solve_ms"] += 5
    bad = compare(base, slow, 3.0)
    assert len(bad) == 1 and "t_solve" in bad.iloc[0]["what"]
    changed = base.copy()
    changed.loc[changed.cell_id.str.startswith("s3/sts"), "k"] += 1
    bad = compare(base, changed, 3.0)
    assert list(bad["what"]) == ["k changed"]
    # a uniformly slower machine (calibration LP slower by the same factor) is not a regression
    machine = base.copy()
    machine[["t_solve_ms", "calibration_ms"]] *= 5
    assert compare(base, machine, 3.0).empty
    # and the CLI exits 1 with a table on the doctored file, 0 on an honest rerun
    slow.to_csv(tmp_path / "slow.csv", index=False)
    assert main(["regress", "--baseline", str(tiny_run), "--candidate", str(tmp_path / "slow.csv")]) == 1
    rerun = tmp_path / "rerun.csv"
    run_grid(expand(TINY), rerun, workers=1, progress=False)
    assert main(["regress", "--baseline", str(tiny_run), "--candidate", str(rerun)]) == 0


def test_sigkill_midway_loses_and_duplicates_nothing(tmp_path):
    grid = {"repeats": {"*": 12}, "time_limit": {"*": 30},
            "cells": [{"method": "sts", "systems": [3], "options": {"lmax": 9}}]}
    cfg = tmp_path / "grid.json"
    cfg.write_text(json.dumps(grid))
    out = tmp_path / "runs.csv"
    cmd = [sys.executable, "-m", "paamp_bench", "run-all", "--config", str(cfg), "--results", str(out), "--no-report"]
    proc = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and len(read_rows(out)) < 3:
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    first = read_rows(out)
    assert 3 <= len(first) < 12
    subprocess.run(cmd, check=True, timeout=300, capture_output=True)
    final = read_rows(out)
    keys = [(r["cell_id"], r["repeat"]) for r in final]
    assert len(keys) == len(set(keys)) == 12
    assert final[: len(first)] == first  # finished rows survive untouched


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


@pytest.fixture
def faulty_methods():
    for cls in (_Raises, _Hangs, _Crashes):
        REGISTRY[cls.name] = cls
    yield
    for cls in (_Raises, _Hangs, _Crashes):
        REGISTRY.pop(cls.name, None)


def test_faulty_cells_become_rows_and_others_survive(tmp_path, faulty_methods, monkeypatch):
    import paamp_bench.runner as runner

    monkeypatch.setattr(runner, "hard_limit", lambda cell: 3.0)
    grid = {"repeats": {"*": 1}, "time_limit": {"*": 1},
            "cells": [{"method": m, "systems": [3]} for m in ("test-raises", "test-hangs", "test-crashes")]
            + [{"method": "sts", "systems": [3], "options": {"lmax": 9}}]}
    out = tmp_path / "runs.csv"
    run_grid(expand(grid), out, workers=2, progress=False)
    rows = {r["method"]: r for r in read_rows(out)}
    assert rows["test-raises"]["status"] == "error" and "backend exploded" in rows["test-raises"]["message"]
    assert rows["test-hangs"]["status"] == "timeout" and "hard limit" in rows["test-hangs"]["message"]
    assert rows["test-crashes"]["status"] == "error" and "exit code 7" in rows["test-crashes"]["message"]
    assert rows["sts"]["status"] == "solved"


def test_unwritable_results_are_reported(tmp_path, monkeypatch):
    import errno

    from paamp_bench.runner import append_row

    blocker = tmp_path / "afile"
    blocker.write_text("not a directory")
    with pytest.raises(OSError, match="cannot write results file"):
        append_row(blocker / "runs.csv", {"status": "solved"})
    # disk full: the old file stays intact and no temp file is left behind
    good = tmp_path / "runs.csv"
    append_row(good, {"status": "solved", "cell_id": "a", "repeat": 0})
    before = good.read_text()

    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(OSError, match="No space left on device"):
        append_row(good, {"status": "solved", "cell_id": "b", "repeat": 0})
    assert good.read_text() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile", "runs.csv"]


def test_results_of_another_code_version_are_kept_apart(tiny_run, tmp_path):
    from paamp_bench.runner import results_frame

    df = pd.read_csv(tiny_run)
    df.loc[:, "code_version"] = "0000000000000000"
    old = tmp_path / "old.csv"
    df.to_csv(old, index=False)
    assert len(results_frame(old)) == 0  # never mixed into a report
    assert len(results_frame(old, current_only=False)) == len(df)
    counts = run_grid(expand(TINY), old, workers=1, progress=False)
    assert counts["ran"] == 6  # rerun for this version, old rows kept
    assert len(read_rows(old)) == 12


@pytest.mark.parametrize("daemon", [False, True])
def test_dask_executor_runs_the_same_cells(tmp_path, daemon):
    """--scheduler: the grid through a local Dask cluster gives the same rows as the local executor."""
    dask = pytest.importorskip("dask")
    from distributed import LocalCluster

    grid = {"repeats": {"*": 1}, "cells": [{"method": "sts", "systems": [3, 8], "options": {"lmax": 9}}]}
    out = tmp_path / "runs.csv"
    with dask.config.set({"distributed.worker.daemon": daemon}):
        with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
            counts = run_grid(expand(grid), out, scheduler=cluster.scheduler_address, progress=False)
    assert counts["ran"] == 2
    rows = read_rows(out)
    assert sorted((r["cell_id"], r["status"], r["k"], r["l"]) for r in rows) == \
        [('s3/sts/{"lmax": 9}', "solved", "1", "4"), ('s8/sts/{"lmax": 9}', "solved", "3", "4")]


def test_report_tables_and_plots(tiny_run, tmp_path):
    from paamp_bench.report import write_report

    out = write_report(tiny_run, tmp_path / "REPORT.md", update_readme=False)
    text = out.read_text()
    for caption in ("Table I", "Table II", "Formulations on the same libraries", "Library statistics",
                    "What a status means"):
        assert caption in text
    assert "| sts(lmax=9) " in text and "| bnb " in text
    assert (tmp_path / "plots" / "trajectory-system-3.png").stat().st_size > 10_000
    assert (tmp_path / "plots" / "phase-system-8.png").is_file()
    assert (tmp_path / "plots" / "performance-profile.png").is_file()
