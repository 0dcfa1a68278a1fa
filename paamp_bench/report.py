"""The report: result records + stored library facts -> REPORT.md (captioned tables) and PNG plots.

A pure function of what is stored: the current records of a results location (their
code files and library hashes are those on disk now) and each library's facts file,
written at decompose time. It imports no builder, graph, solver or decomposition: it
solves nothing. One row per cell key; times are the median over its repeats with
their interquartile range, and every aggregate counts an unsolved repeat (timeout,
error, killed, not found, infeasible) at its time limit. The shifted geometric mean
uses a 1 ms shift (our solves take milliseconds).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd

from .coverage import read_ceiling, read_direct
from .errors import InputError
from .fsutil import atomic_write
from .library import library_path, read_facts
from .reachable import read_goal_set
from .records import ROOT, STATUS_MEANING, Results, summarise
from .systems import FAMILY_SYSTEMS, SYSTEMS, X0_DEFAULT, XF_DEFAULT, get_system, order_family

SHIFT_MS = 1.0
# The question a method answers is each record's `track` ("first plan" or "minimal horizon"), declared
# on the method's class; no table ranks methods of different tracks together.
FIRST_PLAN, MINIMAL = "first plan", "minimal horizon"
# The paper's Table II (system, l_max) -> (t_solve ms, k, lT s) and Table III (l_max = 1).
PAPER_TABLE_II = {
    (1, 9): (454.718, 498, 3), (1, 300): (22.038, 23, 3), (2, 9): (147.198, 262, 2.5), (2, 300): (15.346, 27, 2.5),
    (3, 9): (6.433, 9, 4), (3, 300): (3.636, 5, 4), (4, 9): (17.322, 50, 4), (4, 300): (2.614, 6, 4),
    (5, 9): (10.838, 9, 3), (5, 300): (5.013, 2, 3), (6, 9): (2.598, 2, 2.5), (6, 300): (2.829, 2, 2.5),
    (7, 9): (0.961, 1, 4), (7, 300): (1.302, 1, 5), (8, 9): (0.743, 1, 3), (8, 300): (1.333, 1, 5),
}
PAPER_TABLE_III = {(1, 1): (6096.54, 6501), (1, 9): (454.718, 498), (3, 1): (20.379, 24), (3, 9): (6.433, 9),
                   (5, 1): (247.375, 153), (5, 9): (10.833, 9)}


# sts's learning switches: a cell with any of them on is an ablation (its own table), not the paper's sts
LEARNING_RULES = ("learn", "generalise", "separate")


# ---- one row per cell ------------------------------------------------------------------------
def cell_table(frame: pd.DataFrame) -> pd.DataFrame:
    """summarise() plus the columns the tables select on, all read from the records themselves."""
    cells = summarise(frame)
    if cells.empty:
        return cells
    cells["variant_label"] = cells["variant"].map(
        lambda v: ",".join(f"{k}={v[k]}" for k in sorted(v)) if v else "default")
    cells["lmax"] = cells["options"].map(lambda o: o.get("lmax"))
    cells["precondition"] = cells["options"].map(lambda o: bool(o.get("precondition", False)))
    cells["track"] = cells["track"].fillna("").astype(str) if "track" in cells else ""
    cells["solved"] = (cells["status"] == "solved").fillna(False).to_numpy(dtype=bool)
    # a query-set cell (cold or warm) answers a query of a committed set: the replanning table's, never
    # merged into the paper's swing-up tables
    cells["in_set"] = cells["query_set"].fillna("").astype(str) != ""
    cells["per_horizon_ms"] = cells["per_horizon"].map(
        lambda hs: " ".join(f"{h.get('t_solve_ms', 0.0):.1f}" for h in hs) if isinstance(hs, list) else "")
    for col in ("rows", "cols", "binaries"):
        cells[col] = cells["model_size"].map(lambda d, c=col: d.get(c) if isinstance(d, dict) else None)
    cells["label"] = cells.apply(method_label, axis=1)
    return cells


def method_label(r) -> str:
    if r.method == "sts":
        return f"sts(lmax={r.lmax:g}{',pre' if r.precondition else ''})"
    return r.method


def _fmt(x, digits: int = 3) -> str:
    if x is None or (isinstance(x, float) and not np.isfinite(x)) or x is pd.NA:
        return ""
    if digits == 0:
        return str(int(round(float(x))))
    return f"{float(x):.{digits}f}"


def _time(r, digits: int = 1) -> str:
    """Median [q1, q3] of the effective time in ms (an unsolved repeat counts at its limit)."""
    if r.repeats > 1:
        return f"{_fmt(r.t_eff_ms, digits)} [{_fmt(r.t_q1_ms, digits)}, {_fmt(r.t_q3_ms, digits)}]"
    return _fmt(r.t_eff_ms, digits)


def _md(df: pd.DataFrame) -> str:
    return df.to_markdown(index=False) if len(df) else "_no rows_"


def _section(title: str, note: str, table: pd.DataFrame) -> list[str]:
    """A report section: heading, one explanatory paragraph, the table."""
    return [f"## {title}\n", *([note + "\n"] if note else []), _md(table), ""]


def _default(cells: pd.DataFrame) -> pd.DataFrame:
    return cells[cells.library_role == "default"]


# ---- the tables ---------------------------------------------------------------------------------
def library_facts(role: str = "default") -> dict[int, dict | None]:
    return {sid: read_facts(library_path(sid, role)) for sid in SYSTEMS}


def table_systems(facts: dict[int, dict | None]) -> pd.DataFrame:
    rows = []
    for sid, s in SYSTEMS.items():
        st = (facts.get(sid) or {}).get("stats", {})
        direct = read_direct(sid) or {}
        row = {"W #": sid, "n": s.n, "T (s)": s.T, "u_max (Nm)": s.u_max, "d": s.d,
               "m (polytopes)": st.get("m", "facts missing"), "build (s)": st.get("build_seconds")}
        for key, label in (("scale_1", "direct-search l"), ("scale_0.9", "direct-search l at 0.9 u_max")):
            row[label] = (direct.get(key) or {}).get("l", "")
        ceiling = read_ceiling(sid) or {}
        row["W_d within u_max for all t (grid)"] = _fmt(ceiling.get("share_all"), 4)
        rows.append(row)
    return pd.DataFrame(rows)


def _pair_of(system_id: int) -> int:
    """The id naming a system's Bezier-order family: the smallest id sharing its (T, u_max, d)."""
    return min(s.id for s in order_family(get_system(int(system_id))))


def table_order_family() -> pd.DataFrame:
    """The Bezier-order family's libraries (stored facts): per system of `systems.json` with a library, its
    (T, u_max) pair's Table-I system, n, m, rows, held-out coverage of W_d and near x0/xf, build and
    certificate seconds; systems without a library yet say so."""
    rows = []
    for sid, s in FAMILY_SYSTEMS.items():
        f = read_facts(library_path(sid)) if library_path(sid).is_file() else None
        row = {"W #": sid, "pair of": _pair_of(sid), "n": s.n, "T (s)": s.T, "u_max (Nm)": s.u_max}
        if f is None:
            row.update({"m": f"no library yet (decompose --system {sid})", "rows (median)": "", "coverage": "",
                        "near x0": "", "near xf": "", "build (s)": "", "certificate (s)": "", "workers": ""})
        else:
            st, cov = f.get("stats", {}), f.get("coverage") or {}
            row.update({"m": st.get("m"), "rows (median)": st.get("rows_median"),
                        "coverage": _fmt(cov.get("coverage_of_W_d"), 3),
                        "near x0": _fmt(cov.get("coverage_near_x0"), 3), "near xf": _fmt(cov.get("coverage_near_xf"), 3),
                        "build (s)": _fmt(st.get("build_seconds"), 0),
                        "certificate (s)": _fmt(f.get("certificate_seconds"), 0),
                        "workers": _build_workers(library_path(sid))})
        rows.append(row)
    return pd.DataFrame(rows)


def _build_workers(path) -> int | str:
    """The worker processes a library's build ran on (its stored meta), or "" if it does not say."""
    with np.load(path, allow_pickle=False) as data:
        meta = json.loads(str(data["meta"][()])) if "meta" in data.files else {}
    return meta.get("workers", "")


def table_library_stats(facts_by_role: dict[str, dict[int, dict | None]]) -> pd.DataFrame:
    cols = ["m", "rows_median", "cheb_radius_median", "coverage_of_W_d", "coverage_se", "x0_polytopes",
            "xf_polytopes", "max_certificate", "u_max", "build_seconds"]
    rows = []
    for role, facts in facts_by_role.items():
        for sid, f in facts.items():
            st = (f or {}).get("stats")
            row = {"W #": sid, "library": role, "method": (st or {}).get("method", "")}
            row.update({c: (round(st[c], 4) if isinstance(st.get(c), float) else st.get(c)) for c in cols} if st
                       else {"m": "facts missing: run library-stats --save"})
            cov = (f or {}).get("coverage")
            if cov:  # the held-out reference samples (coverage.py) replace the box-sampled estimate
                row["coverage_of_W_d"] = round(cov["coverage_of_W_d"], 4)
                row["coverage_se"] = round(cov["coverage_of_W_d_se"], 4)
                row["near x0"] = round(cov["coverage_near_x0"], 4)
                row["near xf"] = round(cov["coverage_near_xf"], 4)
            audit = (f or {}).get("torque_audit")
            if audit:
                bar = "\\|"  # a literal | inside a Markdown table cell
                row.update({f"exact max {bar}u{bar}/u_max at samples":
                                round(audit["exact_sample_worst"] / st["u_max"], 5),
                            f"exact max {bar}u{bar}/u_max, {audit['dense_points_per_segment']} times":
                                round(audit["exact_dense_worst_ratio"], 4),
                            "polytopes over u_max between samples":
                                f"{audit['polytopes_over_limit_dense']} of {audit['m']}"})
            cont = (f or {}).get("continuous_bound")
            if cont:
                row[f"proved max {bar}u{bar}/u_max for all t"] = round(cont["proved_max_ratio"], 4)
            rows.append(row)
    return pd.DataFrame(rows)


