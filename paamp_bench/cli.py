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


from .errors import InputError
from .systems import ALL_SYSTEMS, FAMILY_SYSTEMS, SYSTEMS, X0_DEFAULT, XF_DEFAULT, get_system, systems_table
from .decompose import DEFAULT_METHOD, METHODS as DECOMPOSE_METHODS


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
        print(json.dumps([s.to_json() for s in ALL_SYSTEMS.values()], indent=2))
    else:
        print("Table I: the eight systems (d torque samples at t_k = k T/(d-1))")
        _print_table(systems_table())
        if FAMILY_SYSTEMS:
            print("\nBeyond Table I (paamp_bench/systems.json; the Bezier-order family)")
            _print_table(systems_table(FAMILY_SYSTEMS))
    return 0


def cmd_methods(args) -> int:
    from formulations import REGISTRY

    if args.json:
        print(json.dumps([REGISTRY[name].schema_json() for name in sorted(REGISTRY)], indent=2))
        return 0
    print(methods_help())
    return 0


def methods_help() -> str:
    """Every registered method with its options (name, type, default, allowed values, help)."""
    from formulations import REGISTRY

    lines = []
    for name in sorted(REGISTRY):
        cls = REGISTRY[name]
        lines.append(f"{name}: {cls.description}")
        for o in cls.options:
            lines.append(f"    {o.name}={json.dumps(o.default)}  ({o.type}, {o.allowed()}) {o.help}")
    return "\n".join(lines)


def cmd_decompose(args) -> int:
    from .decompose import decompose, drop_uncertified, library_role, write_library_facts
    from .library import library_path

    role = library_role(args.method)
    if args.coverage_target is not None and not 0 < args.coverage_target <= 1:  # nan fails too
        raise InputError(f"--coverage-target must be in (0, 1], got {args.coverage_target}")
    if args.max_polytopes is not None or args.coverage_target is not None:
        # another budget of the method: its own role, never the committed default
        role = f"{'ellipsoid-band' if role == 'default' else role}-budget-{args.max_polytopes or 'default'}" + \
            ("" if args.coverage_target is None else f"-target-{round(100 * args.coverage_target)}")
    out = Path(args.out) if args.out else library_path(args.system, role)
    # every check before the build, which takes seconds to minutes
    if out.is_dir():
        raise InputError(f"--out {out}: is a folder; give a .npz file name")
    if out.suffix != ".npz":
        raise InputError(f"--out {out}: a library file ends in .npz")
    if not out.parent.is_dir():
        raise InputError(f"--out {out}: folder {out.parent} does not exist")
    if out.exists() and not args.force:
        raise InputError(f"--out {out}: exists (a committed library?); pass --force to replace it")
    lib = decompose(args.system, args.method, args.seed, workers=args.workers, progress=None,
                    max_polytopes=args.max_polytopes, coverage_target=args.coverage_target)
    times = _certified_times(lib)
    lib.certificate, lib.meta["certificate_seconds"] = _timed_certificate(lib, times, args.workers)
    lib = drop_uncertified(lib)
    lib.save(out)
    facts = write_library_facts(lib)
    dropped = len(lib.meta.get("uncertified_dropped", {}).get("polytopes", []))
    print(f"system {args.system}: {lib.m} certified polytopes ({args.method}, seed {args.seed}) "
          f"in {lib.meta['build_seconds']:.1f} s -> {out} (sha256 {lib.sha256[:16]}; facts {facts.name})"
          + (f"; {dropped} dropped whose certificate did not prove them" if dropped else ""))
    return 0


def _load(args):
    from .library import default_library_path, load_library

    path = Path(args.library) if getattr(args, "library", None) else default_library_path(args.system)
    return load_library(path, args.system)


def _certified_times(lib):
    """The times a library's certificate is derived at: its meta's `certified_times` (a continuous-time
    library, proved by its own band rows: what its continuous-time bound was built on), else the samples."""
    import numpy as np

    times = lib.meta.get("certified_times")
    return None if times is None else np.asarray(times, dtype=float)


