"""The report is a pure function of records: hand-made record sets (killed, crashed, timed out) -> known numbers."""

import json
import math

import numpy as np
import pytest

from formulations import Problem, get_method
from paamp_bench.cli import main
from paamp_bench.fsutil import atomic_write
from paamp_bench.harness import failure_result, variant
from paamp_bench.library import default_library_path, load_library
from paamp_bench.records import Record, Result, Results
from paamp_bench.report import (cell_table, table_formulations, table_ii, table_machines, table_query_sets,
                                 table_replanning, tables, write_report)
from paamp_bench.runner import ProvenanceOf, expand

GRID = {"repeats": {"sts": 3, "*": 1}, "time_limit": {"sts": 60, "bnb": 120, "*": 60},
        "cells": [{"method": "sts", "systems": [3, 8]}, {"method": "bnb", "systems": [3, 8]},
                  {"method": "bigm-highs", "systems": [3, 8]}]}
# (system, method, repeat) -> t_solve in ms, or the failure status of that repeat
PLAN = {(3, "sts", 0): 2.0, (3, "sts", 1): 4.0, (3, "sts", 2): 6.0,
        (8, "sts", 0): 10.0, (8, "sts", 1): "timeout", (8, "sts", 2): 12.0,
        (3, "bnb", 0): 0.5, (8, "bnb", 0): "error",
        (3, "bigm-highs", 0): 1000.0, (8, "bigm-highs", 0): "timeout"}


@pytest.fixture(scope="module")
def handmade(tmp_path_factory):
    """Records of the current provenance: real sts plans with set timings, killed and crashed repeats."""
    folder = tmp_path_factory.mktemp("hand") / "records"
    folder.mkdir()
    prov = ProvenanceOf()
    plans = {}
    for sid in (3, 8):
        lib = load_library(default_library_path(sid), sid)
        plans[sid] = get_method("sts").run(Problem(lib, [0, 0], [np.pi, 0]))
    for cell in expand(GRID):
        key = cell.key
        what = PLAN[(key.system, key.method, cell.repeat)]
        if isinstance(what, str):
            result = failure_result(key, what, "killed at the hard limit" if what == "timeout" else "crashed")
        elif key.method == "sts":
            result = Result.from_json(plans[key.system].to_json())  # a copy of the real plan
            result.t_solve_ms = what
        else:
            result = failure_result(key, "solved", "")
            result.l, result.t_solve_ms = 4, what
        rec = Record(key, cell.repeat, prov(key), result, 0.5, 1.0, 0, variant(key))
        atomic_write(folder / rec.file_name, json.dumps(rec.to_json()))
    return folder


def _sgm(*ms):
    return math.exp(np.mean(np.log(np.array(ms) + 1.0))) - 1.0


def test_unsolved_repeats_count_at_their_limit(handmade):
    cells = cell_table(Results.load(handmade).frame).set_index(["system", "method"])
    assert cells.at[(3, "sts"), "t_eff_ms"] == 4.0
    assert (cells.at[(3, "sts"), "t_q1_ms"], cells.at[(3, "sts"), "t_q3_ms"]) == (3.0, 5.0)
    assert cells.at[(8, "sts"), "t_eff_ms"] == 12.0  # median of 10, 60 000 (killed), 12
    assert cells.at[(8, "sts"), "status"] == "solved/timeout" and not cells.at[(8, "sts"), "stable"]
    assert cells.at[(8, "bnb"), "t_eff_ms"] == 120_000.0  # crashed: at bnb's 120 s limit
    _, summary = table_formulations(cell_table(Results.load(handmade).frame))
    got = {r["method"]: (r["solved"], float(r["shifted geomean t_solve (ms)"])) for _, r in summary.iterrows()}
    assert got["sts(lmax=9)"] == (1, pytest.approx(_sgm(4, 12), abs=0.01))
    assert got["bnb"] == (1, pytest.approx(_sgm(0.5, 120_000), abs=0.01))
    assert got["bigm-highs"] == (1, pytest.approx(_sgm(1000, 60_000), abs=0.01))
    # ranked within the track only: sts (first plan) is alone in its track; bnb's crashed cell counts at
    # 120 s, and it is still the faster of the two minimal-horizon methods
    assert list(summary["track"]) == ["first plan", "minimal horizon", "minimal horizon"]
    assert list(summary["method"]) == ["sts(lmax=9)", "bnb", "bigm-highs"]
    ratio = dict(zip(summary["method"], summary["ratio to fastest in track"]))
    assert ratio["sts(lmax=9)"] == ratio["bnb"] == "1.0"
    assert float(ratio["bigm-highs"]) == pytest.approx(_sgm(1000, 60_000) / _sgm(0.5, 120_000), abs=0.06)