def _layer_label(layer: dict) -> str:
    if layer["upto"] is None:
        return f"> {layer['above']:g}"
    return f"<= {layer['upto']:g}" if layer["above"] == 0 else f"{layer['above']:g}-{layer['upto']:g}"


def table_coverage_layers(facts_by_role: dict[str, dict[int, dict | None]]) -> pd.DataFrame:
    """Per system and library: the covered share of each peak-torque layer of the reference sample of
    W_d (`coverage.coverage_by_torque`), in %, with each layer's share of W_d in the header row's system
    line (the sample, not the library, fixes it)."""
    rows = []
    for sid in SYSTEMS:
        shares = None
        for role, facts in facts_by_role.items():
            layers = ((facts.get(sid) or {}).get("coverage") or {}).get("by_torque")
            if not layers:
                continue
            if shares is None:
                shares = {"W #": sid, "library": "share of W_d"}
                shares.update({_layer_label(x): _fmt(100 * x["share"], 3) for x in layers})
                rows.append(shares)
            row = {"W #": sid, "library": role}
            row.update({_layer_label(x): "" if x["covered"] is None else _fmt(100 * x["covered"], 3) for x in layers})
            rows.append(row)
    return pd.DataFrame(rows)


def _sts_with(c: pd.DataFrame, allowed: set[str]) -> pd.Series:
    """sts cells whose options differ from the defaults in `allowed` keys only: the paper's tables read
    sts as the paper configures it (l_max, the pre-condition), never a cell of a scaling family
    (max_segments) or any other variant."""
    within = np.array([isinstance(v, dict) and set(v) <= allowed for v in c.variant], dtype=bool)
    return (c.method == "sts").to_numpy(dtype=bool) & within


PAPER_STS_OPTIONS = {"lmax", "precondition"}


def table_ii(cells: pd.DataFrame) -> pd.DataFrame:
    c = _default(cells)
    sts = c[_sts_with(c, PAPER_STS_OPTIONS) & ~c.precondition & c.lmax.isin([9.0, 300.0])]
    rows = []
    for _, r in sts.sort_values(["system", "lmax"]).iterrows():
        p = PAPER_TABLE_II.get((int(r.system), int(r.lmax)), (np.nan, np.nan, np.nan))
        rows.append({"W #": int(r.system), "l_max": int(r.lmax), "status": r.status,
                     "t_solve (ms) [IQR]": _time(r, 3), "k": _fmt(r.k, 0), "lT (s)": _fmt(r.lT, 1),
                     "1 LP (ms)": _fmt(r.t_lp_ms), "t_init (ms)": _fmt(r.t_init_ms, 1),
                     "paper t_solve": p[0], "paper k": p[1], "paper lT": p[2],
                     "below paper": "yes" if r.solved and r.t_eff_ms < p[0] else "no"})
    return pd.DataFrame(rows)


def table_iii(cells: pd.DataFrame) -> pd.DataFrame:
    c = _default(cells)
    sts = c[_sts_with(c, PAPER_STS_OPTIONS) & ~c.precondition & c.lmax.isin([1.0, 9.0]) & c.system.isin([1, 3, 5])]
    rows = []
    for _, r in sts.sort_values(["system", "lmax"]).iterrows():
        p = PAPER_TABLE_III.get((int(r.system), int(r.lmax)), (np.nan, np.nan))
        rows.append({"W #": int(r.system), "l_max": int(r.lmax), "status": r.status,
                     "t_solve (ms) [IQR]": _time(r, 3), "k": _fmt(r.k, 0), "lT (s)": _fmt(r.lT, 1),
                     "paper t_solve": p[0], "paper k": p[1]})
    return pd.DataFrame(rows)


def table_precondition(cells: pd.DataFrame) -> pd.DataFrame:
    c = _default(cells)
    sts = c[_sts_with(c, PAPER_STS_OPTIONS) & c.lmax.isin([9.0, 300.0])]
    rows = []
    for (sid, lmax), grp in sts.groupby(["system", "lmax"]):
        row = {"W #": int(sid), "l_max": int(lmax)}
        for pre, label in ((False, "paper"), (True, "pre-condition")):
            r = grp[grp.precondition == pre]
            if len(r):
                r = r.iloc[0]
                row.update({f"{label}: status": r.status, f"{label}: k": _fmt(r.k, 0),
                            f"{label}: t_solve (ms)": _time(r, 3), f"{label}: lT": _fmt(r.lT, 1)})
        rows.append(row)
    return pd.DataFrame(rows)


def formulation_cells(cells: pd.DataFrame) -> pd.DataFrame:
    """The default library, every method at its default options, sts in the paper's configuration (l_max 9)."""
    c = _default(cells)
    sts = (c.method == "sts") & (c.variant_label == "default")
    other = (c.method != "sts") & (c.variant_label == "default") & ~c.method.str.startswith("gdp-")
    return c[sts | other]


def shifted_geomean(ms: pd.Series) -> float:
    return float(np.exp(np.mean(np.log(ms.astype(float) + SHIFT_MS))) - SHIFT_MS)


def table_formulations(cells: pd.DataFrame) -> tuple[pd.DataFrame, pd.DataFrame]:
    f = formulation_cells(cells)
    if f.empty:
        return f, f
    rows = []
    for _, r in f.sort_values(["system", "label"]).iterrows():
        rows.append({"W #": int(r.system), "track": r.track, "method": r.label, "status": r.status,
                     "l": _fmt(r.l, 0),
                     "lT (s)": _fmt(r.lT, 1), "t_solve (ms) [IQR]": _time(r),
                     "per horizon (ms)": r.per_horizon_ms if r.method != "sts" else "",
                     "nodes": _fmt(r.nodes, 0), "LPs": _fmt(r.lps, 0),
                     "rows x cols (binaries)": f"{_fmt(r.rows, 0)} x {_fmt(r.cols, 0)} ({_fmt(r.binaries, 0)})"
                     if pd.notna(r.binaries) else "", "build (ms)": _fmt(r.t_build_ms, 1)})
    detail = pd.DataFrame(rows)
    return detail, _ranked([(label, grp) for label, grp in f.groupby("label")], "cells")


def _ranked(groups, unit: str) -> pd.DataFrame:
    """(label, cells) groups ranked by the shifted geometric mean of t_eff within each track: solved,
    count, the mean and the ratio to the fastest of the same track (tracks are never ranked together)."""
    rows = [{"track": grp.track.iloc[0], "method": label, "solved": int(grp.solved.sum()), unit: len(grp),
             "shifted geomean t_solve (ms)": shifted_geomean(grp.t_eff_ms)} for label, grp in groups]
    if not rows:
        return pd.DataFrame()
    out = pd.DataFrame(rows).sort_values(["track", "shifted geomean t_solve (ms)"])
    best = out.groupby("track")["shifted geomean t_solve (ms)"].transform("min")
    out["ratio to fastest in track"] = (out["shifted geomean t_solve (ms)"] / best).map(lambda x: f"{x:.1f}")
    # a mean over fewer instances than the rest of its track is not comparable: say so beside it
    most = out.groupby("track")[unit].transform("max")
    out["note"] = np.where(out[unit] < most, f"fewer {unit} than its track: not comparable", "")
    out["shifted geomean t_solve (ms)"] = out["shifted geomean t_solve (ms)"].map(lambda x: f"{x:.2f}")
    return out


def table_query_sets(cells: pd.DataFrame) -> pd.DataFrame:
    """Every method configuration answered cold on the query sets, all systems together, ranked within
    its track: queries solved, and the shifted geometric mean of t_eff over every query of every set."""
    qs = cells[cells.in_set & (cells.planner == "cold")]
    groups = [(f"{label} [{variant}] @{role}" if role != "default" else f"{label} [{variant}]", grp)
              for (label, variant, role), grp in qs.groupby(["label", "variant_label", "library_role"])]
    return _ranked(groups, "queries")


def table_horizons(cells: pd.DataFrame) -> pd.DataFrame:
    """Minimal horizon: the minimal-horizon methods' proved l (columns `proved`) against the l each
    first-plan method found (columns `found`)."""
    rows = []
    for sid, grp in formulation_cells(cells).groupby("system"):
        row = {"W #": int(sid)}
        for _, r in grp.sort_values(["track", "label"], ascending=[False, True]).iterrows():
            row[f"{r.label} ({'found' if r.track == FIRST_PLAN else 'proved'})"] = _fmt(r.l, 0) if r.solved else r.status
        rows.append(row)
    return pd.DataFrame(rows)


