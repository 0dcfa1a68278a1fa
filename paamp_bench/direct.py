"""The library's own price: the shortest swing-up found directly on W_d, with no library.

For l segments the unknowns are omega_1..omega_l (n each); the constraints are the
boundary states H(0) omega_1 = x0 and H(T) omega_l = xf, continuity H(T) omega_s =
H(0) omega_{s+1} (paper eq. (7)), the domain box, and the torque at the d sample times
|u(t_k, omega_s)| <= scale u_max (u = m l^2 g_k.omega + m g l sin(h_k.omega), smooth, so
its Jacobian is exact). SLSQP from `starts` random initial plans (a straight-line angle
profile from x0 to xf plus noise) looks for a feasible point; l = 1, 2, ... until one
is found. A found plan is re-checked here (torque at the samples, continuity, boundary),
so the result is an upper bound on the true minimal horizon on W_d; the gap to a
library's proved minimal l is what the decomposition costs. Not finding a plan at some l
proves nothing (a local solver).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Iterator

import numpy as np
from scipy.optimize import minimize

from .coverage import REFERENCE_DIR, direct_path
from .fsutil import atomic_write
from .systems import X0_DEFAULT, XF_DEFAULT, System

TOL = 1e-7


def _constraints(system: System, l: int, x0, xf, scale: float):
    seg, p, n = system.segment, system.segment.pendulum, system.n
    Hq, Hqdd, H0, HT = seg.sample_q_rows, seg.sample_qdd_rows, seg.H0, seg.HT
    u = scale * system.u_max
    # linear equalities E w = f: boundary and continuity
    E = np.zeros((2 * (l + 1), l * n))
    f = np.zeros(2 * (l + 1))
    E[0:2, :n], f[0:2] = H0, x0
    E[2:4, (l - 1) * n:], f[2:4] = HT, xf
    for s in range(l - 1):
        r = 4 + 2 * s
        E[r:r + 2, s * n:(s + 1) * n] = HT
        E[r:r + 2, (s + 1) * n:(s + 2) * n] = -H0

    def torque(w):
        W = w.reshape(l, n)
        return p.inertia * (W @ Hqdd.T) + p.gravity_torque * np.sin(W @ Hq.T)  # (l, d)

    def ineq(w):  # u - |u_k| >= 0 as two smooth rows per sample
        U = torque(w).ravel()
        return np.concatenate([u - U, u + U])

    def ineq_jac(w):
        W = w.reshape(l, n)
        d = len(Hq)
        J = np.zeros((l * d, l * n))
        cosq = np.cos(W @ Hq.T)  # (l, d)
        for s in range(l):
            J[s * d:(s + 1) * d, s * n:(s + 1) * n] = p.inertia * Hqdd + p.gravity_torque * cosq[s][:, None] * Hq
        return np.vstack([-J, J])

    return E, f, torque, ineq, ineq_jac


def attempts(system: System, l: int, starts: int = 30, scale: float = 1.0, seed: int = 0,
             x0=X0_DEFAULT, xf=XF_DEFAULT) -> Iterator[np.ndarray | None]:
    """One SLSQP run per start (seeded by seed, system and l): each yields its verified l-segment plan
    (l, n) on W_d (torque <= scale u_max at the samples, boundary, continuity, box), or None."""
    n = system.n
    x0, xf = np.asarray(x0, float), np.asarray(xf, float)
    E, f, torque, ineq, ineq_jac = _constraints(system, l, x0, xf, scale)
    lo, hi = np.tile(system.box_lower, l), np.tile(system.box_upper, l)
    rng = np.random.default_rng([seed, system.id, l])
    cons = [{"type": "eq", "fun": lambda w: E @ w - f, "jac": lambda w: E},
            {"type": "ineq", "fun": ineq, "jac": ineq_jac}]
    rate = (xf[0] - x0[0]) / (l * system.T)
    for _ in range(starts):
        w0 = np.zeros((l, n))
        w0[:, 0] = x0[0] + rate * system.T * np.arange(l) + rng.normal(0, 0.3, l)
        w0[:, 1:] = rate + rng.normal(0, 2.0, (l, n - 1))
        res = minimize(lambda w: 1e-3 * float(w @ w), np.clip(w0.ravel(), lo, hi), jac=lambda w: 2e-3 * w,
                       method="SLSQP", bounds=list(zip(lo, hi)), constraints=cons,
                       options={"maxiter": 300, "ftol": 1e-10})
        w = res.x
        ok = np.abs(E @ w - f).max() <= 1e-6 and np.abs(torque(w)).max() <= scale * system.u_max + TOL \
            and np.all(w >= lo - 1e-9) and np.all(w <= hi + 1e-9)
        yield w.reshape(l, n) if ok else None


def find_plan(system: System, l: int, starts: int = 30, scale: float = 1.0, seed: int = 0,
              x0=X0_DEFAULT, xf=XF_DEFAULT) -> np.ndarray | None:
    """The first verified l-segment plan (l, n) on W_d over the starts of `attempts`, or None."""
    return next((w for w in attempts(system, l, starts, scale, seed, x0, xf) if w is not None), None)


def shortest_direct_horizon(system: System, max_l: int = 12, starts: int = 30, scale: float = 1.0) -> dict:
    """The first l at which a plan is found directly on W_d (an upper bound on the true minimal horizon)."""
    t0 = time.perf_counter()
    for l in range(1, max_l + 1):
        plan = find_plan(system, l, starts, scale)
        if plan is not None:
            return {"system": system.id, "l": l, "lT": l * system.T, "torque_scale": scale, "starts": starts,
                    "seconds": round(time.perf_counter() - t0, 2), "plan": plan.tolist(),
                    "max_sample_torque": float(np.abs(system.segment.torque(plan)).max())}
    return {"system": system.id, "l": None, "torque_scale": scale, "starts": starts, "max_l": max_l,
            "seconds": round(time.perf_counter() - t0, 2)}


def write_direct(system: System, **kw) -> Path:
    out = {f"scale_{s:g}": shortest_direct_horizon(system, scale=s, **kw) for s in (1.0, 0.9)}
    REFERENCE_DIR.mkdir(parents=True, exist_ok=True)
    return atomic_write(direct_path(system.id), json.dumps(out, indent=1) + "\n")
