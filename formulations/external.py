"""Any solver binary on the exported model files: the `external` method.

The MILP of each horizon (the builder's big-M with the mode-graph rows, as `bigm-graph-highs`; paper
eq. (7) with pi free) is written to an MPS file exactly as `export` writes it, the `command` template
is run on it as an argument list, without a shell (the file names are arguments, never pasted into a
shell string), under the horizon's remaining time budget, and the solution file it writes is read
back: HiGHS's solution format (`solution_format` "highs", what `highs --solution_file` and the
stand-in below write) or SCIP's (`write solution`, "scip"). The plan decoded from it is verified like
every other method's. A missing binary, a non-zero exit, a hang past the budget or an unreadable
solution file is an error row saying which.

Template fields: {model} (the MPS file), {solution} (the file the solver must write), {time_limit}
(seconds), {python} (this interpreter). The default runs this module as a command-line HiGHS
(`python -m formulations.external MODEL SOLUTION TIME_LIMIT`: highspy reads the file, solves, writes
the solution), because the highspy wheel ships no `highs` binary; with the binary installed,
`highs --model_file {model} --solution_file {solution} --time_limit {time_limit}` is the same run.
For SCIP: `scip -c "set limits time {time_limit}" -c "read {model}" -c optimize
-c "write solution {solution}" -c quit` with solution_format "scip".

t_solve of a horizon is the solver process's wall time (start-up and file read included: a user's
view of an external solver); writing the file is build time.
"""

from __future__ import annotations

import os
import shlex
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from paamp_bench.builder import ModelArrays
from paamp_bench.errors import InputError
from paamp_bench.lp import new_highs, pass_arrays, quiet_stdout

from .base import Option, Problem, Stopwatch, register
from .milp import MAX_HORIZON, MIN_HORIZON, SUPPORT_ROWS, HorizonOutcome, MilpFormulation, check_horizons

DEFAULT_COMMAND = "{python} -m formulations.external {model} {solution} {time_limit}"
FIELDS = ("model", "solution", "time_limit", "python")


def command_arguments(template: str, **fields) -> list[str]:
    """The template split like a POSIX shell would split it, then each argument formatted: the file
    names become whole arguments whatever characters they hold."""
    try:
        parts = shlex.split(template)
        return [p.format(**fields) for p in parts]
    except (ValueError, KeyError, IndexError) as exc:
        raise InputError(f"external option command {template!r}: {exc} (fields: "
                         + ", ".join("{" + f + "}" for f in FIELDS) + ")") from None


def read_highs_solution(text: str, ncol: int) -> tuple[str, np.ndarray | None]:
    """(status, x) from a HiGHS solution file: status feasible (a primal solution is stored), infeasible
    (model status Infeasible), timeout (no solution, time limit) or error."""
    lines = [line.strip() for line in text.splitlines()]
    status = lines[lines.index("Model status") + 1] if "Model status" in lines else ""
    primal = lines.index("# Primal solution values") if "# Primal solution values" in lines else -1
    stored = lines[primal + 1] if 0 <= primal < len(lines) - 1 else "None"
    if stored == "Feasible" and "# Columns " + str(ncol) in lines:  # a stored point that is not feasible is not a plan
        start = lines.index("# Columns " + str(ncol)) + 1
        x = np.array([float(line.split()[-1]) for line in lines[start:start + ncol]])
        return "feasible", x
    if status == "Infeasible":
        return "infeasible", None
    if status.startswith("Time limit"):
        return "timeout", None
    return "error", None


def read_scip_solution(text: str, names: list[str]) -> tuple[str, np.ndarray | None]:
    """(status, x) from SCIP's `write solution` file: variables not listed are zero."""
    head = text.splitlines()[0] if text else ""
    if "infeasible" in head:
        return "infeasible", None
    if "no solution" in text:
        return ("timeout" if "time limit" in head else "error"), None
    index = {n: i for i, n in enumerate(names)}
    x = np.zeros(len(names))
    for line in text.splitlines()[1:]:
        parts = line.split()
        if len(parts) >= 2 and parts[0] in index:
            x[index[parts[0]]] = float(parts[1])
    return "feasible", x


