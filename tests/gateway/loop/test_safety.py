"""The safety stage: every clamp, its order, and that it never makes the correction jump."""

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from control.kinematics import KR210_HOME_DEG
from gateway.loop.safety import Clamp, SafetyLimits, SafetyStage, pack_clamps

HOME = list(KR210_HOME_DEG)


def apply(stage, desired, previous, commanded=HOME):
    """The robot applies exactly `previous` (a certain reference: a one-value range)."""
    out = [0.0] * 6
    packed = stage.apply(desired, previous, previous, commanded, out)
    return out, packed, list(stage.flags)


def test_an_uncertain_reference_keeps_the_reply_within_the_step_of_all_of_it():
    stage = SafetyStage(SafetyLimits(step_deg=0.01, total_deg=0.5))
    low, high = [0.0] * 6, [0.015, 0, 0, 0, 0, 0]  # the robot applies 0 or 0.015 on A1
    out = [0.0] * 6
    stage.apply([0.1, 0, 0, 0, 0, 0], low, high, HOME, out)
    assert out[0] == pytest.approx(0.01)  # within 0.01 of 0 and of 0.015
    stage.apply([-0.1, 0, 0, 0, 0, 0], low, high, HOME, out)
    assert out[0] == pytest.approx(0.005)
    assert stage.window_exists(low, high)
    assert not stage.window_exists(low, [0.021, 0, 0, 0, 0, 0])


def test_inside_limits_passes_unchanged():
    stage = SafetyStage(SafetyLimits(step_deg=0.01, total_deg=0.5))
    out, packed, flags = apply(stage, [0.004, -0.003, 0.0, 0, 0, 0], [0.0] * 6)
    assert out == [0.004, -0.003, 0.0, 0, 0, 0] and packed == 0 and flags == [0] * 6


def test_step_limit_per_axis():
    stage = SafetyStage(SafetyLimits(step_deg=0.01, total_deg=0.5))
    out, packed, flags = apply(stage, [0.1, -0.1, 0.005, 0, 0, 0], [0.0] * 6)
    assert out[:3] == [0.01, -0.01, 0.005]
    assert flags[:3] == [Clamp.STEP, Clamp.STEP, 0]
    assert packed == Clamp.STEP | (Clamp.STEP << 4)


def test_total_limit():
    stage = SafetyStage(SafetyLimits(step_deg=0.01, total_deg=0.5))
    out, _, flags = apply(stage, [0.6, 0, 0, 0, 0, 0], [0.495, 0, 0, 0, 0, 0])
    assert out[0] == 0.5 and flags[0] == Clamp.TOTAL


def test_total_then_step_when_far_outside():
    stage = SafetyStage(SafetyLimits(step_deg=0.01, total_deg=0.5))
    out, _, flags = apply(stage, [2.0, 0, 0, 0, 0, 0], [0.0] * 6)
    assert out[0] == 0.01 and flags[0] == Clamp.TOTAL | Clamp.STEP


def test_nonfinite_holds_the_whole_vector():
    stage = SafetyStage(SafetyLimits(step_deg=0.01, total_deg=0.5))
    previous = [0.001, 0.002, 0.003, 0, 0, 0]
    for bad in (math.nan, math.inf, -math.inf):
        out, packed, flags = apply(stage, [0.0, bad, 0.0, 0, 0, 0], previous)
        assert out == previous and flags == [Clamp.NONFINITE] * 6
        assert packed == pack_clamps([Clamp.NONFINITE] * 6)


def test_joint_limit_margin():
    stage = SafetyStage(SafetyLimits(step_deg=1.0, total_deg=0.5, joint_margin_deg=1.0))
    commanded = [0.0, -6.2, 90.0, 0, 0, 0]  # A2 upper limit -5 deg, margin 1: 0.2 deg of room
    out, _, flags = apply(stage, [0, 0.4, 0, 0, 0, 0], [0.0] * 6, commanded)
    assert out[1] == pytest.approx(0.2) and flags[1] == Clamp.JOINT_LIMIT
    # A setpoint already inside the margin: corrections toward the limit are refused,
    # away from it allowed, and zero is always allowed.
    commanded = [0.0, -5.5, 90.0, 0, 0, 0]
    out, _, flags = apply(stage, [0, 0.1, 0, 0, 0, 0], [0.0] * 6, commanded)
    assert out[1] == 0.0 and flags[1] == Clamp.JOINT_LIMIT
    out, _, flags = apply(stage, [0, -0.1, 0, 0, 0, 0], [0.0] * 6, commanded)
    assert out[1] == -0.1 and flags[1] == 0


def test_unknown_setpoint_holds_nonzero_corrections():
    stage = SafetyStage(SafetyLimits(step_deg=0.01, total_deg=0.5))
    out, _, flags = apply(stage, [0.005, 0, 0, 0, 0, 0], [0.002, 0, 0, 0, 0, 0], None)
    assert out[0] == 0.002 and flags[0] == Clamp.JOINT_LIMIT


@given(
    desired=st.lists(st.floats(allow_nan=True, allow_infinity=True, width=64), min_size=6, max_size=6),
    previous=st.lists(st.floats(-0.5, 0.5), min_size=6, max_size=6),
    commanded=st.lists(st.floats(-400, 400), min_size=6, max_size=6),
)
def test_output_is_always_finite_bounded_and_never_jumps(desired, previous, commanded):
    limits = SafetyLimits(step_deg=0.005, total_deg=0.5)
    stage = SafetyStage(limits)
    out = [0.0] * 6
    stage.apply(desired, previous, previous, commanded, out)
    for axis in range(6):
        assert math.isfinite(out[axis])
        assert abs(out[axis] - previous[axis]) <= limits.step_deg + 1e-12
        assert abs(out[axis]) <= max(limits.total_deg, abs(previous[axis])) + 1e-12
