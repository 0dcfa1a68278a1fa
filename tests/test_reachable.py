"""Goal sets (paamp_bench/reachable.py): the states a found sequence reaches, checked by LPs."""

import numpy as np
import pytest

from formulations import Problem, get_method
from paamp_bench.builder import FormulationBuilder, SequenceLP
from paamp_bench.library import default_library_path, load_library
from paamp_bench.reachable import goal_set

X0, XF = np.array([0.0, 0.0]), np.array([np.pi, 0.0])


@pytest.mark.parametrize("sid", [3, 8])
def test_goal_set_of_the_swing_up_plan(sid):
    """The polygon holds the plan's own xf; each vertex is reached by the same sequence (its LP with that
    goal is feasible) and a point 1e-3 outside an edge is not (the projection is exact, not inflated)."""
    lib = load_library(default_library_path(sid), sid)
    r = get_method("sts").run(Problem(lib, X0, XF, options={"lmax": 9}))
    assert r.status == "solved"
    V = goal_set(lib, r.sequence, X0)
    assert len(V) >= 3
    edges = np.roll(V, -1, axis=0) - V
    normals = np.stack([edges[:, 1], -edges[:, 0]], axis=1)  # outward for a CCW polygon
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    assert np.all(np.einsum("ij,ij->i", normals, XF - V) <= 1e-6)  # xf inside
    lp = SequenceLP(FormulationBuilder(lib))
    for v in V[:: max(1, len(V) // 4)]:
        assert lp.solve(r.sequence, X0, v)[0]
    mid = 0.5 * (V + np.roll(V, -1, axis=0))
    for p, nrm in list(zip(mid, normals))[:: max(1, len(V) // 4)]:
        assert not lp.solve(r.sequence, X0, p + 1e-3 * nrm)[0]