def table_decompositions(cells: pd.DataFrame) -> pd.DataFrame:
    """Per system and library role: the library's stored facts (size, rows, coverage, proved and exact
    torque bounds, build time, and apart from it the certificate's derivation) beside what it gives on the same query: sts (l_max 9) and bnb's proved
    minimal horizon, and the direct-search horizon found without any library."""
    rows = []
    sel = cells[((cells.method == "sts") & (cells.variant_label == "default"))
                | ((cells.method == "bnb") & (cells.variant_label == "default"))]
    facts = {role: library_facts(role) for role in sorted(set(sel.library_role))}
    for (sid, role), grp in sel.groupby(["system", "library_role"]):
        f = facts[role].get(int(sid)) or {}
        st, cov, audit = f.get("stats", {}), f.get("coverage", {}), f.get("torque_audit", {})
        u = SYSTEMS[int(sid)].u_max
        row = {"W #": int(sid), "library": role, "method": st.get("method", ""), "m": st.get("m", "facts missing"),
               "rows (median)": st.get("rows_median", ""),
               "coverage": _fmt(cov.get("coverage_of_W_d")), "near x0": _fmt(cov.get("coverage_near_x0")),
               "near xf": _fmt(cov.get("coverage_near_xf")),
               "proved max |u|/u_max at samples": _fmt(st["max_certificate"] / u, 5) if "max_certificate" in st else "",
               "exact max |u|/u_max, dense": _fmt(audit.get("exact_dense_worst_ratio"), 4),
               "proved max |u|/u_max, all t": _fmt(f.get("continuous_bound", {}).get("proved_max_ratio"), 4),
               "build (s)": _fmt(st.get("build_seconds"), 0),
               "certificate (s)": _fmt(f["certificate_seconds"], 0) if "certificate_seconds" in f else "not timed",
               "direct-search l": ((read_direct(int(sid)) or {}).get("scale_1") or {}).get("l", "")}
        for _, r in grp.iterrows():
            tag = r.method
            row.update({f"{tag} status": r.status, f"{tag} l": _fmt(r.l, 0), f"{tag} t_solve (ms)": _time(r)})
            if tag == "sts":
                row["sts k"] = _fmt(r.k, 0)
        rows.append(row)
    return pd.DataFrame(rows).rename(columns=lambda c: c.replace("|", "\\|"))


def table_uncut(facts: dict[int, dict | None]) -> pd.DataFrame:
    """Per system: the stored audit of the paper's polytopes before the band cut (`uncut_audit` facts)."""
    rows = []
    for sid, f in sorted(facts.items()):
        a = (f or {}).get("uncut_audit")
        if not a:
            continue
        rows.append({"W #": sid, "polytopes": a["polytopes"], "unsound": a["unsound_polytopes"],
                     "exact max |u|/u_max (max)": _fmt(a["worst_ratio_max"], 3),
                     "exact max |u|/u_max (median)": _fmt(a["worst_ratio_median"], 3),
                     "violating volume (mean)": _fmt(a["violating_volume_mean"], 4),
                     "violating volume (max)": _fmt(a["violating_volume_max"], 4)})
    return pd.DataFrame(rows).rename(columns=lambda c: c.replace("|", "\\|"))


def table_bnb_rules(cells: pd.DataFrame) -> pd.DataFrame:
    c = _default(cells)
    fixed = np.array([isinstance(v, dict) and "min_horizon" in v for v in c.variant], dtype=bool)
    sel = c[(c.method == "bnb").to_numpy(dtype=bool) & ~fixed]  # fixed horizons belong to the scaling family
    sel = sel[sel.system.isin(sel[sel.variant_label != "default"].system.unique())]
    rows = []
    for _, r in sel.sort_values(["system", "variant_label"]).iterrows():
        rows.append({"W #": int(r.system), "rules changed": r.variant_label, "status": r.status,
                     "l": _fmt(r.l, 0), "t_solve (ms)": _time(r), "nodes": _fmt(r.nodes, 0), "LPs": _fmt(r.lps, 0)})
    return pd.DataFrame(rows)


def table_sts_learning(cells: pd.DataFrame) -> pd.DataFrame:
    """sts with conflict learning (`learn`, `generalise`, `separate`, alone or together) against the same cell
    without any, same library, query and l_max: LP-checked candidates k, every LP solved (conflict LPs included),
    t_solve, nogoods learned, walks pruned at extension and complete candidates skipped."""
    c = _default(cells)
    sts = c[_sts_with(c, PAPER_STS_OPTIONS | set(LEARNING_RULES)) & ~c.precondition]
    # astype(bool): on no rows, map gives an object Series, which pandas would take as column labels
    learn = sts.options.map(lambda o: any(bool(o.get(r)) for r in LEARNING_RULES)).astype(bool)
    rules_of = sts.options.map(lambda o: ",".join(r for r in LEARNING_RULES if o.get(r)))
    rows = []
    for _, on in sts[learn].sort_values(["system", "lmax", "variant_label"]).iterrows():
        off = sts[(sts.system == on.system) & (sts.lmax == on.lmax) & ~learn]
        if not len(off):
            continue
        off = off.iloc[0]
        st = on.settings.get("search_stats", {}) if isinstance(on.settings, dict) else {}
        rows.append({"W #": int(on.system), "l_max": _fmt(on.lmax, 0), "rules": rules_of[on.name],
                     "status": on.status, "same plan": "yes" if on.sequence == off.sequence else "no",
                     "k off": _fmt(off.k, 0), "k on": _fmt(on.k, 0), "LPs off": _fmt(off.lps, 0),
                     "LPs on": _fmt(on.lps, 0), "LPs off/on": _fmt(off.lps / on.lps, 2) if on.lps else "",
                     "t_solve off (ms)": _time(off), "t_solve on (ms)": _time(on),
                     "t off/on": _fmt(off.t_eff_ms / on.t_eff_ms, 2) if on.t_eff_ms else "",
                     "nogoods": st.get("nogoods", ""), "middle": st.get("nogoods_middle", ""),
                     "walks pruned": st.get("walks_pruned", ""), "candidates skipped": st.get("candidates_skipped", ""),
                     "lines": st.get("separating_lines", ""), "pairs ruled out": st.get("separated", "")})
    return pd.DataFrame(rows)


def table_replanning(cells: pd.DataFrame) -> pd.DataFrame:
    """Per system, library and method configuration: its query set answered cold (each query alone on a
    fresh planner) and warm (the set in order through one planner). Answers compared per query (status,
    l, sequence); medians of the effective time (t_solve if solved, else the time limit) over the
    queries both answered, and of k and LPs; the warm/cold ratio of the medians."""
    qs = cells[cells.in_set]
    rows = []
    for (system, role, method, variant, _), g in qs.groupby(["system", "library_role", "method",
                                                               "variant_label", "query_set"], sort=True):
        cold, warm = g[g.planner == "cold"].set_index("position"), g[g.planner == "warm"].set_index("position")
        both = cold.index.intersection(warm.index)
        if not len(both):
            continue
        c, w = cold.loc[both], warm.loc[both]
        same = [(a.status, a.l, list(a.sequence)) == (b.status, b.l, list(b.sequence))
                for (_, a), (_, b) in zip(c.iterrows(), w.iterrows())]
        recalled = [r.settings.get("search_stats", {}).get("nogoods_recalled", 0) if isinstance(r.settings, dict)
                    else 0 for _, r in w.iterrows()]
        tc, tw = float(np.median(c.t_eff_ms)), float(np.median(w.t_eff_ms))
        rows.append({"W #": int(system), "library": role, "method": method, "options": variant,
                     "queries": len(both), "solved cold": int(c.solved.sum()), "solved warm": int(w.solved.sum()),
                     "same answer": f"{sum(same)}/{len(same)}",
                     "median t cold (ms)": _fmt(tc, 1), "median t warm (ms)": _fmt(tw, 1),
                     "warm/cold": _fmt(tw / tc, 2) if tc else "",
                     "median k cold": _fmt(np.median(c.k.astype(float)), 0) if c.k.notna().any() else "",
                     "median k warm": _fmt(np.median(w.k.astype(float)), 0) if w.k.notna().any() else "",
                     "LPs cold": _fmt(c.lps.astype(float).sum(), 0), "LPs warm": _fmt(w.lps.astype(float).sum(), 0),
                     "nogoods recalled (median)": _fmt(np.median(recalled), 0)})
    return pd.DataFrame(rows)


def table_first_plan_length(cells: pd.DataFrame) -> pd.DataFrame:
    """Per system and first-plan method: on the queries of its set that the method (cold, default options)
    and bnb (cold) both answer, how long the first plan is against bnb's proved minimal horizon l*: queries
    where l = l*, the mean and largest excess l - l* (the price of the first-plan track's question)."""
    qs = cells[cells.in_set & (cells.planner == "cold") & (cells.variant_label == "default")]
    rows = []
    for (sid, role, _), g in qs.groupby(["system", "library_role", "query_set"]):
        bnb = g[(g.method == "bnb") & g.solved].set_index("position")
        for method in sorted(set(g[g.track == FIRST_PLAN].method)):
            first = g[(g.method == method) & g.solved].set_index("position")
            both = first.index.intersection(bnb.index)
            if not len(both):
                continue
            excess = first.loc[both, "l"].astype(int) - bnb.loc[both, "l"].astype(int)
            rows.append({"W #": int(sid), "library": role, "method": method, "queries both solved": len(both),
                         "l = proved l*": int((excess == 0).sum()), "mean l - l*": _fmt(excess.mean(), 2),
                         "max l - l*": int(excess.max()), "below l* (must be 0)": int((excess < 0).sum())})
    return pd.DataFrame(rows)


def table_direct(cells: pd.DataFrame) -> pd.DataFrame:
    """Direct transcription on the swing-up and over each query set: the l it found, its time to that plan,
    and the success rate of its starts at that l (each start is one SLSQP run from a random initial plan)."""
    d = cells[(cells.method == "direct") & (cells.planner.fillna("cold") == "cold")]
    rows = []
    for (sid, in_set), g in d.groupby(["system", "in_set"]):
        stats = [r.settings.get("search_stats", {}) if isinstance(r.settings, dict) else {} for r in g.itertuples()]
        rates = [st["success_rate"] for st in stats if "success_rate" in st]
        solved = g[g.solved]
        rows.append({"W #": int(sid), "queries": "query set" if in_set else "swing-up", "cells": len(g),
                     "solved": len(solved), "l found": _fmt(solved.l.median(), 1) if len(solved) else "",
                     "median t_solve (ms)": _fmt(g.t_eff_ms.median(), 1),
                     "median success rate of starts": _fmt(float(np.median(rates)), 2) if rates else ""})
    return pd.DataFrame(rows)


