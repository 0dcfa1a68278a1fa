"""The pendulum and the Bezier-parameterised trajectory segment (docs/formats.md, "The pendulum and one segment").

A segment of duration T is parameterised by omega = [q0, c_0, ..., c_{N}],
N = n - 2, with

    qd(t)  = sum_i c_i b_{i,N}(t/T)                      (Bernstein basis)
    q(t)   = q0 + integral_0^t qd
           = q0 + T/(N+1) sum_i c_i sum_{j>i} b_{j,N+1}(t/T)
    qdd(t) = N/T sum_{i<N} (c_{i+1} - c_i) b_{i,N-1}(t/T)

so that the state x(t) = [q, qd] = H(t) omega is affine in omega (paper eq. (2))
and so is qdd. The torque by inverse dynamics is

    u(t, omega) = m l^2 qdd(t) + m g l sin(q(t)),

non-linear only through sin(q). The torque limit is enforced at d sample
times t_k = k T / (d - 1).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from scipy.integrate import solve_ivp
from scipy.special import comb

from .errors import InputError, require_finite


def bernstein(degree: int, s: np.ndarray) -> np.ndarray:
    """Bernstein basis b_{i,degree}(s) for i = 0..degree, shape (len(s), degree + 1)."""
    s = np.atleast_1d(np.asarray(s, dtype=float))[:, None]
    i = np.arange(degree + 1)[None, :]
    return comb(degree, i) * s**i * (1.0 - s) ** (degree - i)


@dataclass(frozen=True)
class Pendulum:
    """Point-mass pendulum, no damping; q measured from the stable equilibrium."""

    m: float = 0.1
    l: float = 1.0
    g: float = 9.81

    def __post_init__(self) -> None:
        for name in ("m", "l", "g"):
            value = getattr(self, name)
            require_finite(name, value)
            if value <= 0:
                raise InputError(f"{name} must be > 0, got {value}")

    @property
    def inertia(self) -> float:
        """m l^2, the coefficient of qdd in the torque."""
        return self.m * self.l**2

    @property
    def gravity_torque(self) -> float:
        """m g l, the coefficient of sin(q) in the torque."""
        return self.m * self.g * self.l

    def torque(self, q: np.ndarray, qdd: np.ndarray) -> np.ndarray:
        """Inverse dynamics u = m l^2 qdd + m g l sin(q)."""
        return self.inertia * qdd + self.gravity_torque * np.sin(q)

    def acceleration(self, q: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Forward dynamics qdd = (u - m g l sin q) / (m l^2)."""
        return (u - self.gravity_torque * np.sin(q)) / self.inertia


