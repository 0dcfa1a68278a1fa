"""The report step: results/runs.csv -> results/REPORT.md (captioned tables) and PNG plots.

Only rows of the current code version are used (older rows stay in the file,
apart). Times are medians over the repetitions of a cell. The shifted
geometric mean uses a 1 ms shift (our solves take milliseconds), and counts an
unsolved cell at its time limit.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd

from .results import STATUS_MEANING
from .runner import RESULTS, code_version, results_frame
from .systems import SYSTEMS, X0_DEFAULT, XF_DEFAULT

SHIFT_MS = 1.0
# The paper's Table II (system, l_max) -> (t_solve ms, k, lT s) and Table III (l_max = 1).
PAPER_TABLE_II = {
    (1, 9): (454.718, 498, 3), (1, 300): (22.038, 23, 3), (2, 9): (147.198, 262, 2.5), (2, 300): (15.346, 27, 2.5),
    (3, 9): (6.433, 9, 4), (3, 300): (3.636, 5, 4), (4, 9): (17.322, 50, 4), (4, 300): (2.614, 6, 4),
    (5, 9): (10.838, 9, 3), (5, 300): (5.013, 2, 3), (6, 9): (2.598, 2, 2.5), (6, 300): (2.829, 2, 2.5),
    (7, 9): (0.961, 1, 4), (7, 300): (1.302, 1, 5), (8, 9): (0.743, 1, 3), (8, 300): (1.333, 1, 5),
}
PAPER_TABLE_III = {(1, 1): (6096.54, 6501), (1, 9): (454.718, 498), (3, 1): (20.379, 24), (3, 9): (6.433, 9),
                   (5, 1): (247.375, 153), (5, 9): (10.833, 9)}


def _opt(settings: str, key: str, default=None):
    try:
        return json.loads(settings).get(key, default)
    except (TypeError, json.JSONDecodeError):
        return default


def _cells(df: pd.DataFrame) -> pd.DataFrame:
    """One row per cell: medians of times, the (deterministic) status/k/l of repetition 0."""
    if df.empty:
        return df
    df = df.copy()
    for col in ("t_solve_ms", "t_init_ms", "t_build_ms", "t_lp_ms", "k", "l", "lT", "nodes", "lps", "objective"):
        df[col] = pd.to_numeric(df[col], errors="coerce")
    g = df.groupby("cell_id", sort=False)
    first = g.first()
    out = first[["system", "method", "settings", "status", "k", "l", "lT", "nodes", "lps", "rows", "cols",
                 "binaries", "solution_file", "solver", "solver_version", "message", "dense_max_torque",
                 "per_horizon_ms", "verified", "objective"]].copy()
    for col in ("t_solve_ms", "t_init_ms", "t_build_ms", "t_lp_ms"):
        out[col] = g[col].median()
    out["t_solve_iqr_ms"] = g["t_solve_ms"].quantile(0.75) - g["t_solve_ms"].quantile(0.25)
    out["repeats"] = g.size()
    out["stable"] = g.apply(lambda d: d[["status", "k", "l"]].astype(str).drop_duplicates().shape[0] == 1,
                            include_groups=False)
    out["time_limit"] = out["settings"].map(lambda s: _opt(s, "time_limit", np.nan))
    for key in ("lmax", "precondition"):
        out[key] = out["settings"].map(lambda s, k=key: _opt(s, k))
    out = out.reset_index()
    out["decomposition"] = np.where(out["cell_id"].str.contains("certified-band"), "certified-band", "paper")
    rules = ("graph", "distance", "prefix", "relax")
    out["bnb_variant"] = out.apply(
        lambda r: ",".join(f"{k}={'on' if _opt(r.settings, k) else 'off'}" for k in rules
                           if r.method == "bnb" and _opt(r.settings, k) is not None
                           and _opt(r.settings, k) != {"relax": False}.get(k, True)) or "default", axis=1)
    out["milp_variant"] = out["settings"].map(
        lambda s: ",".join(f"{k}={_opt(s, k)}" for k, d in MILP_OPTION_DEFAULTS.items()
                           if _opt(s, k) is not None and _opt(s, k) != d) or "default")
    return out


MILP_OPTION_DEFAULTS = {"support_rows": True, "objective": "feasibility"}


def _fmt(x, digits=3):
    if x is None or (isinstance(x, float) and not np.isfinite(x)):
        return ""
    if isinstance(x, (int, np.integer)) or (isinstance(x, float) and float(x).is_integer() and abs(x) < 1e6
                                            and digits == 0):
        return str(int(x))
    return f"{x:.{digits}f}"


def _md(df: pd.DataFrame) -> str:
    return df.to_markdown(index=False) if len(df) else "_no rows_"


def _section(title: str, note: str, table: pd.DataFrame) -> list[str]:
    """A report section: heading, one explanatory paragraph, the table."""
    return [f"## {title}\n", note + "\n", _md(table), ""]


def table_systems() -> pd.DataFrame:
    from .library import default_library_path, load_library

    rows = []
    for sid, s in SYSTEMS.items():
        lib = load_library(default_library_path(sid), sid)
        rows.append({"W #": sid, "n": s.n, "T (s)": s.T, "u_max (Nm)": s.u_max, "d": s.d,
                     "m (polytopes)": lib.m, "build (s)": lib.meta.get("build_seconds")})
    return pd.DataFrame(rows)


def table_ii(cells: pd.DataFrame) -> pd.DataFrame:
    cells = cells[cells.decomposition == "paper"]
    sts = cells[(cells.method == "sts") & (cells.precondition != True) & cells.lmax.isin([9, 9.0, 300, 300.0])]  # noqa: E712
    rows = []
    for _, r in sts.sort_values(["system", "lmax"]).iterrows():
        p = PAPER_TABLE_II.get((int(r.system), int(r.lmax)), (np.nan, np.nan, np.nan))
        rows.append({"W #": int(r.system), "l_max": int(r.lmax), "status": r.status,
                     "t_solve (ms)": _fmt(r.t_solve_ms), "k": _fmt(r.k, 0), "lT (s)": _fmt(r.lT, 1),
                     "1 LP (ms)": _fmt(r.t_lp_ms), "t_init (ms)": _fmt(r.t_init_ms, 1),
                     "paper t_solve": p[0], "paper k": p[1], "paper lT": p[2],
                     "below paper": "yes" if r.status == "solved" and r.t_solve_ms < p[0] else "no"})
    return pd.DataFrame(rows)


def table_iii(cells: pd.DataFrame) -> pd.DataFrame:
    cells = cells[cells.decomposition == "paper"]
    sts = cells[(cells.method == "sts") & (cells.precondition != True) & cells.lmax.isin([1, 9])  # noqa: E712
                & cells.system.isin([1, 3, 5])]
    rows = []
    for _, r in sts.sort_values(["system", "lmax"]).iterrows():
        p = PAPER_TABLE_III.get((int(r.system), int(r.lmax)), (np.nan, np.nan))
        rows.append({"W #": int(r.system), "l_max": int(r.lmax), "status": r.status,
                     "t_solve (ms)": _fmt(r.t_solve_ms), "k": _fmt(r.k, 0), "lT (s)": _fmt(r.lT, 1),
                     "paper t_solve": p[0], "paper k": p[1]})
    return pd.DataFrame(rows)


def table_precondition(cells: pd.DataFrame) -> pd.DataFrame:
    cells = cells[cells.decomposition == "paper"]
    sts = cells[(cells.method == "sts") & cells.lmax.isin([9, 300])]
    rows = []
    for (sid, lmax), grp in sts.groupby(["system", "lmax"]):
        row = {"W #": int(sid), "l_max": int(lmax)}
        for pre, label in ((False, "paper"), (True, "pre-condition")):
            r = grp[grp.precondition.fillna(False) == pre]
            if len(r):
                r = r.iloc[0]
                row[f"{label}: status"] = r.status
                row[f"{label}: k"] = _fmt(r.k, 0)
                row[f"{label}: t_solve (ms)"] = _fmt(r.t_solve_ms)
                row[f"{label}: lT"] = _fmt(r.lT, 1)
        rows.append(row)
    return pd.DataFrame(rows)


def method_label(r) -> str:
    if r.method == "sts":
        return f"sts(lmax={int(r.lmax)}{',pre' if r.precondition else ''})"
    return r.method


def formulation_cells(cells: pd.DataFrame) -> pd.DataFrame:
    """The paper library, sts in the paper's configuration (l_max 9), bnb with its default rules."""
    paper = cells[(cells.decomposition == "paper") & (cells.bnb_variant == "default")
                  & (cells.milp_variant == "default") & ~cells.method.str.startswith("gdp-")]
    keep = paper[(paper.method != "sts") | ((paper.precondition != True) & (paper.lmax == 9))].copy()  # noqa: E712
    keep["label"] = keep.apply(method_label, axis=1)
    return keep