class ExternalMilp(MilpFormulation):
    name = "external"
    description = "big-M + mode-graph MILP written as MPS and solved by any command-line solver (default: HiGHS)"
    solver = "external"
    form, graph_aware = "bigm", True
    options = (MAX_HORIZON, MIN_HORIZON, SUPPORT_ROWS,
               Option("objective", "str", "feasibility", "the paper's CSP (the only objective offered here)",
                      choices=("feasibility",)),
               Option("command", "str", DEFAULT_COMMAND, "the solver's command line, fields {model} {solution} "
                                                        "{time_limit} {python}; run without a shell"),
               Option("solution_format", "str", "highs", "the solution file's format", choices=("highs", "scip")))

    @classmethod
    def check_options(cls, opts: dict) -> None:
        check_horizons(cls.name, opts)
        command_arguments(opts["command"], model="m", solution="s", time_limit=1, python="p")

    def solver_version(self) -> str:
        from paamp_bench.lp import highs_version

        return f"command line (default: HiGHS stand-in on highspy {highs_version()})"

    def solve_arrays(self, model: ModelArrays, time_limit: float, problem: Problem) -> HorizonOutcome:
        opts = self.resolve_options(problem.options)
        with tempfile.TemporaryDirectory(prefix="paamp-external-") as tmp:
            lc = Stopwatch()
            path, solution = Path(tmp) / "model.mps", Path(tmp) / "model.sol"
            h = new_highs()
            pass_arrays(h, model.c, model.A, model.row_lo, model.row_hi, model.col_lo, model.col_hi,
                        model.integrality)
            with quiet_stdout():
                h.writeModel(str(path))
            load_ms = lc.ms
            args = command_arguments(opts["command"], model=str(path), solution=str(solution),
                                     time_limit=f"{time_limit:.3f}", python=sys.executable)
            sc = Stopwatch()
            try:
                done = subprocess.run(args, capture_output=True, text=True, errors="replace",
                                      timeout=time_limit + 10.0, env={**os.environ, "PYTHONPATH": _package_path()})
            except FileNotFoundError:
                return HorizonOutcome("error", sc.ms, load_ms, message=f"solver binary not found: {args[0]}")
            except subprocess.TimeoutExpired:
                return HorizonOutcome("timeout", sc.ms, load_ms, message="the solver ran past its time limit; killed")
            except OSError as exc:  # not executable, and the like
                return HorizonOutcome("error", sc.ms, load_ms, message=f"cannot run {args[0]}: {exc}")
            t = sc.ms
            # the highs binary exits with its run status: 1 (a warning) on a time limit, with the solution
            # file written; any other non-zero exit, or 1 without a solution file, is a failure
            if done.returncode != 0 and not (done.returncode == 1 and solution.is_file()):
                tail = (done.stderr or done.stdout).strip().splitlines()[-1:] or ["no output"]
                return HorizonOutcome("error", t, load_ms, message=f"exit code {done.returncode}: {tail[0]}")
            if not solution.is_file():
                return HorizonOutcome("error", t, load_ms, message="the solver wrote no solution file")
            try:
                text = solution.read_text()
            except (OSError, UnicodeDecodeError) as exc:
                return HorizonOutcome("error", t, load_ms, message=f"unreadable solution file: {exc}")
            if opts["solution_format"] == "highs":
                status, x = read_highs_solution(text, model.A.shape[1])
            else:
                status, x = read_scip_solution(text, [f"c{j}" for j in range(model.A.shape[1])])
        return HorizonOutcome(status, t, load_ms, x=x,
                              message="" if status != "error" else "unreadable solution file")


if __name__ != "__main__":  # run as the stand-in, the package has registered it already
    register(ExternalMilp)


def _package_path() -> str:
    """PYTHONPATH for a child that runs this module: the project root first, then the caller's path."""
    root = str(Path(__file__).resolve().parent.parent)
    return os.pathsep.join([root] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p])


def main(argv: list[str]) -> int:
    """The HiGHS stand-in: `python -m formulations.external MODEL SOLUTION TIME_LIMIT`."""
    if len(argv) != 3:
        print("usage: python -m formulations.external MODEL SOLUTION TIME_LIMIT", file=sys.stderr)
        return 2
    import highspy

    h = new_highs()
    if h.readModel(argv[0]) == highspy.HighsStatus.kError:
        print(f"cannot read model file {argv[0]}", file=sys.stderr)
        return 2
    h.setOptionValue("time_limit", float(argv[2]))
    h.setOptionValue("mip_rel_gap", 0.0)
    h.setOptionValue("threads", 1)
    h.run()
    h.writeSolution(argv[1], 0)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