@dataclass(frozen=True)
class SegmentModel:
    """One trajectory segment: n parameters, duration T, d torque samples."""

    n: int
    T: float
    d: int
    pendulum: Pendulum = field(default_factory=Pendulum)

    def __post_init__(self) -> None:
        if isinstance(self.n, bool) or not isinstance(self.n, (int, np.integer)):
            raise InputError(f"n must be an integer, got {self.n!r}")
        if self.n < 3:
            raise InputError(f"n must be >= 3 (q0 plus a Bezier velocity of degree >= 1), got {self.n}")
        require_finite("T", self.T)
        if self.T <= 0:
            raise InputError(f"T must be > 0, got {self.T}")
        if isinstance(self.d, bool) or not isinstance(self.d, (int, np.integer)):
            raise InputError(f"d must be an integer, got {self.d!r}")
        if self.d < 2:
            raise InputError(f"d (torque sample count) must be >= 2, got {self.d}")

    @property
    def degree(self) -> int:
        """N = n - 2, the degree of the Bezier velocity curve."""
        return self.n - 2

    @cached_property
    def sample_times(self) -> np.ndarray:
        """t_k = k T / (d - 1), k = 0..d-1."""
        return np.linspace(0.0, self.T, self.d)

    def _s(self, t: np.ndarray) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t, dtype=float))
        require_finite("t", t.ravel())
        return t / self.T

    def q_rows(self, t: np.ndarray) -> np.ndarray:
        """Rows h with q(t) = h . omega, shape (len(t), n)."""
        s = self._s(t)
        N = self.degree
        b_up = bernstein(N + 1, s)  # (k, N+2)
        # integral_0^s b_{i,N} = 1/(N+1) sum_{j=i+1}^{N+1} b_{j,N+1}(s): a reversed cumulative sum
        tail = np.cumsum(b_up[:, ::-1], axis=1)[:, ::-1]  # tail[:, j] = sum_{j' >= j}
        rows = np.empty((len(s), self.n))
        rows[:, 0] = 1.0
        rows[:, 1:] = self.T / (N + 1) * tail[:, 1:]
        return rows

    def qd_rows(self, t: np.ndarray) -> np.ndarray:
        """Rows with qd(t) = row . omega, shape (len(t), n)."""
        s = self._s(t)
        rows = np.zeros((len(s), self.n))
        rows[:, 1:] = bernstein(self.degree, s)
        return rows

    def qdd_rows(self, t: np.ndarray) -> np.ndarray:
        """Rows with qdd(t) = row . omega: d/dt b_{i,N}(t/T) = N/T (b_{i-1,N-1} - b_{i,N-1})."""
        s = self._s(t)
        N = self.degree
        low = bernstein(N - 1, s)  # (k, N)
        rows = np.zeros((len(s), self.n))
        rows[:, 1 : N + 1] -= low  # -b_{i,N-1} for i = 0..N-1
        rows[:, 2 : N + 2] += low  # +b_{i-1,N-1} for i = 1..N
        return rows * (N / self.T)

    def H(self, t: np.ndarray) -> np.ndarray:
        """State matrices H(t), shape (len(t), 2, n), with x(t) = H(t) omega (paper eq. (2))."""
        return np.stack([self.q_rows(t), self.qd_rows(t)], axis=1)

    @cached_property
    def H0(self) -> np.ndarray:
        """H(0): x(0) = [q0, c_0] (closed form, so no rounding residue enters the LPs)."""
        H = np.zeros((2, self.n))
        H[0, 0] = 1.0
        H[1, 1] = 1.0
        return H

    @cached_property
    def HT(self) -> np.ndarray:
        """H(T): x(T) = [q0 + T/(n-1) sum c_i, c_{n-2}] (closed form)."""
        H = np.zeros((2, self.n))
        H[0, 0] = 1.0
        H[0, 1:] = self.T / (self.n - 1)
        H[1, -1] = 1.0
        return H

    @cached_property
    def sample_q_rows(self) -> np.ndarray:
        """q rows at the torque sample times, shape (d, n)."""
        return self.q_rows(self.sample_times)

    @cached_property
    def sample_qdd_rows(self) -> np.ndarray:
        """qdd rows at the torque sample times, shape (d, n)."""
        return self.qdd_rows(self.sample_times)

    def torque(self, omega: np.ndarray, t: np.ndarray | None = None) -> np.ndarray:
        """u(t, omega) for omegas of shape (..., n); t defaults to the sample times.

        Returns shape (..., len(t)).
        """
        omega = np.asarray(omega, dtype=float)
        if omega.shape[-1] != self.n:
            raise InputError(f"omega must have {self.n} entries, got shape {omega.shape}")
        if t is None:
            qr, qddr = self.sample_q_rows, self.sample_qdd_rows
        else:
            qr, qddr = self.q_rows(t), self.qdd_rows(t)
        return self.pendulum.torque(omega @ qr.T, omega @ qddr.T)

    def max_abs_torque(self, omega: np.ndarray) -> np.ndarray:
        """max_k |u(t_k, omega)| over the sample times, shape omega.shape[:-1]."""
        return np.abs(self.torque(omega)).max(axis=-1)

    def state(self, omega: np.ndarray, t: np.ndarray) -> np.ndarray:
        """x(t) = H(t) omega for one omega, shape (len(t), 2)."""
        return np.einsum("kan,n->ka", self.H(t), np.asarray(omega, dtype=float))

    def free_fall(self, x0: np.ndarray, t: np.ndarray | None = None, rtol: float = 1e-10) -> np.ndarray:
        """Integrate the unforced pendulum (u = 0) from x0; states at times t (default 65 points)."""
        require_finite("x0", x0)
        if t is None:
            t = np.linspace(0.0, self.T, 65)
        return simulate(self.pendulum, x0, lambda _t: 0.0, t, rtol=rtol)

    def fit_free_fall(self, x0: np.ndarray, points: int = 65) -> np.ndarray:
        """Fit omega to the free-fall (u = 0) trajectory from x0: the decomposition's seeds.

        Step 1: q0 and c_0 are fixed to x0 (x(0) exact) and the other control
        points minimise the least-squares error of [q, qd] against the
        integrated free fall at `points` times. Step 2: starting there,
        Gauss-Newton (scipy least_squares) on the ODE defect, i.e. the torque
        u(t, omega) = m l^2 qdd + m g l sin q at the same times, which is zero
        exactly on a free-fall trajectory. A low-degree Bezier curve cannot
        follow a fast free fall for a whole second, so step 2 keeps the seed
        deep inside W_d where step 1 alone would leave it outside.
        """
        from scipy.optimize import least_squares

        x0 = np.asarray(x0, dtype=float)
        require_finite("x0", x0)
        t = np.linspace(0.0, self.T, points)
        traj = self.free_fall(x0, t)
        rows = np.vstack([self.q_rows(t), self.qd_rows(t)])
        target = np.concatenate([traj[:, 0], traj[:, 1]])
        fixed = x0[:2].copy()
        rhs = target - rows[:, :2] @ fixed
        free, *_ = np.linalg.lstsq(rows[:, 2:], rhs, rcond=None)
        if self.n == 3:
            return np.concatenate([fixed, free])
        qr, qddr = self.q_rows(t), self.qdd_rows(t)
        p = self.pendulum

        def defect(z: np.ndarray) -> np.ndarray:
            w = np.concatenate([fixed, z])
            return p.inertia * (qddr @ w) + p.gravity_torque * np.sin(qr @ w)

        def jac(z: np.ndarray) -> np.ndarray:
            w = np.concatenate([fixed, z])
            full = p.inertia * qddr + p.gravity_torque * np.cos(qr @ w)[:, None] * qr
            return full[:, 2:]

        sol = least_squares(defect, free, jac=jac, method="lm", xtol=1e-12, ftol=1e-12)
        return np.concatenate([fixed, sol.x])

def simulate(
    pendulum: Pendulum,
    x0: np.ndarray,
    torque_of_t,
    t: np.ndarray,
    rtol: float = 1e-10,
    atol: float = 1e-12,
) -> np.ndarray:
    """Integrate qdd = (u(t) - m g l sin q) / (m l^2) with scipy's solve_ivp; states at t."""
    t = np.asarray(t, dtype=float)

    def rhs(time: float, x: np.ndarray) -> list[float]:
        return [x[1], float(pendulum.acceleration(x[0], torque_of_t(time)))]

    sol = solve_ivp(rhs, (float(t[0]), float(t[-1])), np.asarray(x0, dtype=float), t_eval=t,
                    method="DOP853", rtol=rtol, atol=atol)
    if not sol.success:  # pragma: no cover - DOP853 on a smooth ODE does not fail
        raise RuntimeError(f"ODE integration failed: {sol.message}")
    return sol.y.T