def test_table_ii_reports_median_and_spread(handmade):
    t = table_ii(cell_table(Results.load(handmade).frame))
    row = t[t["W #"] == 3].iloc[0]
    assert row["t_solve (ms) [IQR]"] == "4.000 [3.000, 5.000]" and row["below paper"] == "yes"


def test_paper_tables_read_sts_as_the_paper_configures_it(handmade):
    """An sts cell of the layers family (max_segments changed) is not the paper's sts: Tables II, III, the
    pre-condition and the learning tables keep one row per (system, l_max), from the paper's configuration."""
    import pandas as pd

    from paamp_bench.report import table_iii, table_precondition, table_sts_learning

    cells = cell_table(Results.load(handmade).frame)
    paper = cells[(cells.method == "sts") & (cells.system == 3)].iloc[0]
    walks = paper.copy()
    walks["variant"], walks["variant_label"] = {"max_segments": 6}, "max_segments=6"
    walks["options"] = dict(paper.options, max_segments=6)
    walks["t_eff_ms"] = 1e6
    learned = paper.copy()
    learned["variant"], learned["variant_label"] = {"separate": True}, "separate=True"
    learned["options"] = dict(paper.options, separate=True)
    both = pd.concat([cells, walks.to_frame().T, learned.to_frame().T], ignore_index=True)
    for col in ("precondition", "in_set", "solved"):
        both[col] = both[col].astype(bool)
    ii = table_ii(both)
    assert list(ii["W #"]) == [3, 8] and ii.iloc[0]["t_solve (ms) [IQR]"] == "4.000 [3.000, 5.000]"
    assert len(table_precondition(both)) == 2
    assert table_iii(both)["W #"].tolist() == [3]
    learning = table_sts_learning(both)
    assert len(learning) == 1 and learning.iloc[0]["rules"] == "separate"


def test_write_report_from_records_alone(handmade, tmp_path):
    out = write_report(handmade, tmp_path / "REPORT.md", update_readme=False)
    text = out.read_text()
    for caption in ("Table I", "Table II", "Formulations on the same libraries", "Library statistics",
                    "What a status means", "differed between repeats", "Where each method was measured"):
        assert caption in text
    assert f"{_sgm(4, 12):.2f}" in text and "| sts(lmax=9) " in text
    assert (tmp_path / "plots" / "trajectory-system-3.png").stat().st_size > 10_000
    assert (tmp_path / "plots" / "phase-system-8.png").is_file()
    assert (tmp_path / "plots" / "performance-profile.png").is_file()
    assert (tmp_path / "plots" / "libraries.png").stat().st_size > 10_000  # from the committed facts
    assert "![libraries](plots/libraries.png)" in text
    assert "How complete the tiers are" not in text  # nobody said


def test_report_states_the_tiers_completeness_it_is_given(handmade, tmp_path):
    from paamp_bench.runner import expand, load_grid, tier_table

    tiers = tier_table(handmade)
    assert tiers.at[0, "cells"] == len(expand(load_grid("paper"))) and tiers["current"].dtype.kind == "i"
    assert (tiers["current"] + tiers["new"] + tiers["pending"] == tiers["cells"]).all()
    assert 0 < tiers.at[0, "current"] < tiers.at[0, "cells"]  # a few handmade records are main-job cells
    text = write_report(handmade, tmp_path / "REPORT.md", update_readme=False, tiers=tiers).read_text()
    assert "## How complete the tiers are" in text and "| main (`run-all`)" in text