PEERS = ("gcs-gcsopt-milp", "gcs-gcsopt", "gcs-drake")


def table_peers(cells: pd.DataFrame) -> pd.DataFrame:
    """The graphs of convex sets beside bnb, the fastest MILP of the minimal-horizon track and direct
    transcription, on the swing-up and the default library: per system and method its answer, the
    relaxations' lower bound on l (gcs), t_solve and t_build apart, and the graph of the last horizon."""
    c = _default(cells)
    c = c[c.variant_label == "default"]
    rows = []
    for sid, g in c.groupby("system"):
        exact = g[(g.track == "minimal horizon") & ~g.method.isin(("bnb",) + PEERS) & g.solved]
        picks = [("bnb", g[g.method == "bnb"])]
        if len(exact):
            picks.append(("best MILP here", exact.loc[[exact.t_eff_ms.idxmin()]]))
        picks += [(m, g[g.method == m]) for m in PEERS + ("direct",)]
        for what, sel in picks:
            if not len(sel):
                continue
            r = sel.iloc[0]
            stats = r.settings.get("search_stats", {}) if isinstance(r.settings, dict) else {}
            size = r.model_size if isinstance(r.model_size, dict) else {}
            rows.append({"W #": int(sid), "method": r.method if what == r.method else f"{what}: {r.method}",
                         "track": r.track, "status": r.status, "l": _fmt(r.l, 0) if r.solved else "",
                         "lower bound on l": stats.get("lower_bound", "") if r.method in PEERS[1:] else "",
                         "t_solve (ms)": _time(r), "t_build (ms)": _fmt(r.t_build_ms, 1),
                         "graph (vertices / edges)": f"{size['vertices']} / {size['edges']}"
                         if "vertices" in size else "",
                         "horizons L tried": " ".join(f"{h['l']}:{h['status']}" for h in r.per_horizon)
                         if r.method in PEERS and isinstance(r.per_horizon, list) else ""})
    return pd.DataFrame(rows)


# ---- scaling families ---------------------------------------------------------------------------
def _library_m(system_id: int, role: str) -> int | None:
    """The number of polytopes of a committed library, from its file's metadata (a stored fact)."""
    import json

    path = library_path(system_id, role)
    if not path.is_file():
        return None
    with np.load(path, allow_pickle=False) as data:
        return int(json.loads(str(data["meta"])).get("m"))


# the library-size family's members besides the default library: its first M polytopes, and a larger
# region budget of its method (`decompose --max-polytopes M`) with that library's first M
LIBRARY_SIZE_ROLES = r"^(?:ellipsoid-band-budget-\d+(?:-target-\d+)?-)?first-\d+$|^ellipsoid-band-budget-\d+(?:-target-\d+)?$"


# the methods that answer for plans of at most L segments, in one model or tree of L segment layers (sts:
# its walk search, walks of at most L segments): their size is the bound L, not a fixed horizon
LAYER_METHODS = ("bnb-any", "layered-any-highs", "layered-min-highs", "gcs-drake", "gcs-gcsopt", "gcs-gcsopt-milp",
                 "sts")
# the option that holds L where it is not max_horizon: sts's longest walk
LAYER_OPTION = {"sts": "max_segments"}


def family_cells(cells: pd.DataFrame) -> pd.DataFrame:
    """The swing-up cells of the three scaling families, with `family` (library size | horizon | layers) and `size`:
    library size: a method at its default options on the default library's method at budget M (m its
    polytope count): the nested sub-libraries first-M of the default library, the default library itself,
    and the larger budgets ellipsoid-band-budget-M with their first-M, for the methods run on a sub-library;
    horizon: a method with min_horizon = max_horizon = l (one fixed horizon), on the default library;
    layers: a method of `LAYER_METHODS` at max_horizon = L (sts: max_segments = L) and no other option changed,
    on the default library."""
    c = cells[~cells.in_set]
    sub = c.library_role.str.match(LIBRARY_SIZE_ROLES)
    on_sub = set(c[sub].method)
    m_fam = c[(sub | (c.library_role == "default")) & (c.variant_label == "default") & c.method.isin(on_sub)].copy()
    m_fam["size"] = [_library_m(int(r.system), r.library_role) for r in m_fam.itertuples()]
    m_fam["family"] = "library size m"

    def fixed(o) -> int | None:
        return o.get("min_horizon") if o.get("min_horizon", 1) > 1 and o.get("min_horizon") == o.get("max_horizon") \
            else None

    l_fam = _default(c).copy()
    l_fam["size"] = l_fam.options.map(fixed)
    only_horizons = np.array([set(v) <= {"min_horizon", "max_horizon"} for v in l_fam.variant], dtype=bool)
    l_fam = l_fam[l_fam["size"].notna().to_numpy(dtype=bool) & only_horizons]
    l_fam["family"] = "horizon l"
    L_fam = _default(c)
    L_fam = L_fam[L_fam.method.isin(LAYER_METHODS)].copy()
    layer_key = [LAYER_OPTION.get(m, "max_horizon") for m in L_fam.method]
    only_layers = np.array([set(v) <= {k} for v, k in zip(L_fam.variant, layer_key)], dtype=bool)
    L_fam["size"] = [o.get(k) for o, k in zip(L_fam.options, layer_key)]
    L_fam = L_fam[only_layers]
    L_fam["family"] = "layers L"
    n_fam = _order_family(c)
    for fam in (m_fam, l_fam, L_fam):
        fam["group"] = fam.system.astype(int)
    out = pd.concat([m_fam, l_fam, L_fam, n_fam], ignore_index=True)
    # an answer (a plan, or a proof that there is none) is timed by its t_solve; a timeout is censored at
    # its limit; errors and searches that ended without an answer (not_found) are left out
    out = out[out["size"].notna() & out.status.isin(["solved", "infeasible", "timeout"])].copy()
    out["censored"] = out.status == "timeout"
    out["t_family_ms"] = np.where(out.censored, out.t_eff_ms, out.t_solve_ms.astype(float))
    # a system (an order family's (T, u_max) pair) seen at one size only says nothing about the growth
    sizes = out.groupby(["family", "method", "group"])["size"].transform("nunique")
    return out[sizes >= 2]


def _order_family(c: pd.DataFrame) -> pd.DataFrame:
    """The Bezier-order family: a method at its default options on the default library of every system of
    an order family (`systems.order_family`: Table I's and `systems.json`'s systems sharing (T, u_max, d)),
    for the methods run on a system beyond Table I; size n, group the family (its first Table-I id)."""
    d = _default(c)
    d = d[d.variant_label == "default"]
    on_family = set(d[~d.system.isin(SYSTEMS)].method)
    out = d[d.method.isin(on_family)].copy()
    out["size"] = [get_system(int(sid)).n for sid in out.system]
    out["group"] = [_pair_of(sid) for sid in out.system]
    out["family"] = "Bezier order n"
    return out


def table_scaling(cells: pd.DataFrame) -> pd.DataFrame:
    """Per family and method: the fitted exponent (library size, log-log) or rate (horizon, semi-log) of
    t_solve, with its 95 % bootstrap interval, from the censored fit of `paamp_bench.scaling`."""
    from .scaling import growth_fit

    f = family_cells(cells)
    rows = []
    for (family, method), grp in f.groupby(["family", "method"]):
        log_size = family.startswith(("library", "Bezier"))
        fit = growth_fit(grp.t_family_ms + SHIFT_MS, grp["size"], grp.group, grp.censored, log_size)
        what = {"library size m": "exponent: t ~ m^b", "Bezier order n": "exponent: t ~ n^b",
                "layers L": "rate: t ~ e^(b L)"}.get(family, "rate: t ~ e^(b l)")
        sizes = sorted(int(x) for x in grp["size"].unique())
        rows.append({"family": family, "method": method, "fit": what,
                     "b [95 % interval]": f"{fit.beta:.2f} [{fit.low:.2f}, {fit.high:.2f}]" if fit.ok else
                     "not identified", "per-step factor": "" if log_size or not fit.ok else f"{np.exp(fit.beta):.2f}",
                     "sizes": ", ".join(map(str, sizes)), "cells": fit.cells, "censored": fit.censored,
                     "systems": fit.systems if family != "Bezier order n" else f"{fit.systems} (T, u_max) pairs"})
    return pd.DataFrame(rows)


def table_support_rows(cells: pd.DataFrame) -> pd.DataFrame:
    """Big-M with its aggregated support rows (default) beside the textbook big-M, same backend."""
    c = _default(cells)
    sel = c[c.method.str.startswith("bigm-") & c.variant_label.isin(["default", "support_rows=False"])]
    ablated = sel[sel.variant_label != "default"].set_index(["system", "method"]).index
    sel = sel[sel.set_index(["system", "method"]).index.isin(ablated)]
    rows = []
    for _, r in sel.sort_values(["system", "method", "variant_label"]).iterrows():
        rows.append({"W #": int(r.system), "method": r.method,
                     "support rows": "off (textbook)" if r.variant_label != "default" else "on (default)",
                     "status": r.status, "l": _fmt(r.l, 0), "t_solve (ms)": _time(r),
                     "per horizon (ms)": r.per_horizon_ms, "nodes": _fmt(r.nodes, 0), "rows": _fmt(r.rows, 0)})
    return pd.DataFrame(rows)


