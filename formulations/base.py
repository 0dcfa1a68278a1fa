"""The one small interface every solving method implements, and the registry that finds them.

A formulation turns a `Problem` (library, mode graph, x0, xf, limits,
options) into a `Result`. `Formulation.run` wraps `solve` with the
verifier: a result is reported as solved only if the independent check of
`paamp_bench.verify` passes; otherwise its status becomes error with the
verifier's findings. Register a new method with `@register`.

Each method declares its options as a typed schema (`Option`): name, type,
default, range or choices, one-line help. `Formulation.resolve_options` parses
strictly (a boolean is JSON true/false only; an integer option takes 3 or 3.0,
never 3.5 or "3") and fills every default in, so that one resolved dictionary
names one configuration: it is what a results record's key holds.
"""

from __future__ import annotations

import time
import traceback
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any, ClassVar

import numpy as np

from paamp_bench.builder import effort
from paamp_bench.errors import InputError, require_finite
from paamp_bench.graph import ModeGraph, mode_graph
from paamp_bench.library import PolytopeLibrary
from paamp_bench.records import Result
from paamp_bench.verify import verify_plan

REGISTRY: dict[str, type["Formulation"]] = {}
# The question a method answers, declared on its class and written into every record. "first plan":
# any admissible plan (of at most the stated length); "minimal horizon": a plan of the fewest segments,
# proved minimal. The report never ranks methods of different tracks together.
FIRST_PLAN, MINIMAL_HORIZON = "first plan", "minimal horizon"
TRACKS = (FIRST_PLAN, MINIMAL_HORIZON)
DEFAULT_TIME_LIMIT = 60.0


def register(cls: type["Formulation"]) -> type["Formulation"]:
    """Class decorator: make a formulation available by its `name`."""
    if not getattr(cls, "name", None):
        raise TypeError(f"{cls.__name__} needs a name")
    if cls.track not in TRACKS:
        raise TypeError(f"{cls.__name__}.track must be one of {TRACKS}, got {cls.track!r}")
    if cls.name in REGISTRY and REGISTRY[cls.name] is not cls:
        raise ValueError(f"method name {cls.name!r} registered twice")
    REGISTRY[cls.name] = cls
    return cls


def get_method(name: str) -> "Formulation":
    if name not in REGISTRY:
        raise InputError(f"unknown method {name!r}: available methods are {', '.join(sorted(REGISTRY))}")
    return REGISTRY[name]()


OPTION_TYPES = {"bool": bool, "int": int, "float": float, "str": str}


@dataclass(frozen=True)
class Option:
    """One declared option of a method: parsed strictly, normalised (an int option's 9.0 is 9)."""

    name: str
    type: str  # one of OPTION_TYPES
    default: Any
    help: str
    minimum: float | None = None  # inclusive
    maximum: float | None = None  # inclusive
    exclusive_minimum: bool = False  # minimum itself not allowed (a positive float)
    choices: tuple[str, ...] | None = None

    def allowed(self) -> str:
        """The allowed values in words, for error messages and --help."""
        if self.type == "bool":
            return "true or false"
        if self.choices:
            return "one of " + ", ".join(self.choices)
        low = "" if self.minimum is None else f"{'>' if self.exclusive_minimum else '>='} {self.minimum:g}"
        high = "" if self.maximum is None else f"<= {self.maximum:g}"
        bounds = " and ".join(b for b in (low, high) if b)
        return f"{'an integer' if self.type == 'int' else 'a number'}{' ' + bounds if bounds else ''}"

    def parse(self, value: Any, method: str) -> Any:
        """The normalised value, or InputError naming the method, the option and what it allows."""
        def bad() -> InputError:
            return InputError(f"{method} option {self.name} must be {self.allowed()}, got {value!r}")

        if self.type == "bool":
            if not isinstance(value, bool):
                raise bad()
            return value
        if self.type == "str":
            if not isinstance(value, str) or (self.choices and value not in self.choices):
                raise bad()
            return value
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
            raise bad()
        if self.type == "int":
            if int(value) != value:
                raise bad()
            value = int(value)
        else:
            value = float(value)
        if self.minimum is not None and (value < self.minimum or (self.exclusive_minimum and value == self.minimum)):
            raise bad()
        if self.maximum is not None and value > self.maximum:
            raise bad()
        return value

    def to_json(self) -> dict:
        return {"name": self.name, "type": self.type, "default": self.default, "allowed": self.allowed(),
                "help": self.help}


@dataclass
class Problem:
    """A planning query on one library: reach xf from x0 with segments from the library's polytopes."""

    library: PolytopeLibrary
    x0: np.ndarray
    xf: np.ndarray
    time_limit: float = DEFAULT_TIME_LIMIT
    max_candidates: int | None = None
    options: dict = field(default_factory=dict)
    graph_estimator: str = "box-mc"
    graph_cache: bool = True
    # what a planner keeps across the queries it answers on this library (`paamp_bench.planner`): each
    # method files its own facts under its name; None is a cold solve (nothing carried in or out)
    memory: dict | None = field(default=None, repr=False)
    prebuilt_graph: ModeGraph | None = field(default=None, repr=False)  # a planner's graph, built once

    def __post_init__(self) -> None:
        self.x0 = np.asarray(self.x0, dtype=float)
        self.xf = np.asarray(self.xf, dtype=float)
        for name in ("x0", "xf"):
            v = getattr(self, name)
            if v.shape != (2,):
                raise InputError(f"{name} must be two numbers (q, qd), got {v.tolist()}")
            require_finite(name, v)
            system = self.library.system
            if not (system.box_lower[0] <= v[0] <= system.box_upper[0]) or abs(v[1]) > system.c_max:
                raise InputError(f"{name} = {v.tolist()} is outside the domain of system {system.id}: "
                                 f"q in [{system.box_lower[0]:.4f}, {system.box_upper[0]:.4f}], "
                                 f"|qd| <= {system.c_max:g}")
        require_finite("time_limit", self.time_limit)
        if self.time_limit <= 0:
            raise InputError(f"time_limit must be > 0 seconds, got {self.time_limit}")
        if self.max_candidates is not None and (isinstance(self.max_candidates, bool)
                                                or int(self.max_candidates) != self.max_candidates
                                                or self.max_candidates < 1):
            raise InputError(f"max_candidates must be a positive integer, got {self.max_candidates}")

    @cached_property
    def graph(self) -> ModeGraph:
        if self.prebuilt_graph is not None:
            return self.prebuilt_graph
        return mode_graph(self.library, self.graph_estimator, cache=self.graph_cache)

    def recall(self, owner: str) -> dict:
        """The facts `owner` (a method name) kept from earlier queries on this library: the planner's
        store when the problem has one, else a fresh dictionary (a cold solve learns for itself only)."""
        if self.memory is None:
            return {}
        if self.memory.setdefault("library_sha256", self.library.sha256) != self.library.sha256:
            raise InputError("a planner's memory holds facts of another library: one planner per library")
        return self.memory.setdefault(owner, {})