def _timed_certificate(lib, times, workers):
    """The library's certificate (`certify.library_certificate`) and the wall seconds its derivation took:
    part of what a library costs to build, stored apart from `build_seconds` (the decomposition)."""
    import time

    from .certify import library_certificate

    t0 = time.perf_counter()
    certificate = library_certificate(lib, times, workers=workers, own_rows=times is not None)
    return certificate, round(time.perf_counter() - t0, 3)


def cmd_certify(args) -> int:
    from .library import default_library_path, load_library, read_facts, write_facts

    path = Path(args.library) if args.library else default_library_path(args.system)
    lib = load_library(path, args.system, verify=args.time_only)
    times = _certified_times(lib)
    stored = lib.certificate
    lib.certificate, seconds = _timed_certificate(lib, times, args.workers)
    if args.time_only:
        # the derivation is timed and checked, the stored certificate kept: the library file is not rewritten
        from .certificate import check_certificate

        derived = check_certificate(lib.certificate, lib.system, lib.A, lib.b, lib.row_start)
        lib.certificate = stored
        if derived.max() > lib.system.u_max + 1e-9:
            raise InputError(f"{path}: the derived certificate proves only max |u| = {derived.max():.9g} > "
                             f"u_max = {lib.system.u_max}")
    else:
        lib.meta["certificate_seconds"] = seconds
        lib.save(path)  # save re-checks it; A, b and row_start (the library's sha256) are unchanged
    facts = read_facts(path)
    if facts is not None:
        facts = dict(facts, certificate_seconds=seconds)
        if not args.time_only and "continuous_bound" in facts:  # a new certificate proves its own bound for all t
            from .decompose import continuous_facts

            facts["continuous_bound"] = continuous_facts(lib)
        write_facts(lib, facts)
    bound = lib.proven_bounds
    times = len(set(lib.certificate.cert_time.tolist()))
    print(f"{path}: {lib.m} polytopes certified at {times} times "
          f"({len(lib.certificate.cert_offset)} lines, {len(lib.certificate.cert_y_val)} multipliers) "
          f"in {seconds:.1f} s; proved max |u| = {bound.max():.9g} <= u_max = {lib.system.u_max}"
          + ("; library file kept as it was" if args.time_only else ""))
    return 0


def cmd_library_stats(args) -> int:
    from .library import library_stats

    lib = _load(args)
    if args.save:
        from .decompose import write_library_facts

        print(f"facts written to {write_library_facts(lib, samples=args.samples, audit=not args.keep_audit)}")
        return 0
    df = library_stats(lib, samples=args.samples)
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
    if getattr(args, "lmax", None) is not None:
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
    from .planner import Planner

    lib = _load(args)
    result = Planner(lib, args.method, _options(args)).plan(args.x0, args.xf, time_limit=args.time_limit,
                                                          max_candidates=args.max_candidates)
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


def cmd_replan(args) -> int:
    import numpy as np
    import pandas as pd

    from .planner import cold_and_warm
    from .queries import load_query_set

    lib = _load(args)
    kinds = args.kinds.split(",") if args.kinds else ["swing-up", "planted", "random"]
    queries = [q for q in load_query_set(args.system) if q["kind"] in kinds][:args.first]
    if not queries:
        raise InputError(f"system {args.system}: no query of kinds {kinds} in its query set")

    def show(row: dict) -> None:
        if not args.json:
            print(f"query {row['query']:3d} {row['kind']:9s} cold {row['status_cold']} l={row['l_cold']} "
                  f"k={row['k_cold']} {row['t_solve_ms_cold'] or 0:8.1f} ms | warm {row['status_warm']} "
                  f"l={row['l_warm']} k={row['k_warm']} {row['t_solve_ms_warm'] or 0:8.1f} ms"
                  f"{'' if row['same'] else '  ANSWERS DIFFER'}", flush=True)

    rows = cold_and_warm(lib, args.method, _options(args), queries, args.time_limit, progress=show)
    df = pd.DataFrame(rows)
    if args.json:
        print(df.to_json(orient="records", indent=1))
    else:
        cold, warm = np.median(df.t_solve_ms_cold.fillna(0)), np.median(df.t_solve_ms_warm.fillna(0))
        print(f"system {args.system} {args.method}: {len(df)} queries, {int(df.same.sum())} with the same answer; "
              f"median t_solve cold {cold:.1f} ms, warm {warm:.1f} ms (warm/cold {warm / cold:.2f})")
    return 0 if df.same.all() else 1


