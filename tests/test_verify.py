"""The independent verifier rejects bad plans, and run() turns a "solved" plan that fails it into an error.

The plans are hand-made on the two-step box library of handbuilt.py (n = 3, T = 1: omega = [q0, c0, c1],
x(0) = [q0, c0], x(T) = [q0 + (c0 + c1) / 2, c1]). The good plan START [0, 0, 1] then GOAL [0.5, 1, 0]
goes from [0, 0] through [0.5, 1] to [1, 0]; each doctored plan breaks exactly one property and keeps
the others, so the verifier must report that one failure and no other.
"""

import numpy as np
import pytest

import handbuilt
from formulations import Problem
from formulations.base import Formulation
from paamp_bench.systems import System
from paamp_bench.verify import TOL_STATE, verify_plan

X0, XF = [0.0, 0.0], [1.0, 0.0]
SEQUENCE = [1, 2]  # START, GOAL of handbuilt.two_step (0 is the far-away DECOY)
GOOD = [[0.0, 0.0, 1.0], [0.5, 1.0, 0.0]]


@pytest.fixture
def lib():
    return handbuilt.two_step()[0]


def _only_failure(check, needle):
    assert not check.ok
    assert len(check.failures) == 1, check.failures
    assert needle in check.failures[0], check.failures


def test_the_good_plan_passes(lib):
    """The control: without it, every rejection below could be a verifier that rejects everything."""
    check = verify_plan(lib, X0, XF, SEQUENCE, GOOD)
    assert check.ok and check.failures == []
    assert check.boundary_error == 0.0 and check.continuity_error == 0.0
    assert check.membership_violation < 0 and check.replay_error < 1e-9


def test_broken_continuity_is_rejected(lib):
    """Segment 2 starts at [0.54, 0.92] instead of [0.5, 1] but still ends at xf, inside GOAL."""
    delta = 0.04
    W = [GOOD[0], [0.5 + delta, 1.0 - 2 * delta, 0.0]]
    check = verify_plan(lib, X0, XF, SEQUENCE, W)
    _only_failure(check, "continuity error")
    assert check.continuity_error == pytest.approx(2 * delta)
    # a jump just above the tolerance is caught too, one just below it is not
    for jump, ok in ((10 * TOL_STATE, False), (0.1 * TOL_STATE, True)):
        W = [GOOD[0], [0.5 + jump, 1.0 - 2 * jump, 0.0]]
        assert verify_plan(lib, X0, XF, SEQUENCE, W).ok is ok, jump


def test_omega_outside_its_polytope_is_rejected(lib):
    """The same omegas, but the plan claims START for the second segment (GOAL's omega is outside START)."""
    check = verify_plan(lib, X0, XF, [1, 1], GOOD)
    _only_failure(check, "omega outside its polytope")
    # [0.5, 1, 0] is 0.4 beyond START's q0 <= 0.1 (and c0 <= 0.1, c1 >= 0.9): the worst row is off by 0.9
    assert check.membership_violation == pytest.approx(0.9)


def test_torque_violation_is_rejected():
    """The good plan under a torque limit below its peak sample torque (about 0.725 N m)."""
    ok_lib = handbuilt.box_library([handbuilt.DECOY, handbuilt.START, handbuilt.GOAL], System(0, 3, 1.0, 0.8))
    assert verify_plan(ok_lib, X0, XF, SEQUENCE, GOOD).ok
    tight = handbuilt.box_library([handbuilt.DECOY, handbuilt.START, handbuilt.GOAL], System(0, 3, 1.0, 0.7))
    check = verify_plan(tight, X0, XF, SEQUENCE, GOOD)
    _only_failure(check, "sample torque")
    assert "u_max 0.7" in check.failures[0]
    assert 0.7 < check.max_sample_torque < 0.8


def test_wrong_end_state_is_rejected(lib):
    check = verify_plan(lib, X0, [1.0, 0.3], SEQUENCE, GOOD)
    _only_failure(check, "boundary error")
    assert check.boundary_error == pytest.approx(0.3)


def test_wrong_start_state_is_rejected(lib):
    check = verify_plan(lib, [0.0, -0.05], XF, SEQUENCE, GOOD)
    _only_failure(check, "boundary error")
    assert check.boundary_error == pytest.approx(0.05)


@pytest.mark.parametrize("sequence,omegas,needle", [
    ([1, 2], [GOOD[0]], "wrong shape"),
    ([1, 2], [w[:2] for w in GOOD], "wrong shape"),
    ([], [], "wrong shape"),
    ([1, 2], [GOOD[0], list(GOOD[1])[:2]], "wrong shape"),  # ragged: segments of different lengths
    ([1, 2], [GOOD[0], [0.5, np.nan, 0.0]], "NaN or inf"),
    ([1, 3], GOOD, "not in the library"),
    ([-1, 2], GOOD, "not in the library"),
])
def test_malformed_plans_are_rejected(lib, sequence, omegas, needle):
    check = verify_plan(lib, X0, XF, sequence, omegas)
    assert not check.ok and len(check.failures) == 1 and needle in check.failures[0]


# ---- run(): a solved result that fails verification is an error -------------------------------------
class _Doctored(Formulation):
    """Reports "solved" with whatever plan it is given (not registered: a test double)."""

    name = "doctored"
    solver = "none"

    def __init__(self, sequence, omegas):
        self.plan = (sequence, omegas)

    def solve(self, problem):
        sequence, omegas = self.plan
        return self.base_result(problem, "solved", {}, sequence=list(sequence), omegas=[list(w) for w in omegas],
                                l=len(sequence))


def _problem(xf=XF):
    return Problem(handbuilt.two_step()[0], X0, xf, graph_cache=False)


def test_run_keeps_a_verified_plan_solved():
    r = _Doctored(SEQUENCE, GOOD).run(_problem())
    assert r.status == "solved", r.message
    assert r.verification["ok"] is True and r.verification["failures"] == []
    assert r.lT == pytest.approx(2.0)


@pytest.mark.parametrize("sequence,omegas,xf,needle", [
    (SEQUENCE, [GOOD[0], [0.54, 0.92, 0.0]], XF, "continuity error"),
    ([1, 1], GOOD, XF, "omega outside its polytope"),
    (SEQUENCE, GOOD, [1.0, 0.05], "boundary error"),
])
def test_run_turns_a_plan_that_fails_verification_into_error(sequence, omegas, xf, needle):
    r = _Doctored(sequence, omegas).run(_problem(xf))
    assert r.status == "error"
    assert r.message.startswith("verification failed: ") and needle in r.message
    assert r.verification["ok"] is False and any(needle in f for f in r.verification["failures"])
    # the doctored plan is kept for inspection, next to the findings
    assert r.sequence == list(sequence)


def test_run_turns_solved_without_a_trajectory_into_error():
    r = _Doctored([], []).run(_problem())
    assert r.status == "error" and "without a trajectory" in r.message