class Formulation(ABC):
    """One solving method. Subclasses set `name`, `description` and implement `solve`."""

    name: ClassVar[str] = ""
    description: ClassVar[str] = ""
    solver: ClassVar[str] = ""
    track: ClassVar[str] = MINIMAL_HORIZON
    library_free: ClassVar[bool] = False  # plans on W_d itself: no polytope sequence, verified on W_d
    code_files: ClassVar[tuple[str, ...]] = ()  # modules outside formulations/ the method runs (staleness)
    options: ClassVar[tuple[Option, ...]] = ()

    def __init__(self) -> None:
        self._compiled: dict = {}  # library sha256 -> (library, FormulationBuilder)

    @classmethod
    def resolve_options(cls, given: dict) -> dict:
        """Every declared option, parsed strictly, defaults filled in; unknown names refused."""
        if not isinstance(given, dict):
            raise InputError(f"{cls.name} options must be a JSON object, got {given!r}")
        schema = {o.name: o for o in cls.options}
        unknown = sorted(set(given) - set(schema))
        if unknown:
            raise InputError(f"unknown {cls.name} option(s) {unknown}: valid are {sorted(schema) or 'none'}")
        resolved = {name: o.parse(given.get(name, o.default), cls.name) for name, o in schema.items()}
        cls.check_options(resolved)
        return resolved

    @classmethod
    def check_options(cls, opts: dict) -> None:
        """Checks across options (for example lmax >= lmin); raise InputError. None by default."""

    @classmethod
    def schema_json(cls) -> dict:
        return {"name": cls.name, "description": cls.description, "solver": cls.solver, "track": cls.track,
                "options": [o.to_json() for o in cls.options]}

    @abstractmethod
    def solve(self, problem: Problem) -> Result:
        """Solve without verification (run() verifies)."""

    def compiled(self, library: PolytopeLibrary):
        """The library compiled by the shared builder, kept per library hash on this method object.

        A planner answers many queries on one library; compiling it (per-polytope CSR blocks,
        bounding boxes, big-M values) is build time, paid once, not per query.
        """
        from paamp_bench.builder import FormulationBuilder

        cache = self._compiled
        if library.sha256 not in cache or cache[library.sha256][0] is not library:
            cache[library.sha256] = (library, FormulationBuilder(library))
        return cache[library.sha256][1]

    def solver_version(self) -> str:
        """The solver's version string (highspy's for solver "highs"); overridden by other backends."""
        if self.solver == "highs":
            from paamp_bench.lp import highs_version

            return highs_version()
        return ""

    def base_result(self, problem: Problem, status: str, settings: dict, **kw) -> Result:
        lib = problem.library
        return Result(system=lib.system.to_json(), method=self.name, settings=settings, status=status,
                      x0=problem.x0.tolist(), xf=problem.xf.tolist(), library=str(lib.path or ""),
                      library_sha256=lib.sha256, solver=self.solver, solver_version=self.solver_version(),
                      track=self.track, **kw)

    def run(self, problem: Problem) -> Result:
        """solve() then verify; exceptions in a backend become status error, not a traceback."""
        options = self.resolve_options(problem.options)  # bad options are the user's: InputError, not a result
        try:
            result = self.solve(problem)
        except InputError:
            raise
        except Exception as exc:  # a backend failure is a result, not a crash
            return self.base_result(problem, "error", dict(options, time_limit=problem.time_limit),
                                    message=f"{type(exc).__name__}: {exc} | "
                                            + traceback.format_exc(limit=2).strip().splitlines()[-1])
        if result.sequence or (self.library_free and result.omegas):
            sequence = None if self.library_free else result.sequence
            check = verify_plan(problem.library, problem.x0, problem.xf, sequence, result.omegas)
            result.verification = check.to_dict()
            result.plan_effort = effort(result.omegas)
            if result.status == "solved" and not check.ok:
                result.status = "error"
                result.message = "verification failed: " + "; ".join(check.failures)
        elif result.status == "solved":
            result.status = "error"
            result.message = "solver reported success without a trajectory"
        if result.l is not None and result.lT is None:
            result.lT = result.l * float(problem.library.system.T)
        return result


class Stopwatch:
    """Monotonic wall-clock timer in milliseconds."""

    def __init__(self) -> None:
        self.start = time.perf_counter()

    @property
    def ms(self) -> float:
        return (time.perf_counter() - self.start) * 1e3

    def expired(self, seconds: float) -> bool:
        return time.perf_counter() - self.start >= seconds