def cmd_direct(args) -> int:
    from .direct import shortest_direct_horizon, write_direct

    for sid in args.systems or sorted(SYSTEMS):
        system = get_system(sid)
        if args.save:
            print(f"system {sid}: written to {write_direct(system, starts=args.starts, max_l=args.max_segments)}")
            continue
        r = shortest_direct_horizon(system, max_l=args.max_segments, starts=args.starts, scale=args.scale)
        print(f"system {sid}: l = {r['l']} (lT = {r.get('lT')} s) at {args.scale:g} u_max, {r['seconds']} s")
    return 0


def cmd_subset(args) -> int:
    from .subsets import FAMILY_SIZES, write_subsets

    for sid in args.systems or sorted(SYSTEMS):
        for path in write_subsets(sid, args.sizes or FAMILY_SIZES, args.parent):
            print(f"system {sid}: {path}")
    return 0


def cmd_queries(args) -> int:
    from .queries import build_query_set, load_query_set, write_query_set

    for sid in args.systems or sorted(SYSTEMS):
        if args.check:
            qs = load_query_set(sid)
            print(f"system {sid}: {len(qs)} queries, every planted plan admissible on W_d")
            continue
        data = build_query_set(sid, args.seed)  # built once, written unless --dry-run
        path = None if args.dry_run else write_query_set(sid, args.seed, data=data)
        print(f"system {sid}: {len(data['queries'])} queries" + (f" -> {path}" if path else " (not written)"))
    return 0


def cmd_export(args) -> int:
    from .export import export_instance, export_set

    if args.set:
        methods = args.methods or ([args.method] if args.method else None)
        if not methods:
            raise InputError("export --set needs --methods (comma-separated) or --method")
        if any(m != "sts" for m in methods) and not (args.horizons or args.horizon):
            raise InputError("export --set with a MILP method needs --horizons L1,L2,... (or --horizon L)")
        index = export_set(Path(args.set), args.systems or ([args.system] if args.system else sorted(SYSTEMS)),
                           methods, args.horizons or ([args.horizon] if args.horizon else []), args.format,
                           args.kinds.split(",") if args.kinds else None, args.first, _options(args),
                           progress=lambda e: print(f"system {e['system']} query {e['query']} {e['method']}"
                                                    f"{'' if e.get('horizon') is None else ' l=' + str(e['horizon'])}"
                                                    f": {e['file'] or e['note']}", flush=True))
        written = sum(1 for e in index if e["file"])
        print(f"{written} instances ({len(index) - written} not written: sts found no plan) -> {args.set} "
              "(index.json, index.csv)")
        return 0
    if not (args.system and args.method and args.out):
        raise InputError("export needs --system, --method and --out (or --set DIR for a whole instance set)")
    manifest = export_instance(_load(args), args.method, args.horizon, args.x0, args.xf, args.format,
                               Path(args.out), _options(args))
    print(f"{manifest['kind']} of {manifest['method']} on system {args.system}, l = {manifest['horizon']}: "
          f"{manifest['rows']} rows x {manifest['columns']['total']} columns ({manifest['binaries']} binaries) "
          f"-> {manifest['file']} (+ .json manifest; known answer: {manifest['known_answer'] or 'not proved'})")
    return 0