def table_formulations(cells: pd.DataFrame) -> tuple[pd.DataFrame, pd.DataFrame]:
    f = formulation_cells(cells)
    if f.empty:
        return f, f
    rows = []
    for _, r in f.sort_values(["system", "label"]).iterrows():
        rows.append({"W #": int(r.system), "method": r.label, "status": r.status, "l": _fmt(r.l, 0),
                     "lT (s)": _fmt(r.lT, 1), "t_solve (ms)": _fmt(r.t_solve_ms, 1),
                     "per horizon (ms)": r.per_horizon_ms if r.method != "sts" else "",
                     "nodes": _fmt(r.nodes, 0), "LPs": _fmt(r.lps, 0), "rows x cols (binaries)":
                         f"{_fmt(r.rows, 0)} x {_fmt(r.cols, 0)} ({_fmt(r.binaries, 0)})" if
                         pd.notna(r.binaries) and r.binaries != "" else "",
                     "build (ms)": _fmt(r.t_build_ms, 1)})
    detail = pd.DataFrame(rows)
    # shifted geometric mean over systems; unsolved cells count at their time limit
    t = f.copy()
    t["t_eff"] = np.where(t.status == "solved", t.t_solve_ms, t.time_limit * 1e3)
    summary = []
    for label, grp in t.groupby("label"):
        sgm = float(np.exp(np.mean(np.log(grp.t_eff.astype(float) + SHIFT_MS))) - SHIFT_MS)
        summary.append({"method": label, "solved": int((grp.status == "solved").sum()), "cells": len(grp),
                        "shifted geomean t_solve (ms)": sgm})
    summary = pd.DataFrame(summary).sort_values("shifted geomean t_solve (ms)")
    best = summary["shifted geomean t_solve (ms)"].min()
    summary["ratio to fastest"] = summary["shifted geomean t_solve (ms)"] / best
    summary["shifted geomean t_solve (ms)"] = summary["shifted geomean t_solve (ms)"].map(lambda x: f"{x:.2f}")
    summary["ratio to fastest"] = summary["ratio to fastest"].map(lambda x: f"{x:.1f}")
    return detail, summary