def test_libraries_plot_reads_the_last_horizon_bnb_proved_infeasible():
    """A bnb timeout is drawn at the horizon after the last one it proved infeasible (a lower bound on l)."""
    from types import SimpleNamespace

    from paamp_bench.report import _proved_infeasible_upto

    log = [{"l": 1, "status": "infeasible"}, {"l": 2, "status": "infeasible"}, {"l": 3, "status": "timeout"}]
    assert _proved_infeasible_upto(SimpleNamespace(per_horizon=log)) == 2
    assert _proved_infeasible_upto(SimpleNamespace(per_horizon=None)) == 0


def test_machines_table_splits_records_by_machine():
    import pandas as pd
    frame = pd.DataFrame({"machine": ["vm | A | 2 cores"] * 3 + ["vm | B | 2 cores"],
                          "method": ["sts", "bnb", "sts", "sts"],
                          "timestamp": ["2026-12-02T1", "2026-12-01T1", "2026-12-03T1", "2026-12-09T1"],
                          "calibration_ms": [0.5, 0.7, 0.6, 0.9]})
    t = table_machines(frame).set_index("machine")
    assert t.at["vm, A, 2 cores", "methods"] == "bnb, sts" and t.at["vm, A, 2 cores", "records"] == 3
    assert (t.at["vm, A, 2 cores", "from"], t.at["vm, A, 2 cores", "to"]) == ("2026-12-01", "2026-12-03")
    assert float(t.at["vm, A, 2 cores", "calibration LP (ms, median)"]) == 0.6
    assert float(t.at["vm, B, 2 cores", "calibration LP (ms, median)"]) == 0.9


