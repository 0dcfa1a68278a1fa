"""Independent verification of a planned trajectory (issue "trust"; the `verification` object of
docs/formats.md, "Solution JSON").

A plan (sequence pi, omegas) on a library passes when, within the stated
tolerances,

- boundary: |H(0) omega_1 - x0|, |H(T) omega_l - xf| <= TOL_STATE;
- continuity: |H(T) omega_s - H(0) omega_{s+1}| <= TOL_STATE at every junction;
- torque at the sample times: |u(t_k, omega_s)| <= u_max + TOL_TORQUE;
- membership: A_{pi_s} omega_s <= b_{pi_s} + TOL_MEMBER (a library-free plan: the domain box);
- replay: integrating the pendulum ODE under the planned torque u(t, omega_s),
  segment by segment from the plan's own start state of each segment,
  reproduces x(t) = H(t) omega_s to TOL_REPLAY (relative to the state scale).

Reported beside it: the full-horizon replay from x0 alone (the open-loop
drift, which grows near the unstable top and is not a pass criterion) and
the dense-time torque between the samples (the paper enforces the limit only
at samples).

Nothing here reuses a formulation's code: it reads the library rows and the
model's H(t) and torque, and scipy's ODE solver.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from .library import PolytopeLibrary
from .model import simulate

TOL_STATE = 1e-6
TOL_TORQUE = 1e-6
TOL_MEMBER = 1e-6
TOL_REPLAY = 1e-6
DENSE_POINTS = 201


@dataclass
class Verification:
    ok: bool
    boundary_error: float
    continuity_error: float
    max_sample_torque: float
    membership_violation: float
    replay_error: float
    full_replay_error: float
    dense_max_torque: float
    dense_excess: float
    failures: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        return asdict(self)


def verify_plan(library: PolytopeLibrary, x0, xf, sequence, omegas) -> Verification:
    """Check a plan against the library, the model and an ODE replay (see module docstring). With sequence
    None the plan is library-free (direct transcription): membership is then the system's domain box."""
    system = library.system
    seg = system.segment
    free = sequence is None  # a library-free plan (direct transcription): checked on W_d and the box
    try:
        W = np.asarray(omegas, dtype=float)
        seq = list(range(len(W))) if free else [int(i) for i in sequence]
    except (TypeError, ValueError):  # ragged or non-numeric: a malformed plan, not a crash
        W, seq = np.empty((0, 0)), []
    failures: list[str] = []
    if W.ndim != 2 or W.shape[1] != system.n or len(seq) != len(W) or len(seq) == 0:
        return Verification(False, np.inf, np.inf, np.inf, np.inf, np.inf, np.inf, np.inf, np.inf,
                            ["plan has the wrong shape"])
    if not np.all(np.isfinite(W)):
        return Verification(False, np.inf, np.inf, np.inf, np.inf, np.inf, np.inf, np.inf, np.inf,
                            ["plan contains NaN or inf"])
    if not free and any(i < 0 or i >= library.m for i in seq):
        return Verification(False, np.inf, np.inf, np.inf, np.inf, np.inf, np.inf, np.inf, np.inf,
                            ["plan names a polytope that is not in the library"])
    x0 = np.asarray(x0, float)
    xf = np.asarray(xf, float)
    starts = W @ seg.H0.T
    ends = W @ seg.HT.T
    boundary = float(max(np.abs(starts[0] - x0).max(), np.abs(ends[-1] - xf).max()))
    continuity = float(np.abs(ends[:-1] - starts[1:]).max()) if len(W) > 1 else 0.0
    sample_torque = float(seg.max_abs_torque(W).max())
    if free:  # no polytope: the domain box is the set the plan must lie in
        member = float(max(np.max(W - system.box_upper), np.max(system.box_lower - W)))
    else:
        member = max(float(np.max(library.polytope(i)[0] @ w - library.polytope(i)[1])) for i, w in zip(seq, W))
    # replay each segment from its own planned start state
    t = np.linspace(0.0, seg.T, 41)
    replay = 0.0
    for w in W:
        planned = seg.state(w, t)
        u_of_t = lambda tt, w=w: float(seg.torque(w, np.array([tt]))[0])  # noqa: E731
        sim = simulate(seg.pendulum, planned[0], u_of_t, t)
        scale = max(1.0, float(np.abs(planned).max()))
        replay = max(replay, float(np.abs(sim - planned).max()) / scale)
    # open-loop replay of the whole horizon from x0
    full = 0.0
    x = x0.copy()
    for w in W:
        planned = seg.state(w, t)
        u_of_t = lambda tt, w=w: float(seg.torque(w, np.array([tt]))[0])  # noqa: E731
        sim = simulate(seg.pendulum, x, u_of_t, t)
        full = max(full, float(np.abs(sim - planned).max()))
        x = sim[-1]
    dense_t = np.linspace(0.0, seg.T, DENSE_POINTS)
    dense = float(np.abs(seg.torque(W, dense_t)).max())
    checks = [
        (boundary <= TOL_STATE, f"boundary error {boundary:.2e} > {TOL_STATE:g}"),
        (continuity <= TOL_STATE, f"continuity error {continuity:.2e} > {TOL_STATE:g}"),
        (sample_torque <= system.u_max + TOL_TORQUE,
         f"sample torque {sample_torque:.6f} > u_max {system.u_max:g} + {TOL_TORQUE:g}"),
        (member <= TOL_MEMBER, f"omega outside its {'domain box' if free else 'polytope'} by {member:.2e} > "
                               f"{TOL_MEMBER:g}"),
        (replay <= TOL_REPLAY, f"ODE replay error {replay:.2e} > {TOL_REPLAY:g}"),
    ]
    failures = [msg for ok, msg in checks if not ok]
    return Verification(not failures, boundary, continuity, sample_torque, member, replay, full, dense,
                        max(0.0, dense - system.u_max), failures)
