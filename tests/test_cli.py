"""The command line: tables, JSON, and one-line errors with exit code 2."""

import json
import subprocess
import sys

import pytest

from paamp_bench.cli import main


def run(*args):
    p = subprocess.run([sys.executable, "-m", "paamp_bench", *args], capture_output=True, text=True, timeout=600)
    return p.returncode, p.stdout, p.stderr


def test_help_lists_subcommands():
    code, out, _ = run("--help")
    assert code == 0
    for cmd in ("systems", "methods", "decompose", "library-stats", "solve", "run-all", "report", "regress"):
        assert cmd in out


def test_systems_table_and_json():
    code, out, _ = run("systems")
    assert code == 0 and "u_max" in out
    code, out, _ = run("systems", "--json")
    data = json.loads(out)
    assert [s["id"] for s in data] == list(range(1, 21))  # Table I, then systems.json's order family
    assert data[8]["n"] == 4 and data[19]["n"] == 8 and data[19]["T"] == 1.0 and data[19]["u_max"] == 0.6
    assert data[7]["n"] == 6 and data[7]["T"] == 1.0 and data[7]["u_max"] == 0.6 and data[7]["n_samples"] == 11
    assert len(data[7]["sample_times"]) == 11


def test_methods_json_lists_registry():
    from formulations import REGISTRY

    code, out, _ = run("methods", "--json")
    assert code == 0 and [m["name"] for m in json.loads(out)] == sorted(REGISTRY)


def test_bare_command_prints_help_and_exit_2():
    code, out, err = run()
    assert code == 2 and "run-all" in out and "COMMAND" in out


def test_every_flag_has_help():
    from paamp_bench.cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    for name, cmd in sub.choices.items():
        for action in cmd._actions:
            if action.dest != "help":
                assert action.help, f"{name} {action.option_strings} has no help text"


@pytest.mark.parametrize("args,needle", [
    (["solve", "--system", "21"], "unknown system '21'"),
    (["solve", "--system", "x"], "unknown system 'x'"),
    (["solve", "--system", "8", "--method", "nope"], "unknown method 'nope'"),
    (["solve", "--system", "8", "--time-limit", "nan"], "--time-limit must be finite"),
    (["solve", "--system", "8", "--time-limit", "0"], "time_limit must be > 0"),
    (["solve", "--system", "8", "--time-limit", "-3"], "time_limit must be > 0"),
    (["solve", "--system", "8", "--x0", "inf", "0"], "--x0 must be finite"),
    (["solve", "--system", "8", "--x0", "12", "0"], "outside the domain"),
    (["solve", "--system", "8", "--lmax", "-1"], "sts option lmax must be a number > 0"),
    (["solve", "--system", "8", "--max-candidates", "0"], "--max-candidates must be a positive integer"),
    (["solve", "--system", "8", "--library", "/nonexistent.npz"], "library file not found"),
    (["decompose", "--system", "0"], "unknown system '0'"),
    (["decompose", "--system", "8"], "exists (a committed library?); pass --force"),
    (["decompose", "--system", "8", "--out", "/tmp"], "is a folder"),
    (["decompose", "--system", "8", "--out", "/nonexistent/dir/x.npz"], "does not exist"),
    (["decompose", "--system", "8", "--out", "lib.txt"], "ends in .npz"),
    (["decompose", "--system", "8", "--max-polytopes", "0"], "--max-polytopes must be a positive integer"),
    (["decompose", "--system", "8", "--method", "paper", "--max-polytopes", "5", "--out", "/tmp/paamp-budget.npz"],
     "method paper has no region budget"),
    (["decompose", "--system", "8", "--method", "iris", "--max-polytopes", "5", "--out", "/tmp"], "is a folder"),
    (["decompose", "--system", "8", "--coverage-target", "nan"], "--coverage-target must be in (0, 1]"),
    (["decompose", "--system", "8", "--coverage-target", "1.5"], "--coverage-target must be in (0, 1]"),
    (["run-all", "--quick", "--results", "/nonexistent/dir/records"], "does not exist"),
    (["run-all", "--grid", "nope"], "named grids: extended, paper, quick"),
    (["run-all", "--quick", "--time-limit", "-5"], "time limit (s) must be a positive number"),
    (["results", "--format", "parquet"], "needs --out"),
    (["frobnicate"], "invalid choice"),
])
def test_bad_input_one_line_exit_2(args, needle, capsys):
    code = main(args)
    err = capsys.readouterr().err
    assert code == 2
    assert needle in err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err


def test_certify_time_only_times_the_derivation_and_keeps_the_file(tmp_path):
    """`certify --time-only` derives and checks a library's certificate, stores the wall time in the
    facts file (certificate_seconds, the other facts kept) and leaves the library file byte for byte."""
    import shutil

    from paamp_bench.library import library_path, read_facts

    src = library_path(8, "first-25")
    lib = tmp_path / src.name
    shutil.copy(src, lib)
    shutil.copy(src.with_name(src.name.replace(".npz", ".facts.json")), tmp_path)
    before, facts_before = lib.read_bytes(), read_facts(lib)
    assert facts_before is not None and "certificate_seconds" not in facts_before
    assert main(["certify", "--system", "8", "--library", str(lib), "--time-only", "--workers", "1"]) == 0
    assert lib.read_bytes() == before
    facts = read_facts(lib)
    assert facts["certificate_seconds"] > 0
    assert {k: v for k, v in facts.items() if k != "certificate_seconds"} == facts_before