def cmd_run_all(args) -> int:
    import time

    from .runner import expand, grid_status, load_grid, merge_cells, run_grid, status_text, tier_table

    if args.extended and (args.quick or args.grid != "paper"):
        raise InputError("--extended adds grids/extended.json to the main grid: it takes neither --quick nor --grid")
    names = ["quick"] if args.quick else [args.grid] + (["extended"] if args.extended else [])
    cells = merge_cells(*(expand(load_grid(n), args.systems, args.methods, args.repeats, args.time_limit)
                          for n in names))
    location = _records(args)
    if args.plan:
        print(status_text(grid_status(cells, location), location))
        return 0
    t0 = time.perf_counter()
    counts = run_grid(cells, location, workers=args.workers, scheduler=args.scheduler, fresh=args.fresh)
    print(f"run-all: {counts['ran']} cells run, {counts['skipped']} already in {location} with the current "
          f"code, library and solver" + (f", {counts['by_others']} run by another runner" if counts["by_others"]
                                         else "") + f" ({time.perf_counter() - t0:.0f} s)")
    if not args.no_report:
        from .report import write_report

        from .records import ROOT

        if location.resolve() == (ROOT / "results" / "records").resolve():
            _write_goal_sets(location)
        print(f"report written to {write_report(location, tiers=tier_table(location))}")
    return 0


def _write_goal_sets(location: Path) -> None:
    """The swing-up plans' goal sets (`reachable.py`), stored for the report from the current records."""
    from .library import default_library_path, load_library
    from .reachable import write_goal_sets
    from .records import Results

    frame = Results.load(location).current().frame
    paths = write_goal_sets(frame, lambda sid: load_library(default_library_path(sid), sid))
    print(f"goal sets of {len(paths)} swing-up plans written to results/reference/")


def cmd_report(args) -> int:
    from .report import write_report
    from .runner import tier_table

    location = _records(args)
    # the tiers' completeness is the runner's to say (the report reads records and what it is given)
    tiers = tier_table(location) if location.is_dir() else None
    path = write_report(location, Path(args.out) if args.out else None,
                        update_readme=False if args.no_readme else None, tiers=tiers)
    print(f"report written to {path}")
    return 0


def cmd_regress(args) -> int:
    import tempfile

    from .records import Results
    from .regress import compare
    from .runner import expand, load_grid, run_grid

    if args.factor <= 1:
        raise InputError(f"--factor must be > 1, got {args.factor}")
    from .runner import RESULTS

    baseline_path = Path(args.baseline) if args.baseline else RESULTS / "baseline.csv"
    if not args.write_baseline:
        baseline = Results.load(baseline_path).frame  # a bad baseline fails before any run
    if args.candidate:
        candidate = Results.load(args.candidate).frame
    else:
        work = Path(tempfile.mkdtemp(prefix="paamp-regress-")) / "records"
        run_grid(expand(load_grid("quick")), work, workers=1)
        candidate = Results.load(work).frame
    if args.write_baseline:
        Results(candidate).export(baseline_path, "csv")
        print(f"baseline written to {baseline_path} ({len(candidate)} records)")
        return 0
    bad = compare(baseline, candidate, args.factor)
    print(f"calibration LP: baseline {baseline['calibration_ms'].median():.4f} ms, this run "
          f"{candidate['calibration_ms'].median():.4f} ms; factor {args.factor:g}")
    if len(bad):
        print("REGRESSIONS:")
        print(bad.to_string(index=False))
        return 1
    print(f"no regression in {candidate['key'].nunique()} cells")
    return 0


def _records(args) -> Path:
    """--results, or the repository's results/records wherever the command is run from."""
    from .runner import DEFAULT_RECORDS

    return Path(args.results) if args.results else DEFAULT_RECORDS


def cmd_results(args) -> int:
    from .records import Results

    if args.prune:
        return _prune(_records(args), args.replaced_only)
    if args.format == "parquet" and not args.out:
        raise InputError("--format parquet needs --out FILE")
    results = Results.load(_records(args))
    if not args.all:
        results = results.current()
    if args.out:
        out = Path(args.out)
        if out.is_dir() or not out.parent.is_dir():
            raise InputError(f"--out {out}: give a file name in an existing folder")
    text = results.export(args.out, args.format)
    if text is not None:
        sys.stdout.write(text)
    else:
        print(f"{len(results)} records written to {args.out}", file=sys.stderr)
    return 0


