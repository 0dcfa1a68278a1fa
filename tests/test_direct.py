"""The direct search on W_d: found plans checked independently (boundary, continuity, sampled torque, ODE)."""

import numpy as np
import pytest

from paamp_bench.direct import _constraints, find_plan
from paamp_bench.model import simulate
from paamp_bench.systems import SYSTEMS, X0_DEFAULT, XF_DEFAULT


@pytest.mark.parametrize("system_id,l,scale", [(8, 3, 1.0), (3, 4, 0.9)])
def test_found_plan_is_a_swing_up_on_w_d(system_id, l, scale):
    s = SYSTEMS[system_id]
    seg = s.segment
    W = find_plan(s, l, starts=30, scale=scale)
    assert W is not None and W.shape == (l, s.n)
    assert np.allclose(seg.H0 @ W[0], X0_DEFAULT, atol=1e-6) and np.allclose(seg.HT @ W[-1], XF_DEFAULT, atol=1e-6)
    for a, b in zip(W[:-1], W[1:]):
        assert np.allclose(seg.HT @ a, seg.H0 @ b, atol=1e-6)
    assert np.abs(seg.torque(W)).max() <= scale * s.u_max + 1e-6
    assert s.in_box(W).all()
    # the planned torque reproduces the planned states (ODE replay, segment by segment)
    t = np.linspace(0, s.T, 41)
    for w in W:
        sim = simulate(seg.pendulum, seg.H0 @ w, lambda tt, w=w: float(seg.torque(w, np.array([tt]))[0]), t)
        assert np.abs(sim - seg.state(w, t)).max() < 1e-6


def test_torque_jacobian_against_finite_differences(rng):
    s = SYSTEMS[5]
    E, f, torque, ineq, ineq_jac = _constraints(s, 3, np.array(X0_DEFAULT), np.array(XF_DEFAULT), 1.0)
    w = rng.normal(0, 2, 3 * s.n)
    J = ineq_jac(w)
    h = 1e-6
    fd = np.column_stack([(ineq(w + h * e) - ineq(w - h * e)) / (2 * h) for e in np.eye(len(w))])
    assert np.allclose(J, fd, atol=1e-6)


def test_too_short_a_horizon_finds_nothing():
    assert find_plan(SYSTEMS[1], 1, starts=5) is None  # one half-second segment cannot swing up at 0.5 Nm