def table_reference(cells: pd.DataFrame) -> pd.DataFrame:
    """The Pyomo GDP references beside the direct builder's model of the same form, same backend."""
    c = _default(cells)
    c = c[c.variant_label == "default"]
    rows = []
    for _, r in c[c.method.str.startswith("gdp-")].sort_values(["system", "method"]).iterrows():
        twin = r.method.removeprefix("gdp-")
        d = c[(c.system == r.system) & (c.method == twin)]
        rows.append({"W #": int(r.system), "method": r.method, "status": r.status, "l": _fmt(r.l, 0),
                     "t_solve (ms)": _time(r), "build (ms)": _fmt(r.t_build_ms, 1),
                     "per horizon (ms)": r.per_horizon_ms, "builder twin": twin,
                     "twin status": d.status.iloc[0] if len(d) else "",
                     "twin l": _fmt(d.l.iloc[0], 0) if len(d) else "",
                     "twin t_solve (ms)": _time(d.iloc[0]) if len(d) else ""})
    return pd.DataFrame(rows)


def table_effort(cells: pd.DataFrame) -> pd.DataFrame:
    """The minimum-effort objective at the minimal horizon, beside the effort of the feasibility plan."""
    c = _default(cells)
    rows = []
    for _, r in c[c.variant_label == "objective=effort"].sort_values(["system", "method"]).iterrows():
        feas = c[(c.system == r.system) & (c.method == r.method) & (c.variant_label == "default")]
        rows.append({"W #": int(r.system), "method": r.method, "status": r.status, "l": _fmt(r.l, 0),
                     "min effort": _fmt(r.objective),
                     "proved": "no" if "not proved" in str(r.message) else ("yes" if r.solved else ""),
                     "feasibility plan's effort": _fmt(feas.plan_effort.iloc[0]) if len(feas) else "",
                     "t_solve (ms)": _time(r),
                     "feasibility t_solve (ms)": _time(feas.iloc[0]) if len(feas) else ""})
    return pd.DataFrame(rows)


def tables(cells: pd.DataFrame) -> dict[str, pd.DataFrame]:
    """Every table of the report, by name: what REPORT.md and README's section are written from. The
    query-set cells go to the replanning table only; every other table is of the swing-up cells."""
    swing_up = cells[~cells.in_set]  # every system's, the order family's beyond Table I included
    cells = cells[cells.system.isin(SYSTEMS)]  # every other table is of Table I's systems
    every, cells = cells, cells[~cells.in_set]
    detail, summary = table_formulations(cells)
    return {"ii": table_ii(cells), "iii": table_iii(cells), "precondition": table_precondition(cells),
            "formulations": summary, "formulations_detail": detail, "horizons": table_horizons(cells),
            "support_rows": table_support_rows(cells), "reference": table_reference(cells),
            "effort": table_effort(cells), "bnb_rules": table_bnb_rules(cells),
            "sts_learning": table_sts_learning(cells), "replanning": table_replanning(every),
            "query_sets": table_query_sets(every), "first_plan_length": table_first_plan_length(every),
            "decompositions": table_decompositions(cells), "scaling": table_scaling(swing_up),
            "direct": table_direct(every), "peers": table_peers(cells),
            "coverage_layers": table_coverage_layers({role: library_facts(role) for role in LIBRARY_ROLES}),
            "order_family": table_order_family()}


# The report's table sections in order: (table name in tables(), heading, one explanatory paragraph).
SECTIONS = (
    ("ii", "Table II: sequence-then-solve (paper Algorithm 1), ours beside the paper's",
     "t_solve covers candidate pops and LP checks until the first admissible sequence (paper Table II); `1 LP` "
     "is the median time of that sequence's LP alone, timed in the same run; t_init (G_full and walk generator) "
     "is reported apart."),
    ("iii", "Table III: the heuristic's effect (l_max 1 vs 9)", ""),
    ("precondition", "The runtime pre-condition (paper Sec. IV-A), beside the paper's configuration", ""),
    ("formulations", "Formulations on the same libraries",
     f"Shifted geometric mean over the systems with a {SHIFT_MS:g} ms shift; an unsolved cell counts at its time "
     "limit. sts is the paper's configuration (l_max 9). Methods are ranked within their track only (each "
     "record states its method's track): `first plan` answers with any admissible plan (sts: the first walk in "
     "its heuristic's order; bnb-any: the first plan depth-first; layered-any-highs: the first incumbent of the "
     "layered MILP; direct: transcription on W_d without the library), `minimal horizon` with a plan of the "
     "fewest segments, proved (the MILP sweeps and bnb by exhausting the shorter horizons, layered-min-highs by "
     "a zero gap)."),
    ("horizons", "Horizons: proved minimal l (the minimal-horizon track) against the l each first-plan method found",
     ""),
    ("support_rows", "Big-M: what the support rows earn",
     "Default big-M carries the rows sum_i lo_i(d) z_si <= d.omega_s <= sum_i hi_i(d) z_si for d in "
     "[I; H(0); H(T)] (see `paamp_bench/builder.py`); `off` is the textbook big-M, same per-row M, same backend."),
    ("reference", "The Pyomo GDP references beside the direct builder",
     "The same problem written readably (a Disjunct per segment and polytope, gdp.bigm / gdp.hull, HiGHS via "
     "appsi); its build (Pyomo model and transformation) is apart from t_solve. The twin is the direct builder's "
     "model of the same form in highspy (big-M with its support rows)."),
    ("effort", "Minimum effort at the minimal horizon",
     "objective=effort: min sum |c_{k+1} - c_k| (an upper bound on the integral of |qdd|), solved after the "
     "horizon sweep's feasibility solves; t_solve includes both. The last columns are the same method's "
     "feasibility run."),
    ("sts_learning", "Sequence-then-solve: what conflict learning earns",
     "`learn`: a nogood from each infeasible candidate (its shortest infeasible prefix from x0, else suffix to "
     "xf, each proved by its own LP's Farkas ray with a margin of 1e-4; `formulations/conflicts.py`), and no walk "
     "containing one is generated or checked; `generalise`: each also tried without its boundary rows (a nogood "
     "for every query); `separate`: from the Farkas ray of every infeasible candidate's own LP (no LP of its "
     "own), at each junction, the line that rules out every next (previous) polytope whose start (end) polygon "
     "lies beyond it, and with `learn` the line of each conflict window's ray too (`lines` that ruled out "
     "something new, `pairs ruled out`: (sequence, polytope) pairs they exclude). k counts LP-checked "
     "candidates as the paper's k does; `LPs` counts every LP solved, the conflict LPs included. `same plan`: the first admissible walk is the same, as it must be."),
    ("query_sets", "The query sets: every configuration over every query, ranked within its track",
     "Cold cells only (each query alone on a fresh planner), the eight systems' committed query sets together "
     "(`results/queries/`); an unsolved query counts at its time limit in the shifted geometric mean "
     f"(shift {SHIFT_MS:g} ms). Track `first plan`: any admissible plan; `minimal horizon`: proved minimal."),
    ("first_plan_length", "First plan against minimal horizon on the query sets",
     "The first-plan methods (sts at l_max 9: the first admissible walk in its heuristic's order; bnb-any: the "
     "first plan depth-first; direct: the first horizon at which a start converges) against bnb's proved "
     "minimal horizon l*. On the queries both answer (cold), how often the first plan is already minimal and "
     "by how many segments it is longer otherwise. A library plan shorter than a proved l* would be a bug; "
     "`direct` plans on W_d itself, without the library, so it may be shorter."),
    ("replanning", "Replanning: one planner across a query set",
     "Each system's committed query set (`results/queries/`: the swing-up, planted queries with a known plan "
     "on W_d, random pairs) answered cold, each query alone on a fresh planner (compiled, graph built, nothing "
     "learned), and warm, the set in order through one planner that keeps what it learned "
     "(`paamp_bench/planner.py`): sts's middle nogoods, and each prefix (suffix) nogood's Farkas certificate "
     "with x0 (xf) as a parameter, which proves that window infeasible for every later query whose x0 (xf) "
     "lies in the certificate's half-plane with the same 1e-4 margin. `same answer`: status, l and sequence "
     "agree, as they must (only candidates proved infeasible are skipped). Times are medians over the "
     "queries (t_solve, or the time limit if unsolved); the recall of kept nogoods is inside t_solve."),
    ("direct", "Direct transcription: planning on W_d without a library",
     "Method `direct` (track first plan): the Bezier parameters of l segments with the boundary, continuity, "
     "domain box and torque rows at the same samples, SLSQP from random initial plans (30 per horizon), "
     "l = 1, 2, ... until a start converges to a plan that the verifier accepts. `l found` is the median over "
     "solved cells (on a query set: over its queries); the success rate is the fraction of the starts at that "
     "l that converge, run after the timed part. A local solver proves nothing: a horizon at which no start "
     "converged may still have plans."),
    ("peers", "The field's peers: graphs of convex sets on the same libraries",
     "Drake's and gcsopt's graphs of convex sets (`formulations/gcs.py`, optional extra `peers`) on the layered "
     "graph of the swing-up: a vertex per layer and polytope on some start-to-goal walk of at most L segments of "
     "the mode graph, continuity on the edges, cost 1 per segment, swept L = 1, 2, ... as the MILPs are. "
     "gcs-gcsopt-milp solves the exact MILP (binary flows, HiGHS); gcs-gcsopt and gcs-drake the convex "
     "relaxation (Clarabel) and round it (up to 10 sampled paths, each path's convex restriction solved): an "
     "infeasible relaxation proves that no plan of at most L segments exists, a feasible one bounds l from "
     "below, and a failed rounding (`unrounded`) proves nothing. t_build is the graph's construction (for gcsopt "
     "also its conversion to a conic program); every solver runs single-threaded with the cell's time limit "
     "(120 s, extended tier). `horizons L tried` lists each horizon's outcome. bnb, the fastest MILP of the "
     "minimal-horizon track and direct transcription are the same run's records."),
    ("scaling", "Scaling families: how solve time grows with the library size, the Bezier order, the horizon and the "
                "layers",
     "Library size: each method at its default options on libraries of the default method (ellipsoid-band): "
     "the nested sub-libraries `first-M` (the first M polytopes of the default library in build order, "
     "certificate kept; `python -m paamp_bench subset`), the default library itself (200 regions grown), and "
     "where built `ellipsoid-band-budget-800-target-100` (`decompose --max-polytopes 800 --coverage-target 1`: "
     "800 regions grown, those that cover no seed point alone dropped) with its first 300. Horizon: one fixed "
     "horizon l per cell (min_horizon = max_horizon = l; "
     "below the minimal horizon the answer is a proof of infeasibility). Layers: the methods whose one model "
     "or tree holds L segment layers (bnb-any, the layered MILPs, the graphs of convex sets) at max_horizon = L, "
     "and sts at max_segments = L (walks of at most L segments): plans of at most L segments (below the minimal "
     "horizon: a proof that there is none, except for sts, whose search ends not_found without a proof, left out). "
     "Bezier order: each method at its default options on the default library of every system of a (T, u_max) "
     "pair, Table I's n = 5 and 6 and `systems.json`'s n = 4, 7 and 8 (the next table), one intercept per pair. "
     f"Fit: log(t_solve + {SHIFT_MS:g} ms) = a_system + b f(size) + noise, f = log m, log n (exponent) or l, L "
     "(rate), by maximum likelihood "
     "with the timed-out cells right-censored at their limit (a Tobit model; they are neither dropped nor "
     "counted at the limit), and the 95 % percentile interval over 200 bootstrap resamples of the cells "
     "within each system (`paamp_bench/scaling.py`). An answer, a plan or a proof that there is none, counts at its "
     "t_solve; failed and not_found cells are left out, and so is a system seen at one size only. The plot "
     "shows the medians."),
    ("order_family", "The Bezier-order family's libraries",
     "Systems 9-20 (`paamp_bench/systems.json`), built by `decompose --system K` with the default method "
     "(ellipsoid-band, seed 0) on the worker processes `workers` says (two builds side by side on one worker "
     "each from system 14 on); coverage is of each system's own held-out reference sample of W_d; "
     "`pair of` is the Table-I system with the same (T, u_max). Their cells enter the Bezier-order family above "
     "and no other table."),
    ("bnb_rules", "Branch-and-bound: what each rule earns",
     "Each row switches rules off (or the hull relaxation on) against the default (graph, distance, prefix on; "
     "backward 2 with 64 directions; forward polygons up to 6 segments deep with 32 directions, the meet in the "
     "middle; relax off). `forward=0` is the previous round's default, `backward=1,directions=16` the one before "
     "it. With `forward` on, `backward` changes where forward and backward polygons meet as well as the node test."),
    ("coverage_layers", "Where the libraries lose coverage: W_d by peak torque",
     "The held-out reference sample of W_d split by each point's peak torque over its segment, max over t of "
     "|u(t)| / u_max at 2001 uniform times (`coverage.coverage_by_torque`). The `share of W_d` row gives each "
     "layer's share of the sample (in %); the library rows the share of that layer their polytopes cover (in "
     "%). A point of the last layer breaks the torque limit between the samples: no library proved for all t "
     "(`continuous`) can cover it, and a library that does is sound at the samples only. A library proved with "
     "a margin mu below u_max at its times (`continuous`, about 1-2 % of u_max) covers little of the layers "
     "above 1 - mu."),
    ("decompositions", "The libraries on the same queries",
     "`default` (method `ellipsoid-band`): IRIS's alternation of cut and maximum-volume inscribed ellipsoid "
     "with the cut made of band rows, at most four per sample, q-interval rows the exact oracle shows are not "
     "needed removed, seeded where W_d is not yet covered (`paamp_bench/iris.py`); `paper`: the paper's IRIS-NP "
     "(Sec. V-B) with maximum-volume inscribed ellipsoids, made sound by the exact oracle's cuts tangent to the "
     "ellipsoid (band cuts where those do not converge); `certified-band`: built certified from the linear torque "
     "bounds around each seed; `iris`: IRIS with maximum-volume inscribed ellipsoids and exact separation in "
     "each sample's (q, qdd) plane; `continuous` (method `continuous-band`): band rows at 41 times with the "
     "margins that prove it for every t. Coverage is of the held-out reference sample; `proved` is the stored "
     "certificate at the samples, `all t` what it proves for every t in [0, T] (docs/formats.md, "
     "\"Between the certified times\"), `exact ... dense` the oracle's true max at 51 times per segment; "
     "the direct-search l is found on W_d without any library. `build (s)` is the decomposition's wall time; "
     "`certificate (s)` the derivation of its soundness certificate after it, on the same 2 workers (timed by "
     "`decompose`, or for a library built before that by `certify --time-only`); a library's build costs both."),
)