def _prune(folder: Path, replaced_only: bool = False) -> int:
    """Delete a records folder's superseded record files (older code or library, or a newer record of the
    same cell and repeat): what the report, regress and the runner never read again. replaced_only: only
    those a current record of the same cell and repeat replaces (the rest still inform `run-all --plan`)."""
    from .records import superseded_files

    if not folder.is_dir():
        raise InputError(f"--prune {folder}: give a records folder")
    stale, current = superseded_files(folder, replaced_only)
    for path in stale:
        path.unlink()
    print(f"{len(stale)} superseded records removed from {folder}, {current} current ones kept"
          + (" (a git checkout keeps the removed ones in its history)" if stale else ""), file=sys.stderr)
    return 0


class _Help(argparse.RawDescriptionHelpFormatter):
    """Each flag's default beside its help (unless the help states it, or there is none); descriptions as written."""

    def _get_help_string(self, action):
        text = action.help or ""
        if "default" in text or action.default in (None, False, argparse.SUPPRESS) or not action.option_strings:
            return text
        return f"{text} (default: {action.default})"


def _query_args(s: argparse.ArgumentParser) -> None:
    """The query (x0, xf) and the library, as solve and export take them."""
    s.add_argument("--x0", nargs=2, type=_finite_float("--x0"), default=list(X0_DEFAULT), metavar=("Q", "QD"),
                   help="start state (rad, rad/s)")
    s.add_argument("--xf", nargs=2, type=_finite_float("--xf"), default=list(XF_DEFAULT), metavar=("Q", "QD"),
                   help="goal state (rad, rad/s)")
    s.add_argument("--library", help="library .npz (default: results/libraries/system-K.npz)")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="python -m paamp_bench", formatter_class=_Help,
                description="PAAMP benchmark: polytope libraries, sequence-then-solve, MILPs, branch-and-bound.",
                epilog="Exit codes: 0 ok; 1 solve not solved, or regress found a regression; 2 bad input; "
                       "3 internal error. `python -m paamp_bench COMMAND --help` for each command.")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    def command(name: str, text: str, func, **kw) -> argparse.ArgumentParser:
        s = sub.add_parser(name, help=text, description=text, formatter_class=_Help, **kw)
        s.set_defaults(func=func)
        return s

    s = command("systems", "print Table I (the eight systems)", cmd_systems)
    s.add_argument("--json", action="store_true", help="JSON: the `system` objects of the solution JSON")

    s = command("methods", "list the registered methods with their options", cmd_methods)
    s.add_argument("--json", action="store_true", help="JSON: name, description, solver, option schemas")

    s = command("decompose", "build a system's certified polytope library (and its facts file)", cmd_decompose)
    s.add_argument("--system", required=True, type=_system_arg, help="system id: Table I (1-8) or systems.json (9-20, the Bezier-order family)")
    s.add_argument("--method", default=DEFAULT_METHOD, choices=list(DECOMPOSE_METHODS), help="decomposition")
    s.add_argument("--seed", default=0, type=int, help="random seed (the build is deterministic given it)")
    s.add_argument("--out", help=f"output .npz (default: the method's committed file: results/libraries/"
                                 f"system-K.npz for {DEFAULT_METHOD}, system-K-continuous.npz for "
                                 "continuous-band, else system-K-METHOD.npz)")
    s.add_argument("--force", action="store_true", help="replace an existing library file")
    s.add_argument("--workers", type=_positive_int("--workers"), default=None,
                   help="processes (default: all cores)")
    s.add_argument("--max-polytopes", type=_positive_int("--max-polytopes"), default=None,
                   help="region budget of iris, ellipsoid-band and continuous-band (default: theirs, 60-200); "
                        "the file is then system-K-METHOD-budget-N.npz unless --out names one")
    s.add_argument("--coverage-target", type=float, default=None,
                   help="seed-pool coverage at which iris, ellipsoid-band and continuous-band stop (default 0.95 of "
                        "W_d, 0.98 near x0 and xf; 1: grow until the budget); adds -target-PERCENT to the file name")

    s = command("certify", "derive and store a library's soundness certificate (re-checked on every load)",
                cmd_certify)
    s.add_argument("--system", type=int, required=True, help="system id: Table I (1-8) or systems.json (9-20, the Bezier-order family)")
    s.add_argument("--library", help="library .npz, rewritten in place (default: results/libraries/system-K.npz)")
    s.add_argument("--workers", type=int, default=None, help="processes (default: all cores)")
    s.add_argument("--time-only", action="store_true",
                   help="derive and check the certificate and store its wall time in the facts file "
                        "(certificate_seconds), but keep the library file as it is")

    s = command("library-stats", "statistics of a library: size, rows, coverage of W_d, boundary sets",
                cmd_library_stats)
    s.add_argument("--system", required=True, type=_system_arg, help="system id: Table I (1-8) or systems.json (9-20, the Bezier-order family)")
    s.add_argument("--library", help="library .npz (default: results/libraries/system-K.npz)")
    s.add_argument("--samples", type=_positive_int("--samples"), default=200_000,
                   help="uniform domain-box points for the coverage estimate")
    s.add_argument("--json", action="store_true", help="JSON instead of a table")
    s.add_argument("--save", action="store_true",
                   help="write the library's facts file (statistics, coverage of the reference samples, X_0/X_f "
                        "polygons, the exact torque audit) that the report reads")
    s.add_argument("--keep-audit", action="store_true",
                   help="with --save: keep the stored torque audit of this same library (it takes a minute or two)")

    s = command("solve", "solve one query and print the solution (exit 1 unless solved)", cmd_solve,
                epilog="Method options (--option KEY=VALUE, JSON values):\n" + methods_help())
    s.add_argument("--system", required=True, type=_system_arg, help="system id: Table I (1-8) or systems.json (9-20, the Bezier-order family)")
    s.add_argument("--method", default="sts", help="a registered method (see `methods`)")
    s.add_argument("--lmax", type=_finite_float("--lmax"), help="sts: heuristic l_max (same as --option lmax=)")
    s.add_argument("--max-candidates", type=_positive_int("--max-candidates"),
                   help="sts: stop after this many candidate sequences")
    s.add_argument("--max-segments", type=_positive_int("--max-segments"),
                   help="sts: longest walk in segments (--option max_segments=)")
    s.add_argument("--max-horizon", dest="lmax_horizon", type=_positive_int("--max-horizon"),
                   help="MILPs, bnb: largest horizon l tried, in segments (--option max_horizon=)")
    s.add_argument("--precondition", action="store_true", help="sts: runtime pre-condition on partial walks")
    s.add_argument("--no-prune", action="store_true", help="sts: keep edges below the mean volume")
    s.add_argument("--time-limit", type=_finite_float("--time-limit"), default=60.0,
                   help="seconds of solve time (the MILPs' budget for t_solve)")
    _query_args(s)
    s.add_argument("--option", action="append", metavar="KEY=VALUE",
                   help="method option, value in JSON (true, 9, \"log\"); repeatable")
    s.add_argument("--dense-check", action="store_true", help="report the torque excess between the samples")
    s.add_argument("--json", action="store_true", help="print the solution JSON (docs/formats.md)")

    s = command("direct", "the shortest swing-up found directly on W_d, without a library (SLSQP multi-start)",
                cmd_direct)
    s.add_argument("--systems", type=lambda t: [_system_arg(x) for x in t.split(",")],
                   help="systems, comma-separated (default: all eight)")
    s.add_argument("--starts", type=_positive_int("--starts"), default=30, help="random starts per horizon")
    s.add_argument("--max-segments", type=_positive_int("--max-segments"), default=12, help="largest l tried")
    s.add_argument("--scale", type=_finite_float("--scale"), default=1.0,
                   help="torque limit as a fraction of u_max (ignored with --save, which stores 1 and 0.9)")
    s.add_argument("--save", action="store_true",
                   help="store the result for 1.0 and 0.9 u_max in results/reference/ (the report reads it)")

    s = command("subset", "write the nested sub-libraries of the library-size family: the first M polytopes "
                          "of a library (role first-M), certificate kept", cmd_subset)
    s.add_argument("--systems", type=lambda t: [_system_arg(x) for x in t.split(",")],
                   help="systems, comma-separated (default: all eight)")
    s.add_argument("--sizes", type=lambda t: [_positive_int("--sizes")(x) for x in t.split(",")],
                   default=None, help="sizes M, comma-separated (default 25,50,100,150)")
    s.add_argument("--parent", default="default", help="the library role to cut (default: default)")

    s = command("queries", "write (or check) each system's committed query set: the swing-up, planted queries "
                           "with a known plan on W_d, random pairs", cmd_queries)
    s.add_argument("--systems", type=lambda t: [_system_arg(x) for x in t.split(",")],
                   help="systems, comma-separated (default: all eight)")
    s.add_argument("--seed", default=0, type=int, help="random seed (the set is deterministic given it)")
    s.add_argument("--check", action="store_true", help="load the committed sets and re-check every planted plan")
    s.add_argument("--dry-run", action="store_true", help="build the sets but write nothing")

    s = command("replan", "answer a system's query set twice, by a cold planner (each query alone) and a warm "
                          "one (one planner keeps what it learns), and compare (exit 1 if an answer differs)",
                cmd_replan, epilog="Method options (--option KEY=VALUE, JSON values):\n" + methods_help())
    s.add_argument("--system", required=True, type=_system_arg, help="system id: Table I (1-8) or systems.json (9-20, the Bezier-order family)")
    s.add_argument("--library", help="library .npz (default: results/libraries/system-K.npz)")
    s.add_argument("--method", default="sts", help="a registered method (see `methods`)")
    s.add_argument("--option", action="append", metavar="KEY=VALUE",
                   help="method option, value in JSON; repeatable (sts learns only with learn=true)")
    s.add_argument("--kinds", help="query kinds, comma-separated: swing-up, planted, random (default: all)")
    s.add_argument("--first", type=_positive_int("--first"), help="only the first N queries of those kinds")
    s.add_argument("--time-limit", type=_finite_float("--time-limit"), default=10.0, help="seconds per query")
    s.add_argument("--json", action="store_true", help="one JSON row per query instead of lines")

    s = command("export", "write the exact model a method solves (MPS or LP) with a JSON manifest; with --set, "
                          "a whole instance collection over the query sets", cmd_export)
    s.add_argument("--system", type=_system_arg, help="system id: Table I (1-8) or systems.json (9-20, the Bezier-order family)")
    s.add_argument("--method", help="a builder MILP (bigm-highs, hull-scip, ...) or sts")
    s.add_argument("--horizon", type=_positive_int("--horizon"), help="segments l (MILPs; sts uses its plan's)")
    s.add_argument("--format", default="mps", choices=["mps", "lp"], help="file format")
    s.add_argument("--out", help="output file (the format's suffix is added if missing)")
    s.add_argument("--set", metavar="DIR", help="write an instance set into DIR: every system (--systems), query "
                                               "of its query set (--kinds, --first), method (--methods) and "
                                               "horizon (--horizons), with index.json and index.csv")
    s.add_argument("--systems", type=lambda t: [_system_arg(x) for x in t.split(",")],
                   help="with --set: systems, comma-separated (default: all eight)")
    s.add_argument("--methods", type=lambda t: t.split(","), help="with --set: methods, comma-separated")
    s.add_argument("--horizons", type=lambda t: [int(x) for x in t.split(",")],
                   help="with --set: horizons of the MILP instances, comma-separated")
    s.add_argument("--kinds", help="with --set: query kinds, comma-separated (default: all)")
    s.add_argument("--first", type=_positive_int("--first"), help="with --set: the first N queries of those kinds")
    _query_args(s)
    s.add_argument("--option", action="append", metavar="KEY=VALUE", help="method option (JSON value); repeatable")

    s = command("run-all", "run the benchmark grid into result records, then write the report", cmd_run_all)
    s.add_argument("--grid", default="paper",
                   help="a grid name (grids/NAME.json: paper, quick) or a JSON grid file")
    s.add_argument("--quick", action="store_true", help="the small CI grid (same as --grid quick)")
    s.add_argument("--extended", action="store_true",
                   help="the main grid and grids/extended.json: every other backend, variant, library and "
                        "ablation, and more repeats (hours; resumable, and made for --scheduler)")
    s.add_argument("--systems", type=lambda t: [_system_arg(x) for x in t.split(",")],
                   help="only these systems, comma-separated (e.g. 3,8)")
    s.add_argument("--methods", type=lambda t: t.split(","), help="only these methods, comma-separated")
    s.add_argument("--repeats", type=_positive_int("--repeats"), help="repeats per cell (default: the grid's)")
    s.add_argument("--time-limit", type=_finite_float("--time-limit"),
                   help="seconds per cell, for every cell (default: the grid's); part of each cell's key")
    s.add_argument("--results", help="results folder, one JSON record per (cell, repeat) (default: results/records)")
    s.add_argument("--fresh", action="store_true",
                   help="re-measure every cell, replacing records of the same code (default: reuse them)")
    s.add_argument("--workers", type=_positive_int("--workers"), default=2,
                   help="cells run at once, one per core")
    s.add_argument("--scheduler", help="Dask scheduler address (optional dependency paamp-bench[dask])")
    s.add_argument("--no-report", action="store_true", help="do not write the report afterwards")
    s.add_argument("--plan", action="store_true",
                   help="run nothing: per method, the cells with a current record, those pending re-measure "
                        "(code, library or solver changed) and those never measured, with worker-minutes")

    s = command("report", "write REPORT.md and plots from the current records (and README's results section)",
                cmd_report)
    s.add_argument("--results", help="results folder or exported file (default: results/records)")
    s.add_argument("--out", help="report path (default: REPORT.md beside the results folder)")
    s.add_argument("--no-readme", action="store_true", help="leave README.md alone")

    s = command("regress", "run the quick grid (or read --candidate) and compare it with a baseline", cmd_regress)
    s.add_argument("--baseline", help="baseline: exported records or a folder (default: results/baseline.csv)")
    s.add_argument("--candidate", help="compare these records (folder or export) instead of running the grid")
    s.add_argument("--factor", type=_finite_float("--factor"), default=3.0,
                   help="allowed growth of the calibration-normalised median solve time")
    s.add_argument("--write-baseline", action="store_true", help="write the candidate as the new baseline")

    s = command("results", "export the result records as one table", cmd_results)
    s.add_argument("--results", help="results folder or exported file (default: results/records)")
    s.add_argument("--format", default="csv", choices=["csv", "json", "parquet"],
                   help="parquet needs paamp-bench[parquet]")
    s.add_argument("--out", help="output file (default: standard output; required for parquet)")
    s.add_argument("--all", action="store_true",
                   help="every record, also those of older code or libraries (default: current ones only)")
    s.add_argument("--prune", action="store_true",
                   help="delete the superseded record files of --results instead (older code or library, or "
                        "replaced by a newer record of the same cell and repeat); export nothing")
    s.add_argument("--replaced-only", action="store_true",
                   help="with --prune: delete only the records a current one of the same cell and repeat replaces, "
                        "and keep those of cells not re-measured yet (run-all --plan estimates from them)")
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        if not getattr(args, "func", None):
            parser.print_help()
            return 2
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