def test_report_does_not_import_solvers():
    import ast
    from pathlib import Path

    import paamp_bench.report as report

    tree = ast.parse(Path(report.__file__).read_text())
    imported = {n.module or "" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)} | \
        {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    banned = {"builder", "graph", "decompose", "runner", "highspy", "formulations", "pyomo", "ortools", "lp"}
    assert not {m for m in imported if m.split(".")[-1] in banned}, imported


@pytest.mark.parametrize("command", ["report", "results", "regress-baseline", "regress-candidate"])
@pytest.mark.parametrize("content", ["missing", "empty-dir", "empty-file", "garbage-file", "garbage-record",
                                     "truncated-export"])
def test_bad_results_are_exit_2_and_leave_nothing(command, content, tmp_path, capsys, handmade):
    target = tmp_path / "in"
    if content == "empty-dir":
        target.mkdir()
    elif content == "empty-file":
        target = tmp_path / "in.csv"
        target.write_text("")
    elif content == "garbage-file":
        target = tmp_path / "in.csv"
        target.write_bytes(b"\x00\xffnot,a\nresults,file\n")
    elif content == "truncated-export":
        target = tmp_path / "in.csv"
        Results.load(handmade).export(target, "csv")
        text = target.read_text()
        target.write_text(text[: text.rindex("\n", 0, len(text) - 1) + 40])  # the last line cut short
    elif content == "garbage-record":
        target.mkdir()
        (target / "x.json").write_text('{"schema": 1, "key": ')
    before = sorted(p.name for p in tmp_path.rglob("*"))
    args = {"report": ["report", "--results", str(target), "--no-readme"],
            "results": ["results", "--results", str(target)],
            "regress-baseline": ["regress", "--baseline", str(target), "--candidate", str(handmade)],
            "regress-candidate": ["regress", "--baseline", str(handmade), "--candidate", str(target)]}[command]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err and "internal error" not in err
    assert sorted(p.name for p in tmp_path.rglob("*")) == before


def test_query_set_tables_from_handmade_records(tmp_path):
    """Three queries of system 3's set, cold and warm, with set times: the query-set table's shifted
    geometric mean (a timeout at its limit), the replanning table's medians, ratio and answer check
    (one warm answer made to differ is counted), and no query-set cell in the swing-up tables."""
    grid = {"time_limit": {"*": 10}, "cells": [
        {"method": "sts", "systems": [3], "queries": {"first": 3}},
        {"method": "sts", "systems": [3], "queries": {"first": 3}, "planner": "warm"},
        {"method": "bnb", "systems": [3], "queries": {"first": 3}}]}
    cold, warm, bnb = expand(grid)
    prov = ProvenanceOf()
    lib = load_library(default_library_path(3), 3)
    times = {("cold", 0): 40.0, ("cold", 1): 10.0, ("cold", 2): "timeout",
             ("warm", 0): 20.0, ("warm", 1): 5.0, ("warm", 2): "timeout"}
    folder = tmp_path / "records"
    folder.mkdir()
    sts_l = {}
    for key in cold.keys + warm.keys + bnb.keys:
        if key.method == "bnb":  # proved l*: equal to sts's l on query 0, one shorter on query 1
            result = failure_result(key, "solved" if key.position in sts_l else "timeout", "")
            if key.position in sts_l:
                result.l, result.t_solve_ms = sts_l[key.position] - key.position, 1.0
            rec = Record(key, 0, prov(key), result, 0.5, 1.0, 0, variant(key))
            atomic_write(folder / rec.file_name, json.dumps(rec.to_json()))
            continue
        what = times[(key.planner, key.position)]
        if isinstance(what, str):
            result = failure_result(key, what, "time limit")
        else:
            result = get_method("sts").run(Problem(lib, key.x0, key.xf, options=key.options))
            result.t_solve_ms = what
            sts_l[key.position] = result.l
            if key.planner == "warm" and key.position == 1:
                result.sequence = list(reversed(result.sequence)) + [0]  # an answer that differs
        rec = Record(key, 0, prov(key), result, 0.5, 1.0, 0, variant(key))
        atomic_write(folder / rec.file_name, json.dumps(rec.to_json()))
    cells = cell_table(Results.load(folder).frame)
    q = table_query_sets(cells).set_index("track").loc["first plan"]
    assert (q["solved"], q["queries"]) == (2, 3)
    assert float(q["shifted geomean t_solve (ms)"]) == pytest.approx(_sgm(40, 10, 10_000), abs=0.01)
    r = table_replanning(cells).iloc[0]
    assert r["same answer"] == "2/3" and r["queries"] == 3
    assert float(r["median t cold (ms)"]) == 40.0 and float(r["median t warm (ms)"]) == 20.0
    assert float(r["warm/cold"]) == 0.5
    gap = tables(cells)["first_plan_length"].iloc[0]  # queries 0 and 1 solved by both
    assert (gap["queries both solved"], gap["l = proved l*"], gap["max l - l*"]) == (2, 1, 1)
    every = tables(cells)
    assert every["formulations_detail"].empty and every["ii"].empty  # never in the swing-up tables


def test_scaling_table_reads_the_families_from_cells():
    """Cells of the three families, made by hand with t = 2 m (library size), t = e^(0.5 l) (horizon) and
    t = e^(0.3 L) (layers): the table states exponent 1 and rates 0.5 and 0.3, counts the censored cells, and
    leaves other cells out."""
    import pandas as pd

    from paamp_bench.report import _library_m, table_scaling

    rows = []
    for sid in (3, 8):
        for role in ("first-50", "first-100", "default"):
            m = _library_m(sid, role)
            rows.append(dict(system=sid, method="bnb", library_role=role, variant_label="default", variant={},
                             options={}, status="solved", t_eff_ms=2.0 * m - 1.0, t_solve_ms=2.0 * m - 1.0,
                             in_set=False))
        for L in (2, 4, 6, 8):
            t = math.exp(0.5 * L) - 1.0
            status = {(8, 8): "timeout", (3, 2): "infeasible"}.get((sid, L), "solved")
            # an answer is timed by t_solve (a proof of infeasibility too), a timeout at its limit
            rows.append(dict(system=sid, method="hull-highs", library_role="default", variant_label=f"h{L}",
                             variant={"min_horizon": L, "max_horizon": L}, options={"min_horizon": L, "max_horizon": L},
                             status=status, t_eff_ms=t if status != "infeasible" else 3e4, t_solve_ms=t, in_set=False))
        for L in (3, 6, 9, 12):
            # the layers family: t = e^(0.3 L); L = 12 is the method's default cell (no option changed)
            t = math.exp(0.3 * L) - 1.0
            changed = {"max_horizon": L} if L != 12 else {}
            rows.append(dict(system=sid, method="layered-min-highs", library_role="default",
                             variant_label="default" if L == 12 else f"L{L}", variant=changed,
                             options={"max_horizon": L}, status="solved", t_eff_ms=t, t_solve_ms=t, in_set=False))
            # sts's L is its longest walk, max_segments: t = e^(0.2 L), its default cell at 12; its
            # not_found search at L = 3 (no walk admissible, not a proof) is left out
            t = math.exp(0.2 * L) - 1.0
            rows.append(dict(system=sid, method="sts", library_role="default",
                             variant_label="default" if L == 12 else f"s{L}",
                             variant={"max_segments": L} if L != 12 else {}, options={"max_segments": L, "lmax": 9.0},
                             status="not_found" if L == 3 else "solved", t_eff_ms=t, t_solve_ms=t, in_set=False))
        # not layers cells: another option changed beside L, and a method that sweeps horizons
        rows.append(dict(system=sid, method="layered-min-highs", library_role="default", variant_label="x",
                         variant={"max_horizon": 4, "threads": 2}, options={"max_horizon": 4, "threads": 2},
                         status="solved", t_eff_ms=1e6, t_solve_ms=1e6, in_set=False))
        rows.append(dict(system=sid, method="bigm-highs", library_role="default", variant_label="L5",
                         variant={"max_horizon": 5}, options={"max_horizon": 5}, status="solved", t_eff_ms=1e6,
                         t_solve_ms=1e6, in_set=False))
        rows.append(dict(system=sid, method="bnb", library_role="paper", variant_label="default", variant={},
                         options={}, status="solved", t_eff_ms=1e6, t_solve_ms=1e6, in_set=False))  # not a family cell
    # a system at one size only, and a cell without an answer: both left out
    rows.append(dict(system=5, method="bnb", library_role="default", variant_label="default", variant={}, options={},
                     status="solved", t_eff_ms=1e6, t_solve_ms=1e6, in_set=False))
    rows.append(dict(system=3, method="bnb", library_role="first-150", variant_label="default", variant={},
                     options={}, status="error", t_eff_ms=1e6, t_solve_ms=None, in_set=False))
    assert _library_m(3, "first-50") == 50 and _library_m(3, "default") > 100
    table = table_scaling(pd.DataFrame(rows)).set_index(["family", "method"])
    m_row, l_row = table.loc[("library size m", "bnb")], table.loc[("horizon l", "hull-highs")]
    assert m_row["b [95 % interval]"].startswith("1.00") and m_row["cells"] == 6 and m_row["censored"] == 0
    assert m_row["sizes"].startswith("50, 100, ")
    assert l_row["b [95 % interval]"].startswith("0.50") and l_row["censored"] == 1 and l_row["cells"] == 8
    assert l_row["per-step factor"] == f"{math.exp(0.5):.2f}"
    L_row = table.loc[("layers L", "layered-min-highs")]
    assert L_row["b [95 % interval]"].startswith("0.30") and L_row["cells"] == 8 and L_row["sizes"] == "3, 6, 9, 12"
    assert L_row["fit"] == "rate: t ~ e^(b L)" and l_row["fit"] == "rate: t ~ e^(b l)"
    assert ("layers L", "bigm-highs") not in table.index and ("horizon l", "bigm-highs") not in table.index
    sts_row = table.loc[("layers L", "sts")]
    assert sts_row["b [95 % interval]"].startswith("0.20") and sts_row["cells"] == 6 and sts_row["sizes"] == "6, 9, 12"


def test_scaling_table_fits_the_bezier_order_family():
    """Default cells of sts on two (T, u_max) pairs across n = 4..8 (Table I's n = 5, 6 and systems.json's
    n = 4, 7, 8), made with t = c_pair n^2: the order family's exponent is 2 with one intercept per pair; a
    method run on Table I only has no order family, and the family's systems stay out of every other family."""
    import pandas as pd

    from paamp_bench.report import table_scaling
    from paamp_bench.systems import get_system, order_family

    rows = []
    for base, c in ((1, 1.0), (2, 7.0)):
        family = order_family(get_system(base))
        assert [s.n for s in family] == [4, 5, 6, 7, 8]
        for s in family:
            t = c * s.n ** 2 - 1.0  # the fit takes t_solve + 1 ms
            rows.append(dict(system=s.id, method="sts", library_role="default", variant_label="default", variant={},
                             options={"lmax": 9.0}, status="solved", t_eff_ms=t, t_solve_ms=t, in_set=False))
    for sid in (1, 5):
        rows.append(dict(system=sid, method="bigm-highs", library_role="default", variant_label="default",
                         variant={}, options={}, status="solved", t_eff_ms=5.0, t_solve_ms=5.0, in_set=False))
    table = table_scaling(pd.DataFrame(rows)).set_index(["family", "method"])
    row = table.loc[("Bezier order n", "sts")]
    assert row["b [95 % interval]"].startswith("2.00") and row["fit"] == "exponent: t ~ n^b"
    assert row["cells"] == 10 and row["sizes"] == "4, 5, 6, 7, 8" and row["systems"] == "2 (T, u_max) pairs"
    assert list(table.index) == [("Bezier order n", "sts")]


def test_systems_file_lists_the_order_family_and_refuses_bad_entries(tmp_path):
    """systems.json gives ids 9-20 (n = 4, 7, 8 at each Table-I (T, u_max) pair); a file reusing a Table-I id,
    naming an unknown field or an invalid n is refused with the entry named."""
    import json

    from paamp_bench.errors import InputError
    from paamp_bench.systems import FAMILY_SYSTEMS, SYSTEMS, get_system, load_family_systems

    assert sorted(FAMILY_SYSTEMS) == list(range(9, 21))
    pairs = {(s.T, s.u_max) for s in SYSTEMS.values()}
    assert {(s.T, s.u_max) for s in FAMILY_SYSTEMS.values()} == pairs
    assert sorted({s.n for s in FAMILY_SYSTEMS.values()}) == [4, 7, 8]
    assert get_system("13").n == 7
    with pytest.raises(InputError, match="valid ids"):
        get_system(21)
    for bad, words in (({"id": 3, "n": 5, "T": 1, "u_max": 1}, "new positive integer"),
                       ({"id": 30, "n": 5, "T": 1, "u_max": 1, "colour": "red"}, "unknown fields"),
                       ({"id": 30, "n": 2, "T": 1, "u_max": 1}, "n must be"),
                       ({"id": 30, "T": 1, "u_max": 1}, "lacks")):
        path = tmp_path / "systems.json"
        path.write_text(json.dumps({"systems": [bad]}))
        with pytest.raises(InputError, match=words):
            load_family_systems(path)
    assert load_family_systems(tmp_path / "absent.json") == {}


def test_order_family_table_reads_each_library_or_says_it_is_missing():
    """One row per system of systems.json: a built library's m, n and (T, u_max) pair from its file, the
    others marked as not built."""
    from paamp_bench.library import library_path, load_library
    from paamp_bench.report import table_order_family
    from paamp_bench.systems import FAMILY_SYSTEMS

    table = table_order_family().set_index("W #")
    assert list(table.index) == sorted(FAMILY_SYSTEMS)
    built = 0
    for sid, s in FAMILY_SYSTEMS.items():
        row = table.loc[sid]
        assert row["n"] == s.n and (row["T (s)"], row["u_max (Nm)"]) == (s.T, s.u_max)
        if library_path(sid).is_file():
            built += 1
            assert row["m"] == load_library(library_path(sid), sid).m
            assert 0 < float(row["coverage"]) <= 1
        else:
            assert str(row["m"]).startswith("no library yet")
    assert built >= 5  # systems 9-13 are committed