def table_horizons(cells: pd.DataFrame) -> pd.DataFrame:
    """Minimal horizon: the exact methods' proved l against the l that sequence-then-solve found."""
    f = formulation_cells(cells)
    rows = []
    for sid, grp in f.groupby("system"):
        row = {"W #": int(sid)}
        for _, r in grp.iterrows():
            row[r.label] = _fmt(r.l, 0) if r.status == "solved" else r.status
        rows.append(row)
    return pd.DataFrame(rows)


def table_decompositions(cells: pd.DataFrame) -> pd.DataFrame:
    """The same queries on the two decompositions: sts (l_max 9) and bnb's proved minimal horizon."""
    rows = []
    sel = cells[((cells.method == "sts") & (cells.lmax == 9) & (cells.precondition != True))  # noqa: E712
                | ((cells.method == "bnb") & (cells.bnb_variant == "default"))]
    for (sid, dec), grp in sel.groupby(["system", "decomposition"]):
        row = {"W #": int(sid), "decomposition": dec}
        for _, r in grp.iterrows():
            tag = "sts" if r.method == "sts" else "bnb"
            row[f"{tag} status"] = r.status
            row[f"{tag} l"] = _fmt(r.l, 0)
            row[f"{tag} t_solve (ms)"] = _fmt(r.t_solve_ms, 1)
            if tag == "sts":
                row["sts k"] = _fmt(r.k, 0)
        rows.append(row)
    return pd.DataFrame(rows)


def table_bnb_rules(cells: pd.DataFrame) -> pd.DataFrame:
    sel = cells[(cells.method == "bnb") & (cells.decomposition == "paper")]
    sel = sel[sel.system.isin(sel[sel.bnb_variant != "default"].system.unique())]
    rows = []
    for _, r in sel.sort_values(["system", "bnb_variant"]).iterrows():
        rows.append({"W #": int(r.system), "rules changed": r.bnb_variant, "status": r.status,
                     "l": _fmt(r.l, 0), "t_solve (ms)": _fmt(r.t_solve_ms, 1), "nodes": _fmt(r.nodes, 0),
                     "LPs": _fmt(r.lps, 0)})
    return pd.DataFrame(rows)


