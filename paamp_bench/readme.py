"""README's results section: written from the report's tables, between two markers, nothing else touched."""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from .fsutil import atomic_write
from .records import ROOT
from .systems import SYSTEMS

README_START = "<!-- results:start (written by python -m paamp_bench report; do not edit by hand) -->"
README_END = "<!-- results:end -->"
SHIFT_NOTE = "shifted geometric mean, shift 1 ms, unsolved cells at their time limit"


def _md(df: pd.DataFrame) -> str:
    return df.to_markdown(index=False) if len(df) else "_no rows_"


def update_readme_section(tables: dict[str, pd.DataFrame], provenance: str, report_path: Path,
                          readme: Path = ROOT / "README.md") -> bool:
    """Replace the marked section of README.md with the main tables; False if there are no markers."""
    if not readme.is_file():
        return False
    text = readme.read_text()
    if README_START not in text or README_END not in text:
        return False
    detail = tables["formulations_detail"]
    milp = detail[(detail["track"] == "minimal horizon") & (detail["method"] != "bnb")] if len(detail) else detail
    rel = report_path.relative_to(ROOT) if report_path.is_relative_to(ROOT) else report_path
    plots = f"{Path(rel).parent}/plots"
    body = [README_START, "", f"_{provenance}. Full tables: [{rel}]({rel})._", "",
            "**Table II: sequence-then-solve, ours beside the paper's** (median of 5 runs [IQR]; `1 LP` is the "
            "found sequence's LP alone, timed in the same run)", "", _md(tables["ii"]), "",
            "**Table III: the heuristic's effect** (l_max 1 vs 9)", "", _md(tables["iii"]), "",
            "**The runtime pre-condition** (off in the paper's configuration)", "", _md(tables["precondition"]), "",
            f"**Formulations on the same libraries** ({SHIFT_NOTE})", "", _md(tables["formulations"]), "",
            "<details><summary><b>The MILPs per system</b>: minimal l, lT, t_solve in total and per horizon "
            "(l = 1, 2, ...), nodes (HiGHS reports them; OR-Tools' model_builder does not), model size at the "
            "last horizon, build time</summary>", "", _md(milp), "", "</details>", "",
            "**Minimal horizons**: the minimal-horizon methods prove l; the first-plan methods report the l they "
            "found", "", _md(tables["horizons"]),
            "", "**Big-M: what the support rows earn** (textbook big-M is `off`)", "", _md(tables["support_rows"]),
            "", "**Minimum effort at the minimal horizon** (objective=effort)", "", _md(tables["effort"]), "",
            "**The Pyomo GDP references** (build apart; twin: the direct builder's model of the same form)", "",
            _md(tables["reference"]), "", "**Branch-and-bound rules**", "", _md(tables["bnb_rules"]), "",
            "**Sequence-then-solve: what conflict learning earns** (k: LP-checked candidates; LPs: all, "
            "conflict LPs included)", "", _md(tables["sts_learning"]), "",
            "**The query sets, every configuration over every query** (cold; ranked within its track)", "",
            _md(tables["query_sets"]), "",
            "**First plan against minimal horizon on the query sets** (a first-plan method's l against bnb's "
            "proved l*)", "", _md(tables["first_plan_length"]), "",
            "**Replanning: one planner across each system's query set** (cold: each query alone; warm: the set "
            "in order through one planner that keeps its nogoods)", "", _md(tables["replanning"]), "",
            "**The libraries on the same queries**", "", _md(tables["decompositions"]), "",
            "**The field's peers: graphs of convex sets** (Drake, gcsopt; extended tier, 120 s; beside bnb, the "
            "fastest MILP and direct transcription on the swing-up)", "", _md(tables["peers"]), "",
            "**Scaling families** (exponent of t_solve in the library size m, rate per segment of fixed horizon "
            "l or of layers L; censored fit, 95 % bootstrap interval)", "", _md(tables["scaling"]), "",
            f"Plots: [performance profile]({plots}/performance-profile.png), swing-ups "
            + ", ".join(f"[{k}]({plots}/trajectory-system-{k}.png)" for k in SYSTEMS)
            + "; phase portraits " + ", ".join(f"[{k}]({plots}/phase-system-{k}.png)" for k in SYSTEMS) + ".",
            "", f"![performance profile]({plots}/performance-profile.png)", "",
            f"![scaling families]({plots}/scaling.png)", "",
            f"![libraries: coverage against rows, and what each costs in segments]({plots}/libraries.png)", "",
            f"![system 1 swing-up]({plots}/trajectory-system-1.png) ![system 1 phase]({plots}/phase-system-1.png)",
            "", README_END]
    start = text.index(README_START)
    end = text.index(README_END) + len(README_END)
    atomic_write(readme, text[:start] + "\n".join(body) + text[end:])
    return True
