"""Small hand-built libraries whose answers are known (n = 3, T = 1, torque limit out of the way).

With omega = [q0, c0, c1]: x(0) = [q0, c0] and x(T) = [q0 + (c0 + c1)/2, c1]. Each polytope is a box.
"""

import numpy as np

from paamp_bench.library import PolytopeLibrary
from paamp_bench.systems import System

SYSTEM = System(0, 3, 1.0, 1e6)

# Committed files (libraries, query sets) were built on one CPU; numpy's OpenBLAS picks its kernels by CPU,
# so on another one the same code gives the same numbers to rounding only (seeds fitted by least squares
# differ in the last bit), and the steps downstream carry that further: an LP's solution to about 1e-8,
# a region grown by IRIS rounds, bisections and Clarabel to about 3e-3 (measured, an Intel build checked
# on an AMD machine). Comparisons with a committed file use these tolerances; bit-exact determinism is
# checked by building twice in one process.
ROUNDING = 1e-9  # relative: a closed-form computation on another CPU
SOLVED = 1e-6  # relative: what an LP solve returns on another CPU
ITERATED = 1e-2  # absolute: a region grown on another CPU (rows and offsets; measured up to 2.5e-3)


def assert_same_json(got, want, rel: float = ROUNDING, path: str = "") -> None:
    """got == want for JSON-like data, floats to within `rel` (relative, or absolute near 0); every key,
    string, int, bool and list length exactly."""
    if isinstance(want, dict):
        assert isinstance(got, dict) and sorted(got) == sorted(want), f"{path}: keys {sorted(got)} != {sorted(want)}"
        for k in want:
            assert_same_json(got[k], want[k], rel, f"{path}.{k}")
    elif isinstance(want, (list, tuple)):
        assert isinstance(got, (list, tuple)) and len(got) == len(want), f"{path}: lengths differ"
        for i, (g, w) in enumerate(zip(got, want)):
            assert_same_json(g, w, rel, f"{path}[{i}]")
    elif isinstance(want, float) and not isinstance(got, bool) and isinstance(got, (int, float)):
        assert abs(got - want) <= rel * max(1.0, abs(want)), f"{path}: {got!r} != {want!r}"
    else:
        assert type(got) is type(want) and got == want, f"{path}: {got!r} != {want!r}"


# the module each optional peer method needs (pip install 'paamp-bench[peers]'): its tests skip without it
PEER_MODULES = {"gcs-drake": "pydrake", "gcs-gcsopt": "gcsopt", "gcs-gcsopt-milp": "gcsopt"}


def box_library(boxes, system=SYSTEM) -> PolytopeLibrary:
    A, b, starts = [], [], [0]
    n = system.n
    for lo, hi in boxes:
        A += [np.eye(n), -np.eye(n)]
        b += [np.asarray(hi, float), -np.asarray(lo, float)]
        starts.append(starts[-1] + 2 * n)
    lib = PolytopeLibrary(system, np.vstack(A), np.concatenate(b), np.array(starts, dtype=np.int64),
                          {"method": "hand-built"})
    return lib


# P0 takes x0 = [0, 0] to about [0.5, 1]; P1 takes [0.5, 1] to about [1, 0].
START = ([-0.1, -0.1, 0.9], [0.1, 0.1, 1.1])
GOAL = ([0.4, 0.9, -0.1], [0.6, 1.1, 0.1])
# LOOP adds about 1 rad at qd = 1, and can follow itself; GOAL3 ends near [3, 0].
LOOP = ([0.4, 0.9, 0.9], [2.6, 1.1, 1.1])
GOAL3 = ([2.4, 0.9, -0.1], [2.6, 1.1, 0.1])
DECOY = ([-3.0, -3.0, -3.0], [-2.0, -2.0, -2.0])


def two_step():
    """Feasible at l = 2 only: START then GOAL reach xf = [1, 0]."""
    return box_library([DECOY, START, GOAL]), [0.0, 0.0], [1.0, 0.0]


def loop_needed():
    """The only plans repeat LOOP: START, LOOP, LOOP, GOAL3 (l = 4) reaches [3, 0]."""
    return box_library([START, LOOP, GOAL3, DECOY]), [0.0, 0.0], [3.0, 0.0]


def unreachable():
    """xf = [3, -2] is in no X_f: infeasible at every horizon."""
    return box_library([START, GOAL, LOOP]), [0.0, 0.0], [3.0, -2.0]