# ---- plots --------------------------------------------------------------------------------------
def _save(fig, path: Path) -> Path:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def _paper_plans(cells: pd.DataFrame):
    """(system, omegas (l, n)) of sts in the paper's configuration on the default library, by system."""
    c = _default(cells)
    sts = c[(c.method == "sts") & (c.variant_label == "default")]
    for _, r in sts.sort_values("system").iterrows():
        if isinstance(r.omegas, list) and r.omegas:  # the first verified plan among the repeats
            yield SYSTEMS[int(r.system)], np.asarray(r.omegas, dtype=float)


def plot_trajectories(cells: pd.DataFrame, out_dir: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    for s, W in _paper_plans(cells):
        seg = s.segment
        t = np.linspace(0, s.T, 60)
        ts = np.concatenate([t + i * s.T for i in range(len(W))])
        xs = np.vstack([seg.state(w, t) for w in W])
        us = np.concatenate([seg.torque(w, t) for w in W])
        samp_t = np.concatenate([seg.sample_times + i * s.T for i in range(len(W))])
        samp_u = np.concatenate([seg.torque(w) for w in W])
        fig, ax = plt.subplots(3, 1, figsize=(6, 6), sharex=True)
        ax[0].plot(ts, xs[:, 0])
        ax[0].axhline(np.pi, ls=":", c="k")
        ax[0].set_ylabel("q (rad)")
        ax[1].plot(ts, xs[:, 1])
        ax[1].set_ylabel("qd (rad/s)")
        ax[2].plot(ts, us, label="u(t)")
        ax[2].plot(samp_t, samp_u, ".", ms=3, label="samples")
        for sign in (1, -1):
            ax[2].axhline(sign * s.u_max, ls="--", c="r")
        ax[2].set_ylabel("u (Nm)")
        ax[2].set_xlabel("t (s)")
        ax[2].legend(loc="upper right", fontsize=7)
        for k in range(1, len(W)):
            for a in ax:
                a.axvline(k * s.T, c="0.85", lw=0.6, zorder=0)
        fig.suptitle(f"System {s.id}: sts l_max=9 swing-up, l={len(W)}, lT={len(W) * s.T:g} s")
        paths.append(_save(fig, out_dir / f"trajectory-system-{s.id}.png"))
    return paths


def plot_phase(cells: pd.DataFrame, facts: dict[int, dict | None], out_dir: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon as MplPolygon

    paths = []
    for s, W in _paper_plans(cells):
        f = facts.get(s.id)
        if not f:
            continue
        fig, ax = plt.subplots(figsize=(6, 4.5))
        for poly in f["X0"]:
            ax.add_patch(MplPolygon(poly, closed=True, fc=(0.2, 0.4, 0.9, 0.06), ec=(0.2, 0.4, 0.9, 0.3), lw=0.5))
        for poly in f["Xf"]:
            ax.add_patch(MplPolygon(poly, closed=True, fc=(0.9, 0.4, 0.2, 0.04), ec=(0.9, 0.4, 0.2, 0.25), lw=0.5))
        goal = read_goal_set(s.id)
        if goal and np.allclose(np.asarray(goal["x0"]), X0_DEFAULT):  # the stored plan's reachable goals
            ax.add_patch(MplPolygon(goal["polygon"], closed=True, fc=(0.1, 0.7, 0.2, 0.25), ec=(0.1, 0.5, 0.1, 0.9),
                                    lw=1.0, label=f"goals the plan's sequence reaches ({len(goal['sequence'])} segments)"))
        t = np.linspace(0, s.T, 60)
        for w in W:
            x = s.segment.state(w, t)
            ax.plot(x[:, 0], x[:, 1], c="k", lw=1.4)
            ax.plot(x[0, 0], x[0, 1], "o", c="k", ms=3)
        ax.plot(*X0_DEFAULT, "s", c="g", ms=7, label="x0")
        ax.plot(*XF_DEFAULT, "*", c="r", ms=11, label="xf")
        ax.set_xlabel("q (rad)")
        ax.set_ylabel("qd (rad/s)")
        ax.set_title(f"System {s.id}: X_0 (blue), X_f (orange) of {len(f['X0'])} polytopes; plan; "
                     "its goal set (green)", fontsize=9)
        ax.autoscale_view()
        ax.legend(loc="lower right", fontsize=8)
        paths.append(_save(fig, out_dir / f"phase-system-{s.id}.png"))
    return paths


def _profile(ax, t: pd.DataFrame, solved: pd.DataFrame, what: str) -> None:
    """Dolan-More curves on ax: for each column, the fraction of rows (instances) it solves within tau
    times the best time of that row."""
    ratios = t.where(solved).div(t.where(solved).min(axis=1), axis=0)
    taus = np.logspace(0, 5, 300)
    for label in ratios.columns:
        r = ratios[label].to_numpy(dtype=float)
        ax.step(taus, [(r <= tau).mean() for tau in taus], where="post", label=label)
    ax.set_xscale("log")
    ax.set_xlabel("tau (time / best time on that instance)")
    ax.set_ylabel(f"fraction of {what} solved")
    ax.set_ylim(0, 1.02)
    ax.legend(fontsize=7, loc="lower right")


def plot_performance_profile(cells: pd.DataFrame, out_dir: Path) -> Path | None:
    """Dolan-More profiles, one panel per track: the minimal-horizon methods on the eight swing-ups
    (default libraries), and the first-plan configurations over every query of the query sets (cold)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    f = formulation_cells(cells[~cells.in_set])
    f = f[f.track == MINIMAL]
    q = cells[cells.in_set & (cells.planner == "cold") & (cells.track == FIRST_PLAN)]
    if f.empty and q.empty:
        return None
    fig, axes = plt.subplots(1, 2, figsize=(12, 4))
    if not f.empty:
        t = f.pivot_table(index="system", columns="label", values="t_eff_ms", aggfunc="first")
        solved = f.pivot_table(index="system", columns="label", values="solved", aggfunc="first")
        _profile(axes[0], t, solved.fillna(False).astype(bool), "systems")
        axes[0].set_title(f"minimal horizon: {len(t)} swing-ups, default libraries", fontsize=10)
    if not q.empty:
        q = q.assign(config=q.label + " [" + q.variant_label + "]" + np.where(q.library_role == "default", "",
                                                                             " @" + q.library_role))
        inst = ["system", "query_set", "position"]
        t = q.pivot_table(index=inst, columns="config", values="t_eff_ms", aggfunc="first")
        solved = q.pivot_table(index=inst, columns="config", values="solved", aggfunc="first")
        _profile(axes[1], t, solved.fillna(False).astype(bool), "queries")
        axes[1].set_title(f"first plan: {len(t)} queries of the query sets (cold)", fontsize=10)
    fig.suptitle("Performance profiles (Dolan-More), each track apart", fontsize=11)
    return _save(fig, out_dir / "performance-profile.png")


# ---- the report ------------------------------------------------------------------------------------
def plot_scaling(cells: pd.DataFrame, out_dir: Path) -> Path | None:
    """t_solve against library size (log-log), fixed horizon and layers (semi-log): a row of panels per track
    (no panel mixes the tracks), points per cell, a line through each method's medians; a timed-out cell is
    drawn hollow at its limit (a lower bound). Times are drawn as t_solve + SHIFT_MS, the quantity the growth
    fits take, so that an answer in 0 ms (no start-to-goal walk: nothing to solve) stays on the log axis."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    f = family_cells(cells)
    if f.empty:
        return None
    fams = [fam for fam in ("library size m", "Bezier order n", "horizon l", "layers L") if fam in set(f.family)]
    tracks = [t for t in ("minimal horizon", "first plan") if t in set(f.track)]
    methods = sorted(set(f.method))
    palette = plt.get_cmap("tab20")
    colour = {m: palette(i % 20) for i, m in enumerate(methods)}  # one colour per method in every panel
    fig, axes = plt.subplots(len(tracks), len(fams), figsize=(6.2 * len(fams), 3.9 * len(tracks)), squeeze=False)
    for row, track in zip(axes, tracks):
        for ax, fam in zip(row, fams):
            g = f[(f.family == fam) & (f.track == track)]
            _scaling_panel(ax, g, fam, colour, matplotlib.ticker)
            ax.set_title(f"{track}: {fam}", fontsize=9)
    lines = [plt.Line2D([], [], color=colour[m], lw=1.5) for m in methods]
    fig.legend(lines, methods, loc="lower center", ncol=min(len(methods), 7), fontsize=7, frameon=False,
               title=f"points are cells, lines medians, hollow = time limit; t_solve + {SHIFT_MS:g} ms as fitted",
               title_fontsize=7)
    fig.tight_layout(rect=(0, 0.02 + 0.03 * -(-len(methods) // 7), 1, 1))  # room for the legend below
    path = out_dir / "scaling.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def _scaling_panel(ax, g: pd.DataFrame, fam: str, colour: dict, ticker) -> None:
    """One family of one track: each method's cells and the line through its medians."""
    for method, gm in g.groupby("method"):
        color = colour[method]
        t = gm.t_family_ms + SHIFT_MS
        # the default library's size differs a little per system: the line joins the medians of each family
        # member (the k-th size of every system), drawn at its median size
        member = gm.groupby("group")["size"].rank(method="dense")
        med = pd.DataFrame({"size": gm["size"], "t": t}).groupby(member).median()
        ax.plot(med["size"], med["t"], "-", color=color, lw=1.5)
        ax.scatter(gm["size"][~gm.censored], t[~gm.censored], color=color, s=12, alpha=0.6)
        ax.scatter(gm["size"][gm.censored], t[gm.censored], facecolors="none", edgecolors=color, s=30, marker="^")
    ax.set_yscale("log")
    log_x = fam.startswith(("library", "Bezier"))
    if log_x and len(g):
        ax.set_xscale("log")
        # plain numbers at the family's sizes: the default log labels (3 x 10^1, ...) overlap
        ticks = (25, 50, 100, 200, 400, 800) if fam.startswith("library") else tuple(range(3, 13))
        ax.set_xticks([t for t in ticks if g["size"].min() <= t <= g["size"].max()])
        ax.xaxis.set_major_formatter(ticker.ScalarFormatter())
        ax.xaxis.set_minor_formatter(ticker.NullFormatter())
    ax.set_xlabel(fam + (" (log)" if log_x else ""))
    ax.set_ylabel(f"t_solve + {SHIFT_MS:g} ms (log)")
    ax.grid(True, which="both", alpha=0.3)
    if g.empty:
        ax.text(0.5, 0.5, "no method of this track in this family", ha="center", va="center",
                transform=ax.transAxes, fontsize=8)


# the libraries a decomposition method builds (not the scaling family's subsets and larger budgets)
LIBRARY_ROLES = ("default", "certified-band", "iris", "paper", "continuous")


def plot_libraries(cells: pd.DataFrame, out_dir: Path) -> Path | None:
    """Left: coverage of W_d against rows per polytope, one point per system and library (the libraries
    issue aims at the top left: 95 % with at most 25 rows). Right: bnb's proved minimal l on each library
    minus the direct-search l found on W_d without one (the decomposition's price in segments; a
    timeout is drawn hollow at the last horizon proved infeasible plus one, a lower bound)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    bnb = cells[(cells.method == "bnb") & (cells.variant_label == "default")].set_index(["system", "library_role"])
    fig, (left, right) = plt.subplots(1, 2, figsize=(12.4, 4.4))
    drawn = False
    for i, role in enumerate(LIBRARY_ROLES):
        facts = library_facts(role)
        pts = []
        for sid, f in facts.items():
            st, cov = (f or {}).get("stats", {}), (f or {}).get("coverage", {})
            if "rows_median" not in st or cov.get("coverage_of_W_d") is None:
                continue
            direct = ((read_direct(sid) or {}).get("scale_1") or {}).get("l")
            r = bnb.loc[(sid, role)] if (sid, role) in bnb.index else None
            pts.append((sid, st["rows_median"], cov["coverage_of_W_d"], direct, r))
        if not pts:
            continue
        drawn = True
        color = f"C{i}"
        left.scatter([p[1] for p in pts], [100 * p[2] for p in pts], color=color, label=role, s=28)
        for sid, rows, cov, _, _ in pts:
            left.annotate(str(sid), (rows, 100 * cov), fontsize=7, xytext=(3, 2), textcoords="offset points")
        for sid, _, cov, direct, r in pts:
            if r is None or direct is None:
                continue
            solved = r.status == "solved" and pd.notna(r.l)
            gap = (r.l if solved else _proved_infeasible_upto(r) + 1) - direct
            right.scatter(100 * cov, gap + 0.08 * (i - 2), color=color, s=28,  # offset: roles apart
                          facecolors=color if solved else "none", label=role if sid == pts[0][0] else None)
    if not drawn:
        plt.close(fig)
        return None
    left.axhline(95, color="grey", lw=0.8, ls="--")
    left.axvline(25, color="grey", lw=0.8, ls="--")
    left.set_xscale("log")
    import matplotlib.ticker

    left.set_xticks([20, 25, 30, 40, 50, 100, 200, 400])
    left.xaxis.set_major_formatter(matplotlib.ticker.ScalarFormatter())
    left.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    left.set_xlim(20, None)
    left.set_ylim(0, 100)
    left.set_xlabel("rows per polytope (median, log)")
    left.set_ylabel("coverage of W_d (%, held-out sample)")
    left.set_title("libraries: coverage against rows; labels are systems; target top left of the dashes", fontsize=9)
    right.set_xlabel("coverage of W_d (%)")
    right.set_ylabel("bnb's proved l minus direct-search l (segments)")
    right.set_title("what the library costs in segments (hollow: bnb timed out, a lower bound)", fontsize=9)
    for ax in (left, right):
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
    return _save(fig, out_dir / "libraries.png")


def plot_coverage_layers(out_dir: Path) -> Path | None:
    """One panel per system: the covered share of each peak-torque layer of W_d (`table_coverage_layers`),
    a line per library, with the layers' shares of W_d as grey bars behind them."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    by_role = {role: library_facts(role) for role in LIBRARY_ROLES}
    fig, axes = plt.subplots(2, 4, figsize=(14, 6.4), sharey=True)
    drawn = False
    for ax, sid in zip(axes.ravel(), SYSTEMS):
        labels = None
        for i, role in enumerate(LIBRARY_ROLES):
            layers = ((by_role[role].get(sid) or {}).get("coverage") or {}).get("by_torque")
            if not layers:
                continue
            x = np.arange(len(layers))
            if labels is None:
                labels = [_layer_label(layer) for layer in layers]
                ax.bar(x, [100 * layer["share"] for layer in layers], color="0.85", width=0.7,
                       label="share of W_d (%)")
            y = [np.nan if layer["covered"] is None else 100 * layer["covered"] for layer in layers]
            ax.plot(x, y, marker="o", ms=3, color=f"C{i}", label=role)
            drawn = True
        if labels is not None:
            ax.set_xticks(np.arange(len(labels)), labels, rotation=45, fontsize=7)
        ax.set_title(f"system {sid}", fontsize=9)
        ax.set_ylim(0, 100)
        ax.grid(True, alpha=0.3)
    if not drawn:
        plt.close(fig)
        return None
    for ax in axes[:, 0]:
        ax.set_ylabel("covered (% of the layer)")
    for ax in axes[1]:
        ax.set_xlabel("peak |u| / u_max over the segment")
    labelled = [ax for ax in axes.ravel() if ax.get_legend_handles_labels()[0]]
    labelled[0].legend(fontsize=7)  # every panel has the same libraries: one legend, on the first drawn
    fig.suptitle("where coverage is lost: W_d by peak torque (held-out sample, 2001 times)", fontsize=10)
    return _save(fig, out_dir / "coverage-layers.png")


def _proved_infeasible_upto(r) -> int:
    """The largest horizon a bnb record proved infeasible (0 if none), from its per-horizon log."""
    proved = [h["l"] for h in (r.per_horizon if isinstance(r.per_horizon, list) else [])
              if isinstance(h, dict) and h.get("status") == "infeasible"]
    return max(proved, default=0)


def table_machines(frame: pd.DataFrame) -> pd.DataFrame:
    """Per machine of the current records: the methods it measured, its records, the dates and the median
    of its runs' calibration LP (ms)."""
    rows = []
    for machine, g in frame.groupby(frame["machine"].astype(str)):
        rows.append({"machine": machine.replace(" | ", ", "), "methods": ", ".join(sorted(set(g["method"]))), "records": len(g),
                     "from": str(g["timestamp"].min())[:10], "to": str(g["timestamp"].max())[:10],
                     "calibration LP (ms, median)": _fmt(float(np.median(g["calibration_ms"])), 3)})
    return pd.DataFrame(rows)


def provenance_line(frame: pd.DataFrame) -> str:
    machines = "; ".join(sorted(set(map(str, frame["machine"]))))
    return (f"{len(frame)} current records (git {', '.join(sorted(set(map(str, frame['git_sha']))))}; "
            f"{frame['timestamp'].min()} to {frame['timestamp'].max()}; machine: {machines})")


def write_report(location: Path, out: Path | None = None, update_readme: bool | None = None,
                 tiers: pd.DataFrame | None = None) -> Path:
    """Write REPORT.md and its plots from the current records at `location`; returns the report's path.

    update_readme: rewrite README.md's marked results section (default: only for results/records).
    tiers: the tiers' completeness (`runner.tier_table`, as the CLI passes it), a section when given.
    """
    location = Path(location)
    frame = Results.load(location).current().frame  # every input check before anything is written
    if not len(frame):
        raise InputError(f"{location}: no record matches the current code and libraries "
                         "(run `python -m paamp_bench run-all`)")
    out = Path(out) if out else location.parent / "REPORT.md"
    if out.is_dir() or not out.parent.is_dir():
        raise InputError(f"--out {out}: give a file name in an existing folder")
    if update_readme is None:
        update_readme = location.resolve() == (ROOT / "results" / "records").resolve()
    every_system = cell_table(frame)
    t = tables(every_system)
    every = every_system[every_system.system.isin(SYSTEMS)]  # the Bezier-order family's beyond Table I are
    cells = every[~every.in_set]  # drawn in the scaling plot only; the swing-up cells the other plots draw
    facts = library_facts()
    roles = sorted(set(cells.library_role), key=lambda r: (r != "default", r))
    plots = out.parent / "plots"
    plots.mkdir(exist_ok=True)
    parts = ["# paamp-bench report\n",
             f"Generated by `python -m paamp_bench report` from `{location.name}`: {provenance_line(frame)}. "
             "Times are medians over repeats [interquartile range], measured in-process with a monotonic "
             "clock; an unsolved repeat counts at its time limit. Each status is explained at the end.\n",
             "## Table I: systems and libraries\n",
             "`direct-search l`: the fewest segments of a swing-up found directly on W_d, with no library "
             "(multi-start SLSQP over all segments' parameters, torque at the samples <= u_max, resp. 0.9 "
             "u_max; `python -m paamp_bench direct`): an upper bound on the true minimal horizon, beside "
             "which a library's proved minimal l shows what the decomposition costs. `W_d within u_max "
             "for all t (grid)`: the share of the held-out reference sample of W_d whose torque stays within "
             "u_max at 2001 uniform times on [0, T] (`coverage.write_ceiling`); a point that fails there is "
             "outside every library proved for all t, so this bounds what the `continuous` library can "
             "cover (up to the sample's error, about 0.002).\n",
             _md(table_systems(facts)), ""]
    for key, title, note in SECTIONS:
        parts += _section(title, note, t[key])
        if key == "formulations":
            parts += [_md(t["formulations_detail"]), ""]
    tr, ph = plot_trajectories(cells, plots), plot_phase(cells, facts, plots)
    pp = plot_performance_profile(every, plots)
    sc = plot_scaling(every_system[~every_system.in_set], plots)
    lb = plot_libraries(cells, plots)
    cl = plot_coverage_layers(plots)
    parts += ["## Plots\n"]
    if pp:
        parts += [f"![performance profile](plots/{pp.name})\n"]
    if sc:
        parts += [f"![scaling families](plots/{sc.name})\n"]
    if lb:
        parts += [f"![libraries](plots/{lb.name})\n"]
    if cl:
        parts += [f"![coverage by peak torque](plots/{cl.name})\n"]
    for a, b in zip(tr, ph):
        parts += [f"![{a.stem}](plots/{a.name}) ![{b.stem}](plots/{b.name})\n"]
    unstable = cells[~cells.stable]
    if len(unstable):
        parts += _section("Cells whose status, k or l differed between repeats", "",
                          unstable[["system", "label", "library_role", "status", "k_all", "l_all"]])
    parts += _section("Library statistics",
                      "Stored at decompose time (`library-stats --save`): coverage is the fraction of a "
                      "held-out reference sample of W_d (10 000 points, uniform on W_d in the domain box by exact "
                      "rejection, docs/formats.md \"Reference samples of W_d\", `results/reference/`) inside "
                      "the union of polytopes, with its standard error; near x0 / xf: of reference points "
                      "whose start (end) state is within 0.5 rad and 1 rad/s of x0 (xf). "
                      "The exact columns are the oracle's (`certify.exact_torque_range`): the true max of |u| over "
                      "each polytope at the d sample times (what the certificate proves <= u_max) and at evenly "
                      "spaced times in [0, T] (exact at those times, not proved between them).",
                      table_library_stats({role: library_facts(role) for role in roles}))
    uncut = table_uncut(library_facts("paper"))
    if len(uncut):
        parts += _section("The paper's method as written: its polytopes before they are made sound",
                          "The `paper` decomposition's IRIS-NP polytopes (with ellipsoids), audited as the build "
                          "left them before step 4, the exact oracle's cuts (or the band cut where those do not "
                          "converge) that make them sound (`decompose.audit_uncut`): `unsound` have "
                          "a sample time where the exact oracle's max |u| exceeds u_max; `violating volume` is "
                          "the fraction of hit-and-run points inside a polytope where |u(t_k)| > u_max at some "
                          "sample (mean and max over polytopes). What a library built by the paper's method "
                          "alone would have been.", uncut)
    parts += _section("Where each method was measured",
                      "The records of one report can come from more than one machine (a method is re-measured "
                      "when its code changes). Times of methods measured on different machines are not like "
                      "for like: the calibration LP (the same small LP, timed in every run) shows the "
                      "machines' ratio for that LP only, and a method's own ratio can differ.",
                      table_machines(frame))
    if tiers is not None:
        parts += _section("How complete the tiers are",
                          "The cells of each tier (`run-all --plan`, `run-all --extended --plan`): `current` have a "
                          "record of the present code, library and solver and are in this report; `pending` have "
                          "only older records (re-measured by the next run, not shown here), `new` none. "
                          "Worker-minutes are the cells' own wall times (`cell_wall_s`), the pending ones' from "
                          "their last records.", tiers)
    parts += _section("What a status means", "",
                      pd.DataFrame([{"status": k, "meaning": v} for k, v in STATUS_MEANING.items()]))
    atomic_write(out, "\n".join(parts) + "\n")
    if update_readme:
        from .readme import update_readme_section

        update_readme_section(t, provenance_line(frame), out)
    return out
