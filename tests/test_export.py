"""Exported instances solve, read back by highspy from the file, to the answer of the method that wrote them."""

import json

import highspy
import numpy as np
import pytest

from paamp_bench.cli import main
from paamp_bench.lp import new_highs
from paamp_bench.verify import verify_plan

X0, XF = [0.0, 0.0], [np.pi, 0.0]


def _solve_file(path):
    h = new_highs()
    assert h.readModel(str(path)) != highspy.HighsStatus.kError
    h.setOptionValue("mip_rel_gap", 0.0)
    h.run()
    return h


@pytest.mark.parametrize("fmt", ["mps", "lp"])
def test_exported_milp_reproduces_the_minimal_horizon(libraries, tmp_path, fmt):
    lib = libraries[3]
    for l, expected in ((3, highspy.HighsModelStatus.kInfeasible), (4, highspy.HighsModelStatus.kOptimal)):
        out = tmp_path / f"s3-l{l}"
        assert main(["export", "--system", "3", "--method", "bigm-highs", "--horizon", str(l), "--format", fmt,
                     "--out", str(out)]) == 0
        manifest = json.loads((tmp_path / f"s3-l{l}.{fmt}.json").read_text())
        assert manifest["library_sha256"] == lib.sha256 and manifest["horizon"] == l
        h = _solve_file(tmp_path / f"s3-l{l}.{fmt}")
        assert h.getModelStatus() == expected
        if expected == highspy.HighsModelStatus.kOptimal:
            x = np.asarray(h.getSolution().col_value)
            W = x[: manifest["columns"]["omega"][1]].reshape(l, lib.n)
            z = x[manifest["columns"]["z"][0]: manifest["columns"]["z"][1]].reshape(l, lib.m)
            assert verify_plan(lib, X0, XF, z.argmax(axis=1), W).ok


def test_exported_sequence_lp_is_the_plan_of_sts(libraries, tmp_path):
    lib = libraries[8]
    assert main(["export", "--system", "8", "--method", "sts", "--out", str(tmp_path / "sts")]) == 0
    manifest = json.loads((tmp_path / "sts.mps.json").read_text())
    h = _solve_file(tmp_path / "sts.mps")
    assert h.getModelStatus() == highspy.HighsModelStatus.kOptimal
    W = np.asarray(h.getSolution().col_value).reshape(manifest["horizon"], lib.n)
    assert verify_plan(lib, X0, XF, manifest["sequence"], W).ok


@pytest.mark.parametrize("args,needle", [
    (["--method", "gdp-bigm-highs", "--horizon", "3"], "builder twin"),
    (["--method", "bigm-highs"], "--horizon L"),
    (["--method", "bnb", "--horizon", "3"], "export writes the builder's MILPs"),
    (["--method", "bigm-highs", "--horizon", "3", "--option", "support_rows=1"], "support_rows must be true or false"),
])
def test_bad_export_requests_are_exit_2(args, needle, tmp_path, capsys):
    assert main(["export", "--system", "8", "--out", str(tmp_path / "x"), *args]) == 2
    assert needle in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


def test_export_set_writes_an_indexed_collection_that_reads_back(libraries, tmp_path):
    """export --set over system 8's first six queries: every instance is in the index with a manifest;
    each MILP read back by highspy is infeasible below bnb's proved minimal horizon of that query and
    feasible at it, with a plan that verifies; each sts sequence LP solves to a plan that verifies."""
    from formulations import Problem, get_method
    from paamp_bench.queries import load_query_set

    lib = libraries[8]
    out = tmp_path / "set"
    assert main(["export", "--set", str(out), "--systems", "8", "--methods", "bigm-graph-highs,sts",
                 "--horizons", "2", "--first", "6"]) == 0
    index = json.loads((out / "index.json").read_text())["instances"]
    assert len(index) == 6 * 2 and (out / "index.csv").is_file()
    queries = {q["id"]: q for q in load_query_set(8)[:6]}
    cases = []
    for entry in index:
        q = queries[entry["query"]]
        manifest = json.loads((out / (entry["file"] + ".json")).read_text())
        assert manifest["library_sha256"] == lib.sha256 and manifest["x0"] == q["x0"]
        h = _solve_file(out / entry["file"])
        l = manifest["horizon"]
        if entry["method"] == "sts":
            assert h.getModelStatus() == highspy.HighsModelStatus.kOptimal
        else:
            best = get_method("bnb").run(Problem(lib, q["x0"], q["xf"])).l
            cases.append("below" if l < best else "at" if l == best else "above")
            if l < best:
                assert h.getModelStatus() == highspy.HighsModelStatus.kInfeasible
                continue
            if l > best:
                continue  # a plan of exactly l segments may or may not exist
            assert h.getModelStatus() == highspy.HighsModelStatus.kOptimal
        x = np.asarray(h.getSolution().col_value)
        W = x[: l * lib.n].reshape(l, lib.n)
        seq = manifest.get("sequence") or x[manifest["columns"]["z"][0]: manifest["columns"]["z"][1]].reshape(
            l, lib.m).argmax(axis=1)
        assert verify_plan(lib, q["x0"], q["xf"], seq, W).ok
    assert "below" in cases and "at" in cases  # both answers are checked


def test_exported_layered_model_proves_bnbs_minimal_horizon(libraries, tmp_path):
    """layered-min-highs over L = 4 layers, written and read back: its optimum uses l* = 3 segments (bnb's
    proved minimal horizon on system 8), and the used layers are a verified plan."""
    from formulations import Problem, get_method

    lib = libraries[8]
    lstar = get_method("bnb").run(Problem(lib, X0, XF, time_limit=120)).l
    assert main(["export", "--system", "8", "--method", "layered-min-highs", "--horizon", "4",
                 "--out", str(tmp_path / "layered")]) == 0
    manifest = json.loads((tmp_path / "layered.mps.json").read_text())
    assert manifest["kind"] == "layered-milp" and manifest["horizon"] == 4
    h = _solve_file(tmp_path / "layered.mps")
    assert h.getModelStatus() == highspy.HighsModelStatus.kOptimal
    x = np.asarray(h.getSolution().col_value)
    ended = x[manifest["columns"]["ended"][0]: manifest["columns"]["ended"][1]] > 0.5
    used = int((~ended).sum())
    assert used == lstar == 3
    W = x[: manifest["columns"]["omega"][1]].reshape(4, lib.n)[:used]
    z = x[manifest["columns"]["z"][0]: manifest["columns"]["z"][1]].reshape(4, lib.m)[:used]
    assert verify_plan(lib, X0, XF, z.argmax(axis=1), W).ok
