"""Command line: python -m paamp_bench <command> ...

Exit codes: 0 success; 1 a regression found (`regress`) or a solve that did
not reach status solved (`solve`, so scripts can test it); 2 bad input (a
one-line message on stderr, never a traceback); 3 an unexpected internal error.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from .errors import InputError
from .systems import SYSTEMS, X0_DEFAULT, XF_DEFAULT, get_system, systems_table


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # argparse's own errors: one line, exit 2
        raise InputError(f"{self.prog}: {message}")


def _arg_type(fn):
    """argparse turns ValueError into 'invalid <fn> value'; keep our message instead."""
    def parse(text: str):
        try:
            return fn(text)
        except InputError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None
    parse.__name__ = fn.__name__
    return parse


def _finite_float(name: str):
    @_arg_type
    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise InputError(f"{name} must be a number, got {text!r}") from None
        if not math.isfinite(v):
            raise InputError(f"{name} must be finite, got {text}")
        return v
    return parse


def _positive_int(name: str):
    @_arg_type
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise InputError(f"{name} must be a positive integer, got {text!r}") from None
        if v < 1:
            raise InputError(f"{name} must be a positive integer, got {v}")
        return v
    return parse


@_arg_type
def _system_arg(text: str) -> int:
    return get_system(text).id


def _print_table(rows: list[dict]) -> None:
    import pandas as pd

    print(pd.DataFrame(rows).to_string(index=False))


# ---- commands --------------------------------------------------------------------------------
def cmd_systems(args) -> int:
    if args.json:
        print(json.dumps([s.to_json() for s in SYSTEMS.values()], indent=2))
    else:
        print("Table I: the eight systems (d torque samples at t_k = k T/(d-1))")
        _print_table(systems_table())
    return 0


def cmd_methods(args) -> int:
    from formulations import REGISTRY

    if args.json:
        print(json.dumps(sorted(REGISTRY)))
    else:
        if not REGISTRY:
            print("no methods registered")
        for name in sorted(REGISTRY):
            print(f"{name:20s} {REGISTRY[name].description}")
    return 0


def cmd_decompose(args) -> int:
    from .decompose import decompose
    from .library import default_library_path

    lib = decompose(args.system, args.method, args.seed, workers=args.workers, progress=None)
    out = Path(args.out) if args.out else default_library_path(args.system)
    lib.save(out)
    print(f"system {args.system}: {lib.m} certified polytopes ({args.method}, seed {args.seed}) "
          f"in {lib.meta['build_seconds']:.1f} s -> {out} (sha256 {lib.sha256[:16]})")
    return 0


def _load(args):
    from .library import default_library_path, load_library

    path = Path(args.library) if getattr(args, "library", None) else default_library_path(args.system)
    return load_library(path, args.system)


def cmd_library_stats(args) -> int:
    from .library import library_stats

    df = library_stats(_load(args), samples=args.samples)
    if args.json:
        print(df.to_json(orient="records", indent=2))
    else:
        print(df.T.to_string(header=False))
    return 0


def _options(args) -> dict:
    opts = {}
    for item in args.option or []:
        if "=" not in item:
            raise InputError(f"--option takes KEY=VALUE, got {item!r}")
        key, value = item.split("=", 1)
        try:
            opts[key] = json.loads(value)
        except json.JSONDecodeError:
            opts[key] = value
    if args.lmax is not None:
        opts["lmax"] = args.lmax
    if getattr(args, "precondition", False):
        opts["precondition"] = True
    if getattr(args, "no_prune", False):
        opts["prune"] = False
    if getattr(args, "max_segments", None) is not None:
        opts["max_segments"] = args.max_segments
    if getattr(args, "lmax_horizon", None) is not None:
        opts["max_horizon"] = args.lmax_horizon
    return opts


def cmd_solve(args) -> int:
    from formulations import Problem, get_method

    method = get_method(args.method)
    lib = _load(args)
    problem = Problem(lib, args.x0, args.xf, time_limit=args.time_limit, max_candidates=args.max_candidates,
                      options=_options(args))
    result = method.run(problem)
    if args.dense_check and result.omegas:
        v = result.verification
        result.settings["dense_check"] = {"dense_max_torque": v.get("dense_max_torque"),
                                          "exceeds_u_max_by": v.get("dense_excess")}
    if args.json:
        print(result.dumps())
    else:
        print(f"system {lib.system.id} method {result.method}: {result.status}")
        for key in ("k", "l", "lT", "t_solve_ms", "t_init_ms", "t_build_ms", "nodes", "lps"):
            val = getattr(result, key)
            if val is not None:
                print(f"  {key:11s} {val:.3f}" if isinstance(val, float) else f"  {key:11s} {val}")
        if result.sequence:
            print(f"  sequence    {result.sequence}")
            v = result.verification
            print(f"  verified    {v.get('ok')} (max sample |u| {v.get('max_sample_torque'):.4f}, "
                  f"dense |u| {v.get('dense_max_torque'):.4f}, u_max {lib.system.u_max})")
        if result.message:
            print(f"  note        {result.message}")
    return 0 if result.status == "solved" else 1


def cmd_run_all(args) -> int:
    from .runner import run_all_cli

    return run_all_cli(args)


def cmd_report(args) -> int:
    from .report import write_report

    path = write_report(Path(args.results), Path(args.out) if args.out else None, args.code_version)
    print(f"report written to {path}")
    return 0


def cmd_regress(args) -> int:
    from .runner import regress_cli

    return regress_cli(args)


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="python -m paamp_bench",
                description="PAAMP benchmark: polytope libraries, sequence-then-solve, MILPs, branch-and-bound.")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    s = sub.add_parser("systems", help="print Table I (the eight systems)")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_systems)

    s = sub.add_parser("methods", help="list the registered formulations")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_methods)

    s = sub.add_parser("decompose", help="build a system's certified polytope library")
    s.add_argument("--system", required=True, type=_system_arg)
    s.add_argument("--method", default="paper", choices=["paper", "certified-band"])
    s.add_argument("--seed", default=0, type=int)
    s.add_argument("--out", help="output .npz (default results/libraries/system-K.npz)")
    s.add_argument("--workers", type=_positive_int("--workers"), default=None)
    s.set_defaults(func=cmd_decompose)

    s = sub.add_parser("library-stats", help="statistics of a library")
    s.add_argument("--system", required=True, type=_system_arg)
    s.add_argument("--library")
    s.add_argument("--samples", type=_positive_int("--samples"), default=200_000)
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_library_stats)

    s = sub.add_parser("solve", help="solve one swing-up query and print the solution")
    s.add_argument("--system", required=True, type=_system_arg)
    s.add_argument("--method", default="sts")
    s.add_argument("--lmax", type=_finite_float("--lmax"), help="sts: heuristic l_max (default 9)")
    s.add_argument("--max-candidates", type=_positive_int("--max-candidates"))
    s.add_argument("--max-segments", type=_positive_int("--max-segments"))
    s.add_argument("--max-horizon", dest="lmax_horizon", type=_positive_int("--max-horizon"),
                   help="MILP/bnb: largest horizon l tried")
    s.add_argument("--precondition", action="store_true", help="sts: runtime pre-condition on partial walks")
    s.add_argument("--no-prune", action="store_true", help="sts: keep edges below the mean volume")
    s.add_argument("--time-limit", type=_finite_float("--time-limit"), default=60.0)
    s.add_argument("--x0", nargs=2, type=_finite_float("--x0"), default=list(X0_DEFAULT), metavar=("Q", "QD"))
    s.add_argument("--xf", nargs=2, type=_finite_float("--xf"), default=list(XF_DEFAULT), metavar=("Q", "QD"))
    s.add_argument("--library")
    s.add_argument("--option", action="append", metavar="KEY=VALUE", help="method option (repeatable)")
    s.add_argument("--dense-check", action="store_true", help="report the dense-time torque excess")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_solve)

    s = sub.add_parser("run-all", help="run the benchmark grid and write the report")
    _grid_args(s)
    s.set_defaults(func=cmd_run_all)

    s = sub.add_parser("report", help="write results/REPORT.md and plots from results/runs.csv")
    s.add_argument("--results", default="results/runs.csv")
    s.add_argument("--out")
    s.add_argument("--code-version", default="current",
                   help="current (default), latest, or a code-version hash: rows of other versions are ignored")
    s.set_defaults(func=cmd_report)

    s = sub.add_parser("regress", help="rerun the quick grid and compare with a baseline")
    s.add_argument("--baseline", default="results/baseline.csv")
    s.add_argument("--candidate", help="compare this CSV instead of running the grid")
    s.add_argument("--factor", type=_finite_float("--factor"), default=3.0)
    s.add_argument("--write-baseline", action="store_true")
    s.set_defaults(func=cmd_regress)
    return p


def _grid_args(s: argparse.ArgumentParser) -> None:
    s.add_argument("--quick", action="store_true", help="the small CI grid")
    s.add_argument("--config", help="a JSON grid of the same shape as runner.PAPER_GRID")
    s.add_argument("--systems", type=lambda t: [_system_arg(x) for x in t.split(",")])
    s.add_argument("--methods", type=lambda t: t.split(","))
    s.add_argument("--repeats", type=_positive_int("--repeats"))
    s.add_argument("--time-limit", type=_finite_float("--time-limit"))
    s.add_argument("--results", default="results/runs.csv")
    s.add_argument("--workers", type=_positive_int("--workers"), default=2,
                   help="cells run at once, one per core (default 2: this machine's cores)")
    s.add_argument("--scheduler", help="Dask scheduler address (optional dependency)")
    s.add_argument("--no-report", action="store_true")


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        return int(args.func(args) or 0)
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # output piped into head & co.
        return 0
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # pragma: no cover - the last line of defence
        print(f"internal error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 3


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
