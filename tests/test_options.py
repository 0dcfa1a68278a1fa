"""Every method's options: a typed schema, parsed strictly, refused with exit 2 when ill-typed."""

import json

import pytest

from formulations import REGISTRY
from paamp_bench.cli import main


def _bad_values(option):
    """Values of the wrong type or out of range for this option (all JSON, as --option takes them)."""
    if option.type == "bool":
        return ['"no"', '"off"', "1", "0", "null", "2"]
    if option.type == "str":  # a free string (a command line) has no ill-typed string value
        return ["3", "true"] + (['"bogus-choice"'] if option.choices else [])
    bad = ['"3"', "true", "null", "[1]"]
    if option.type == "int":
        bad.append("1.5")
    if option.minimum is not None:
        bad.append(json.dumps(option.minimum - 1))
        if option.exclusive_minimum:
            bad.append(json.dumps(option.minimum))
    return bad


CASES = [(name, o, v) for name, cls in sorted(REGISTRY.items()) for o in cls.options for v in _bad_values(o)]


@pytest.mark.parametrize("method,option,value", CASES, ids=[f"{m}-{o.name}={v}" for m, o, v in CASES])
def test_ill_typed_option_is_exit_2_naming_it(method, option, value, capsys):
    code = main(["solve", "--system", "8", "--method", method, "--option", f"{option.name}={value}"])
    err = capsys.readouterr().err
    assert code == 2, err
    assert option.name in err and option.allowed() in err and len(err.strip().splitlines()) == 1


def test_every_method_declares_typed_defaults_that_parse():
    for name, cls in REGISTRY.items():
        resolved = cls.resolve_options({})
        assert list(resolved) == [o.name for o in cls.options]
        for o in cls.options:
            assert o.parse(o.default, name) == o.default and isinstance(o.help, str) and o.help


def test_normalisation_makes_one_key():
    sts = REGISTRY["sts"]
    assert sts.resolve_options({"lmax": 9}) == sts.resolve_options({"lmax": 9.0}) == sts.resolve_options({})
    assert sts.resolve_options({"max_segments": 12.0})["max_segments"] == 12
    assert isinstance(sts.resolve_options({"max_segments": 12.0})["max_segments"], int)


def test_unknown_option_and_cross_checks(capsys):
    assert main(["solve", "--system", "8", "--method", "bnb", "--option", "lmax=9"]) == 2
    assert "unknown bnb option" in capsys.readouterr().err
    assert main(["solve", "--system", "8", "--method", "bnb", "--option", "graph=false"]) == 2
    assert "distance=true needs graph=true" in capsys.readouterr().err
    assert main(["solve", "--system", "8", "--option", "lmax=0.5"]) == 2  # lmax < lmin
    assert "must be >= lmin" in capsys.readouterr().err


def test_a_bad_grid_option_fails_before_any_cell_runs(tmp_path, capsys):
    grid = tmp_path / "grid.json"
    grid.write_text(json.dumps({"cells": [{"method": "bnb", "systems": [3], "options": {"relax": "off"}}]}))
    assert main(["run-all", "--grid", str(grid), "--results", str(tmp_path / "records"), "--no-report"]) == 2
    assert "relax" in capsys.readouterr().err and not (tmp_path / "records").exists()


def test_methods_json_shows_the_schemas(capsys):
    assert main(["methods", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert [d["name"] for d in data] == sorted(REGISTRY)
    bnb = next(d for d in data if d["name"] == "bnb")
    assert {o["name"]: (o["type"], o["default"]) for o in bnb["options"]}["relax"] == ("bool", False)
    with pytest.raises(SystemExit) as exc:
        main(["solve", "--help"])
    assert exc.value.code == 0
    assert "support_rows=true" in capsys.readouterr().out
