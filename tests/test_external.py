"""The external method: exported MPS files, a solver process without a shell, its solution file read back."""

import highspy
import numpy as np
import pytest

from formulations import Problem, get_method
from formulations.external import command_arguments, read_highs_solution, read_scip_solution
from paamp_bench.errors import InputError
from paamp_bench.queries import load_query_set


@pytest.fixture(scope="module")
def query8():
    """System 8's first query whose minimal horizon is 2 (a two-horizon sweep keeps the test short)."""
    return next(q for q in load_query_set(8) if q["id"] == 5)


def test_default_command_reaches_bnbs_minimal_horizon(libraries, query8):
    """The HiGHS stand-in on the written MPS files proves the same minimal horizon as bnb and as the
    in-process big-M + graph MILP, and its plan passes the verifier (Formulation.run)."""
    lib = libraries[8]
    ext = get_method("external").run(Problem(lib, query8["x0"], query8["xf"], time_limit=60))
    bnb = get_method("bnb").run(Problem(lib, query8["x0"], query8["xf"]))
    assert ext.status == "solved" and ext.verification["ok"]
    assert ext.l == bnb.l == 2
    assert [h["status"] for h in ext.per_horizon] == ["infeasible", "feasible"]


def test_missing_binary_and_failing_solver_are_error_rows(libraries, query8):
    lib = libraries[8]
    missing = get_method("external").run(Problem(lib, query8["x0"], query8["xf"], time_limit=30,
                                                 options={"command": "no-such-solver-binary {model}"}))
    assert missing.status == "error" and "binary not found: no-such-solver-binary" in missing.message
    failing = get_method("external").run(Problem(lib, query8["x0"], query8["xf"], time_limit=30, options={
        "command": "{python} -c \"import sys; print('license expired', file=sys.stderr); sys.exit(3)\" {model}"}))
    assert failing.status == "error" and "exit code 3: license expired" in failing.message


def test_file_names_are_whole_arguments_never_shell_text():
    args = command_arguments("solver --model {model} --out={solution}", model="/tmp/a b; rm -rf ~",
                             solution="/tmp/$(x).sol", time_limit=1, python="py")
    assert args == ["solver", "--model", "/tmp/a b; rm -rf ~", "--out=/tmp/$(x).sol"]
    with pytest.raises(InputError, match="fields"):
        get_method("external").resolve_options({"command": "solver {modelfile}"})


def test_solution_readers_on_the_solvers_own_files(tmp_path):
    """HiGHS's own solution files (written by highspy) for a feasible and an infeasible MIP, and SCIP's
    format, where unlisted variables are zero."""
    h = highspy.Highs()
    h.setOptionValue("output_flag", False)
    h.addVars(2, np.zeros(2), np.ones(2))
    h.changeColsIntegrality(2, np.array([0, 1], dtype=np.int32), np.array([highspy.HighsVarType.kInteger] * 2))
    h.addRow(1.5, highspy.kHighsInf, 2, np.array([0, 1], dtype=np.int32), np.ones(2))
    h.run()
    h.writeSolution(str(tmp_path / "feasible.sol"), 0)
    status, x = read_highs_solution((tmp_path / "feasible.sol").read_text(), 2)
    assert status == "feasible" and x.tolist() == [1.0, 1.0]
    h.addRow(3.0, highspy.kHighsInf, 2, np.array([0, 1], dtype=np.int32), np.ones(2))
    h.run()
    h.writeSolution(str(tmp_path / "infeasible.sol"), 0)
    assert read_highs_solution((tmp_path / "infeasible.sol").read_text(), 2) == ("infeasible", None)
    scip = "solution status: optimal solution found\nobjective value: 0\nc1   1 \t(obj:0)\n"
    status, x = read_scip_solution(scip, ["c0", "c1", "c2"])
    assert status == "feasible" and x.tolist() == [0.0, 1.0, 0.0]
    assert read_scip_solution("solution status: infeasible\nno solution available\n", ["c0"]) == ("infeasible", None)


def test_exit_code_one_with_a_solution_file_is_read_as_the_file_says(libraries, query8):
    """The highs binary exits with code 1 (its warning status) on a time limit, with the solution file
    written: the file decides, not the code. Code 1 without a file stays an error."""
    lib = libraries[8]
    solver_then_1 = ("{python} -c \"import sys; from formulations.external import main; "
                     "main(['{model}', '{solution}', '{time_limit}']); sys.exit(1)\"")
    r = get_method("external").run(Problem(lib, query8["x0"], query8["xf"], time_limit=60,
                                           options={"command": solver_then_1}))
    assert r.status == "solved" and r.l == 2
    bare_1 = "{python} -c \"import sys; sys.exit(1)\" {model}"
    r = get_method("external").run(Problem(lib, query8["x0"], query8["xf"], time_limit=60,
                                           options={"command": bare_1}))
    assert r.status == "error" and "exit code 1" in r.message


def test_a_stored_infeasible_point_is_not_a_plan():
    text = ("Model status\nTime limit reached\n\n# Primal solution values\nInfeasible\nObjective 0\n"
            "# Columns 2\nc0 1\nc1 0.5\n# Rows 0\n")
    assert read_highs_solution(text, 2) == ("timeout", None)