def table_support_rows(cells: pd.DataFrame) -> pd.DataFrame:
    """Big-M with its aggregated support rows (default) beside the textbook big-M, same backend."""
    sel = cells[(cells.decomposition == "paper") & cells.method.str.startswith("bigm-")
                & cells.milp_variant.isin(["default", "support_rows=False"])]
    ablated = sel[sel.milp_variant != "default"]
    sel = sel[sel.set_index(["system", "method"]).index.isin(ablated.set_index(["system", "method"]).index)]
    rows = []
    for _, r in sel.sort_values(["system", "method", "milp_variant"]).iterrows():
        rows.append({"W #": int(r.system), "method": r.method,
                     "support rows": "off (textbook)" if r.milp_variant != "default" else "on (default)",
                     "status": r.status, "l": _fmt(r.l, 0), "t_solve (ms)": _fmt(r.t_solve_ms, 1),
                     "per horizon (ms)": r.per_horizon_ms, "nodes": _fmt(r.nodes, 0), "rows": _fmt(r.rows, 0)})
    return pd.DataFrame(rows)


def table_reference(cells: pd.DataFrame) -> pd.DataFrame:
    """The Pyomo GDP references beside the direct builder's model of the same form, same backend."""
    paper = cells[(cells.decomposition == "paper") & (cells.milp_variant == "default")]
    rows = []
    for _, r in paper[paper.method.str.startswith("gdp-")].sort_values(["system", "method"]).iterrows():
        twin = r.method.removeprefix("gdp-")
        d = paper[(paper.system == r.system) & (paper.method == twin)]
        rows.append({"W #": int(r.system), "method": r.method, "status": r.status, "l": _fmt(r.l, 0),
                     "t_solve (ms)": _fmt(r.t_solve_ms, 1), "build (ms)": _fmt(r.t_build_ms, 1),
                     "per horizon (ms)": r.per_horizon_ms, "builder twin": twin,
                     "twin status": d.status.iloc[0] if len(d) else "", "twin l": _fmt(d.l.iloc[0], 0) if len(d) else "",
                     "twin t_solve (ms)": _fmt(d.t_solve_ms.iloc[0], 1) if len(d) else ""})
    return pd.DataFrame(rows)


def table_effort(cells: pd.DataFrame) -> pd.DataFrame:
    """The minimum-effort objective at the minimal horizon, beside the effort of the feasibility plan."""
    from .builder import effort

    paper = cells[cells.decomposition == "paper"]
    sel = paper[paper.milp_variant == "objective=effort"]
    rows = []
    for _, r in sel.sort_values(["system", "method"]).iterrows():
        feas = paper[(paper.system == r.system) & (paper.method == r.method) & (paper.milp_variant == "default")]
        plan = _solution(feas.solution_file.iloc[0]) if len(feas) else None
        plan_effort = effort([s["omega"] for s in plan["segments"]]) if plan and plan.get("segments") else np.nan
        rows.append({"W #": int(r.system), "method": r.method, "status": r.status, "l": _fmt(r.l, 0),
                     "min effort": _fmt(r.objective), "proved": "no" if "not proved" in str(r.message) else
                     ("yes" if r.status == "solved" else ""),
                     "feasibility plan's effort": _fmt(plan_effort),
                     "t_solve (ms)": _fmt(r.t_solve_ms, 1),
                     "feasibility t_solve (ms)": _fmt(feas.t_solve_ms.iloc[0], 1) if len(feas) else ""})
    return pd.DataFrame(rows)


def table_library_stats() -> pd.DataFrame:
    from .library import default_library_path, library_stats, load_library

    frames = [library_stats(load_library(default_library_path(s), s), samples=100_000) for s in SYSTEMS]
    df = pd.concat(frames, ignore_index=True)
    return df[["system", "m", "rows_median", "cheb_radius_min", "cheb_radius_median", "cheb_radius_max",
               "coverage_of_W_d", "coverage_se", "x0_polytopes", "xf_polytopes", "max_certificate", "u_max",
               "build_seconds"]].round(4)


