"""The segment model: H(t), qdd, torque, free fall, ODE replay (docs/formats.md, "The pendulum and one segment")."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import quad

from paamp_bench.errors import InputError
from paamp_bench.model import Pendulum, SegmentModel, bernstein, simulate
from paamp_bench.systems import SYSTEMS, System


def omegas(n):
    return st.lists(st.floats(-6, 6, allow_nan=False), min_size=n, max_size=n).map(np.array)


@st.composite
def segment_and_omega(draw):
    n = draw(st.integers(3, 8))
    T = draw(st.sampled_from([0.3, 0.5, 1.0, 1.7]))
    return SegmentModel(n, T, 11), draw(omegas(n))


def test_bernstein_partition_of_unity():
    s = np.linspace(0, 1, 17)
    for N in range(0, 8):
        assert np.allclose(bernstein(N, s).sum(axis=1), 1.0)


@given(segment_and_omega(), st.floats(0.05, 0.95))
@settings(max_examples=150, deadline=None)
def test_q_derivative_is_qd_by_finite_differences(so, frac):
    seg, w = so
    t = frac * seg.T
    h = 1e-6 * seg.T
    dq = (seg.q_rows([t + h]) @ w - seg.q_rows([t - h]) @ w) / (2 * h)
    assert dq[0] == pytest.approx((seg.qd_rows([t]) @ w)[0], rel=1e-6, abs=1e-6)


@given(segment_and_omega(), st.floats(0.05, 0.95))
@settings(max_examples=150, deadline=None)
def test_qdd_is_derivative_of_qd(so, frac):
    seg, w = so
    t = frac * seg.T
    h = 1e-6 * seg.T
    dqd = (seg.qd_rows([t + h]) @ w - seg.qd_rows([t - h]) @ w) / (2 * h)
    assert dqd[0] == pytest.approx((seg.qdd_rows([t]) @ w)[0], rel=1e-5, abs=1e-5)


@given(segment_and_omega(), st.floats(0.0, 1.0))
@settings(max_examples=60, deadline=None)
def test_q_is_q0_plus_integral_of_qd(so, frac):
    seg, w = so
    t = frac * seg.T
    integral, _ = quad(lambda tt: float(seg.qd_rows([tt])[0] @ w), 0.0, t, epsabs=1e-12, epsrel=1e-12)
    assert float(seg.q_rows([t])[0] @ w) == pytest.approx(w[0] + integral, abs=1e-9)


@given(segment_and_omega())
@settings(max_examples=100, deadline=None)
def test_boundary_state_formulas(so):
    seg, w = so
    n = seg.n
    assert np.allclose(seg.H0 @ w, [w[0], w[1]])
    assert np.allclose(seg.HT @ w, [w[0] + seg.T / (n - 1) * w[1:].sum(), w[-1]])


@given(segment_and_omega(), omegas(8), st.floats(-3, 3), st.floats(-3, 3))
@settings(max_examples=50, deadline=None)
def test_state_is_affine_in_omega(so, w2full, a, b):
    seg, w1 = so
    w2 = w2full[: seg.n]
    t = np.linspace(0, seg.T, 7)
    lhs = seg.state(a * w1 + b * w2, t)
    assert np.allclose(lhs, a * seg.state(w1, t) + b * seg.state(w2, t), atol=1e-9)


@given(segment_and_omega())
@settings(max_examples=25, deadline=None)
def test_ode_replay_reproduces_H_omega(so):
    """Integrate qdd = (u - m g l sin q)/(m l^2) under u(t, omega): the state is H(t) omega."""
    seg, w = so
    t = np.linspace(0, seg.T, 21)
    planned = seg.state(w, t)
    sim = simulate(seg.pendulum, planned[0], lambda tt: float(seg.torque(w, np.array([tt]))[0]), t)
    assert np.abs(sim - planned).max() <= 1e-7 * max(1.0, np.abs(planned).max())


def test_torque_matches_inverse_dynamics_by_hand():
    seg = SegmentModel(5, 1.0, 11)
    w = np.array([0.3, 1.0, -0.5, 2.0, 0.25])
    t = np.array([0.37])
    q = seg.q_rows(t) @ w
    qdd = seg.qdd_rows(t) @ w
    p = Pendulum()
    assert seg.torque(w, t) == pytest.approx(0.1 * qdd + 0.1 * 9.81 * np.sin(q))
    assert p.inertia == pytest.approx(0.1) and p.gravity_torque == pytest.approx(0.981)


def test_sample_times():
    seg = SegmentModel(6, 0.5, 11)
    assert np.allclose(seg.sample_times, np.arange(11) * 0.05)


@pytest.mark.parametrize("n,T,bound", [(8, 0.5, 0.005), (6, 0.5, 0.05), (8, 1.0, 0.12)])
def test_fitted_free_fall_has_small_torque(n, T, bound):
    """Measured: max |u(t_k)| of the fit over |q0| <= 2.5, |qd0| <= 2 is 0.0017 (n=8, T=0.5),
    0.031 (n=6, T=0.5) and 0.082 (n=8, T=1); the bounds leave margin above those."""
    seg = SegmentModel(n, T, 11)
    worst = max(seg.max_abs_torque(seg.fit_free_fall([q, qd]))
                for q in np.linspace(-2.5, 2.5, 7) for qd in np.linspace(-2, 2, 5))
    assert worst <= bound


def test_free_fall_fit_improves_with_degree():
    x0 = [1.0, 1.5]
    res = [SegmentModel(n, 1.0, 11).max_abs_torque(SegmentModel(n, 1.0, 11).fit_free_fall(x0)) for n in (4, 6, 8)]
    assert res[0] > res[1] > res[2]


def test_free_fall_fit_starts_at_x0_and_rest_is_exact():
    seg = SegmentModel(6, 1.0, 11)
    w = seg.fit_free_fall([0.7, -1.2])
    assert np.allclose(seg.H0 @ w, [0.7, -1.2])
    assert np.allclose(seg.fit_free_fall([0.0, 0.0]), 0.0, atol=1e-12)
    assert seg.max_abs_torque(seg.fit_free_fall([np.pi, 0.0])) < 1e-9


def test_table_one():
    assert {k: (s.n, s.T, s.u_max) for k, s in SYSTEMS.items()} == {
        1: (5, 0.5, 0.5), 2: (5, 0.5, 0.6), 3: (5, 1, 0.5), 4: (5, 1, 0.6),
        5: (6, 0.5, 0.5), 6: (6, 0.5, 0.6), 7: (6, 1, 0.5), 8: (6, 1, 0.6)}


@pytest.mark.parametrize("kwargs,field", [
    (dict(n=2, T=1.0, d=11), "n"), (dict(n=5, T=0.0, d=11), "T"), (dict(n=5, T=-1.0, d=11), "T"),
    (dict(n=5, T=1.0, d=1), "d"), (dict(n=5, T=float("nan"), d=11), "T"), (dict(n=5.5, T=1.0, d=11), "n"),
])
def test_bad_segment_parameters_name_the_field(kwargs, field):
    with pytest.raises(InputError, match=rf"^{field}\b"):
        SegmentModel(**kwargs)


@pytest.mark.parametrize("u_max", [0.0, -0.5, float("nan"), float("inf")])
def test_bad_u_max(u_max):
    with pytest.raises(InputError, match="u_max"):
        System(99, 5, 1.0, u_max)


def test_nan_in_omega_or_state_is_refused():
    seg = SegmentModel(5, 1.0, 11)
    with pytest.raises(InputError, match="x0"):
        seg.fit_free_fall([float("nan"), 0.0])
    with pytest.raises(InputError, match="omega"):
        seg.torque(np.zeros(4))