# ---- plots ---------------------------------------------------------------------------------
def _solution(path_text) -> dict | None:
    if not isinstance(path_text, str) or not path_text:
        return None
    p = Path(path_text)
    p = p if p.is_absolute() else RESULTS.parent / p
    try:
        return json.loads(p.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def _save(fig, path: Path) -> Path:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def _paper_solutions(cells: pd.DataFrame):
    """(system, solution JSON) of sts in the paper's configuration on the paper library, by system."""
    sts = cells[(cells.method == "sts") & (cells.lmax == 9) & (cells.precondition != True)  # noqa: E712
                & (cells.decomposition == "paper")]
    for _, r in sts.sort_values("system").iterrows():
        sol = _solution(r.solution_file)
        if sol is not None:
            yield SYSTEMS[int(r.system)], sol


def plot_trajectories(cells: pd.DataFrame, out_dir: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    for s, sol in _paper_solutions(cells):
        seg = s.segment
        W = np.array([g["omega"] for g in sol["segments"]])
        t = np.linspace(0, s.T, 60)
        ts, xs, us = [], [], []
        for i, w in enumerate(W):
            ts.append(t + i * s.T)
            xs.append(seg.state(w, t))
            us.append(seg.torque(w, t))
        ts, xs, us = np.concatenate(ts), np.vstack(xs), np.concatenate(us)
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


def plot_phase(cells: pd.DataFrame, out_dir: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon as MplPolygon

    from .graph import mode_graph
    from .library import default_library_path, load_library

    paths = []
    for s, sol in _paper_solutions(cells):
        lib = load_library(default_library_path(s.id), s.id)
        g = mode_graph(lib)
        fig, ax = plt.subplots(figsize=(6, 4.5))
        for poly in g.X0:
            ax.add_patch(MplPolygon(poly, closed=True, fc=(0.2, 0.4, 0.9, 0.06), ec=(0.2, 0.4, 0.9, 0.3), lw=0.5))
        for poly in g.Xf:
            ax.add_patch(MplPolygon(poly, closed=True, fc=(0.9, 0.4, 0.2, 0.04), ec=(0.9, 0.4, 0.2, 0.25), lw=0.5))
        t = np.linspace(0, s.T, 60)
        for w in (np.array(seg["omega"]) for seg in sol["segments"]):
            x = s.segment.state(w, t)
            ax.plot(x[:, 0], x[:, 1], c="k", lw=1.4)
            ax.plot(x[0, 0], x[0, 1], "o", c="k", ms=3)
        ax.plot(*X0_DEFAULT, "s", c="g", ms=7, label="x0")
        ax.plot(*XF_DEFAULT, "*", c="r", ms=11, label="xf")
        ax.set_xlabel("q (rad)")
        ax.set_ylabel("qd (rad/s)")
        ax.set_title(f"System {s.id}: X_0 (blue), X_f (orange) of {lib.m} polytopes; plan", fontsize=10)
        ax.autoscale_view()
        ax.legend(loc="lower right", fontsize=8)
        paths.append(_save(fig, out_dir / f"phase-system-{s.id}.png"))
    return paths


def plot_performance_profile(cells: pd.DataFrame, out_dir: Path) -> Path | None:
    """Dolan-More: fraction of systems a method solves within tau times the best method's time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    f = formulation_cells(cells)
    if f.empty:
        return None
    t = f.pivot_table(index="system", columns="label", values="t_solve_ms", aggfunc="first")
    solved = f.pivot_table(index="system", columns="label", values="status", aggfunc="first") == "solved"
    t = t.where(solved)
    best = t.min(axis=1)
    ratios = t.div(best, axis=0)
    taus = np.logspace(0, 5, 300)
    fig, ax = plt.subplots(figsize=(6.5, 4))
    for label in ratios.columns:
        r = ratios[label].to_numpy(dtype=float)
        ax.step(taus, [(r <= tau).mean() for tau in taus], where="post", label=label)
    ax.set_xscale("log")
    ax.set_xlabel("tau (time / best time on that system)")
    ax.set_ylabel("fraction of systems solved")
    ax.set_ylim(0, 1.02)
    ax.legend(fontsize=7, loc="lower right")
    ax.set_title(f"Performance profile (Dolan-More), {len(t)} systems, paper libraries", fontsize=10)
    fig.tight_layout()
    p = out_dir / "performance-profile.png"
    fig.savefig(p, dpi=90)
    plt.close(fig)
    return p


def write_report(results_path: Path = RESULTS / "runs.csv", out: Path | None = None,
                 version: str = "current", update_readme: bool | None = None) -> Path:
    """Write REPORT.md and the plots next to it; returns the report's path.

    version: "current" (rows of this code version), "latest" (the newest version in the file) or a hash.
    update_readme: rewrite README.md's marked results section (default: only for results/runs.csv).
    """
    if update_readme is None:
        update_readme = results_path.resolve() == (RESULTS / "runs.csv").resolve()
    from .errors import InputError

    if not results_path.is_file():
        raise InputError(f"{results_path}: results file not found (run `python -m paamp_bench run-all` first)")
    out = out or results_path.parent / "REPORT.md"
    plots = out.parent / "plots"
    plots.mkdir(parents=True, exist_ok=True)
    df = results_frame(results_path, current_only=False)
    if version == "current":
        version = code_version()
    elif version == "latest" and len(df):
        version = str(df.sort_values("timestamp")["code_version"].iloc[-1])
    df = df[df["code_version"].astype(str) == version] if len(df) else df
    cells = _cells(df)
    parts = [f"# paamp-bench report\n",
             f"Generated by `python -m paamp_bench report` from `{results_path.name}`: "
             f"{len(df)} rows of code version `{version}`"
             + (f" (git {df['git_sha'].iloc[0]}, machine: {df['machine'].iloc[0]})" if len(df) else "") + ". "
             "Times are medians over repetitions, measured in-process with a monotonic clock; "
             "each row's status is explained at the end.\n"]
    parts += ["## Table I: systems and libraries\n", _md(table_systems()), ""]
    if not cells.empty:
        parts += ["## Table II: sequence-then-solve (paper Algorithm 1), ours beside the paper's\n",
                  "t_solve covers candidate pops and LP checks until the first admissible sequence (paper "
                  "Table II); `1 LP` is the median time of that sequence's LP alone, timed in the same run; "
                  "t_init (G_full and walk generator) is reported apart.\n",
                  _md(table_ii(cells)), ""]
        parts += ["## Table III: the heuristic's effect (l_max 1 vs 9)\n", _md(table_iii(cells)), ""]
        parts += ["## The runtime pre-condition (paper Sec. IV-A), beside the paper's configuration\n",
                  _md(table_precondition(cells)), ""]
        detail, summary = table_formulations(cells)
        parts += ["## Formulations on the same libraries\n",
                  f"Shifted geometric mean over the eight systems with a {SHIFT_MS:g} ms shift; an unsolved "
                  "cell counts at its time limit. sts is the paper's configuration (l_max 9).\n",
                  _md(summary), "", _md(detail), ""]
        parts += ["## Horizons: proved minimal l (MILPs, bnb) against the l sts found\n",
                  _md(table_horizons(cells)), ""]
        parts += _section("Big-M: what the support rows earn",
                          "Default big-M carries the rows sum_i lo_i(d) z_si <= d.omega_s <= sum_i hi_i(d) z_si "
                          "for d in [I; H(0); H(T)] (see `paamp_bench/builder.py`); `off` is the textbook big-M, "
                          "same per-row M, same backend.", table_support_rows(cells))
        parts += _section("The Pyomo GDP references beside the direct builder",
                          "The same problem written readably (a Disjunct per segment and polytope, gdp.bigm / "
                          "gdp.hull, HiGHS via appsi); its build (Pyomo model and transformation) is apart from "
                          "t_solve. The twin is the direct builder's model of the same form in highspy (big-M with "
                          "its support rows).", table_reference(cells))
        parts += _section("Minimum effort at the minimal horizon",
                          "objective=effort: min sum |c_{k+1} - c_k| (an upper bound on the integral of |qdd|), "
                          "solved after the horizon sweep's feasibility solves; t_solve includes both. The last "
                          "columns are the same method's feasibility run.", table_effort(cells))
        parts += _section("Branch-and-bound: what each rule earns",
                          "Each row switches rules off (or the hull relaxation on) against the default "
                          "(graph, distance, prefix on; relax off).", table_bnb_rules(cells))
        parts += _section("The two decompositions on the same queries",
                          "`paper`: the IRIS-NP sphere variant, certified by band cuts; `certified-band`: built "
                          "certified from the linear torque bounds around each seed.", table_decompositions(cells))
        tr = plot_trajectories(cells, plots)
        ph = plot_phase(cells, plots)
        pp = plot_performance_profile(cells, plots)
        parts += ["## Plots\n"]
        if pp:
            parts += [f"![performance profile](plots/{pp.name})\n"]
        for a, b in zip(tr, ph):
            parts += [f"![{a.stem}](plots/{a.name}) ![{b.stem}](plots/{b.name})\n"]
        unstable = cells[~cells.stable]
        if len(unstable):
            parts += ["## Cells whose status, k or l differed between repetitions\n",
                      _md(unstable[["cell_id", "status", "k", "l"]]), ""]
    parts += ["## Library statistics\n", "Coverage: fraction of W_d (uniform samples of the domain box) "
              "inside the union of polytopes, with its standard error.\n", _md(table_library_stats()), ""]
    parts += ["## What a status means\n",
              _md(pd.DataFrame([{"status": k, "meaning": v} for k, v in STATUS_MEANING.items()])), ""]
    from .runner import _atomic_write

    _atomic_write(out, "\n".join(parts) + "\n")
    if update_readme and not cells.empty:
        _update_readme(cells, version, df, out)
    return out


README_START = "<!-- results:start (written by python -m paamp_bench report; do not edit by hand) -->"
README_END = "<!-- results:end -->"


def _update_readme(cells: pd.DataFrame, version: str, df: pd.DataFrame, report_path: Path) -> None:
    """Replace the marked results section of README.md with the main tables of this report."""
    from .runner import ROOT, _atomic_write

    readme = ROOT / "README.md"
    if not readme.is_file():
        return
    text = readme.read_text()
    if README_START not in text or README_END not in text:
        return
    detail, summary = table_formulations(cells)
    milp_detail = detail[~detail["method"].isin(["bnb"]) & ~detail["method"].str.startswith("sts")] \
        if len(detail) else detail
    rel = report_path.relative_to(ROOT) if report_path.is_relative_to(ROOT) else report_path
    plots = f"{Path(rel).parent}/plots"
    body = [README_START, "",
            f"_Code version `{version}`, git {df['git_sha'].iloc[0]}, {df['machine'].iloc[0]}, "
            f"{df['timestamp'].min()} to {df['timestamp'].max()}. Full tables: [{rel}]({rel})._", "",
            "**Table II: sequence-then-solve, ours beside the paper's** (median of 5 runs; `1 LP` is the found "
            "sequence's LP alone, timed in the same run)", "", _md(table_ii(cells)), "",
            "**Table III: the heuristic's effect** (l_max 1 vs 9)", "", _md(table_iii(cells)), "",
            "**The runtime pre-condition** (off in the paper's configuration)", "", _md(table_precondition(cells)),
            "", f"**Formulations on the same libraries** (shifted geometric mean, shift {SHIFT_MS:g} ms, "
            "unsolved cells at their time limit)", "", _md(summary), "",
            "<details><summary><b>The MILPs per system</b>: minimal l, lT, t_solve in total and per horizon "
            "(l = 1, 2, ...), nodes (HiGHS reports them; OR-Tools' model_builder does not), model size at the "
            "last horizon, build time</summary>", "", _md(milp_detail), "", "</details>", "",
            "**Minimal horizons**: MILPs and bnb prove l; sts reports the l it found", "",
            _md(table_horizons(cells)), "", "**Big-M: what the support rows earn** (textbook big-M is `off`)", "",
            _md(table_support_rows(cells)), "", "**Minimum effort at the minimal horizon** (objective=effort)", "",
            _md(table_effort(cells)), "", "**The Pyomo GDP references** (build apart; twin: the direct builder's "
            "model of the same form)", "", _md(table_reference(cells)), "",
            "**Branch-and-bound rules**", "", _md(table_bnb_rules(cells)), "",
            "**The two decompositions**", "", _md(table_decompositions(cells)), "",
            f"Plots: [performance profile]({plots}/performance-profile.png), swing-ups "
            + ", ".join(f"[{k}]({plots}/trajectory-system-{k}.png)" for k in SYSTEMS)
            + "; phase portraits " + ", ".join(f"[{k}]({plots}/phase-system-{k}.png)" for k in SYSTEMS) + ".",
            "", f"![performance profile]({plots}/performance-profile.png)", "",
            f"![system 1 swing-up]({plots}/trajectory-system-1.png) ![system 1 phase]({plots}/phase-system-1.png)",
            "", README_END]
    start = text.index(README_START)
    end = text.index(README_END) + len(README_END)
    _atomic_write(readme, text[:start] + "\n".join(body) + text[end:])
