"""The twin per cycle: servo dynamics, backlash as a play, steady state = quasi-static."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from control.joint_loop import JointLoop
from control.robot_description import KR210_HOME_DEG, kr210_r2700_extra_description, max_speeds_deg_s
from sim_devices.budget import load_budget
from sim_devices.readhead import Readhead
from sim_devices.twin import ErrorSources, KR210Twin
from sim_devices.twin_plant import ServoDynamics, TwinAxisPlant

BUDGET = load_budget()
HOME = np.array(KR210_HOME_DEG)
POSE = np.array([5.0, -70.0, 100.0, -3.0, 50.0, 4.0])
CYCLE_S = 0.012
NO_NOISE = replace(ErrorSources(), joint_noise=False, cart_noise=False)


def _hold(plant: TwinAxisPlant, command: np.ndarray, cycles: int) -> None:
    for _ in range(cycles):
        plant.step(command, CYCLE_S)


@pytest.mark.parametrize("start_offset", [-20.0, 20.0])
def test_steady_state_is_the_quasi_static_pose(start_offset: float) -> None:
    twin = KR210Twin(BUDGET, seed=1, sources=NO_NOISE)
    start = POSE + start_offset * np.array([1.0, -0.5, 1.0, -1.0, 1.0, 1.0])
    plant = TwinAxisPlant(twin, start)
    _hold(plant, POSE, 400)
    expected = twin.settle(POSE, np.sign(POSE - start), noise=False)
    np.testing.assert_allclose(plant.actual_deg, POSE, atol=1e-9)
    np.testing.assert_allclose(plant.output_deg, expected.q_out_deg, atol=1e-9)
    np.testing.assert_allclose(plant.smr_base_mm(), expected.smr_base_mm, atol=1e-6)
    # AIPos is the motor side: the output differs by the joint errors
    assert np.max(np.abs(plant.output_deg - plant.actual_deg)) > 1e-3


def test_dead_time_lag_and_rate_limit() -> None:
    twin = KR210Twin(BUDGET, seed=1, sources=ErrorSources.none())
    dynamics = ServoDynamics(dead_time_s=0.024, lag_time_constant_s=0.03)
    plant = TwinAxisPlant(twin, HOME, dynamics)
    small = HOME + np.array([0.01, 0, 0, 0, 0, 0])
    plant.step(small, CYCLE_S)
    assert plant.actual_deg[0] == 0.0  # dead time: nothing yet
    plant.step(small, CYCLE_S)
    assert plant.actual_deg[0] > 0.0  # 24 ms later the command arrives
    moved = [plant.actual_deg[0]]
    for _ in range(2):
        plant.step(small, CYCLE_S)
        moved.append(plant.actual_deg[0])
    # first order: after 3 cycles of lag, 1 - exp(-36/30) of the step
    assert moved[-1] == pytest.approx(0.01 * (1 - np.exp(-3 * CYCLE_S / 0.03)), rel=1e-9)
    far = HOME + np.array([0, 0, 0, 0, 0, 90.0])
    previous = plant.actual_deg
    for _ in range(20):
        plant.step(far, CYCLE_S)
        speed = np.abs(plant.actual_deg - previous) / CYCLE_S
        previous = plant.actual_deg
        assert speed[5] <= max_speeds_deg_s(kr210_r2700_extra_description())[5] + 1e-9  # A6 at its max speed at most


def test_a_reversal_crosses_the_play_gradually() -> None:
    twin = KR210Twin(BUDGET, seed=1, sources=ErrorSources.only("backlash"))
    plant = TwinAxisPlant(twin, HOME - 1.0, ServoDynamics(dead_time_s=0.0, lag_time_constant_s=0.0))
    _hold(plant, HOME, 2)  # approached in + on every joint
    lost = twin.lost_motion_deg
    w = twin.load_weight(twin.gravity.torque_Nm(HOME))
    before = plant.output_deg
    np.testing.assert_allclose(plant.approach, 1.0)
    # back by a third of the play: the output follows only by (1 - w) of the motor
    # (w moves a little with the torque of the new motor angle: atol)
    _hold(plant, HOME - lost / 3.0, 1)
    np.testing.assert_allclose(plant.output_deg - before, -(1.0 - w) * lost / 3.0, atol=1e-6)
    np.testing.assert_allclose(plant.approach, 1.0 / 3.0, atol=1e-12)
    assert plant.output_deg[0] == pytest.approx(before[0], abs=1e-15)  # A1 unloaded: a true deadband
    # through the play: the other flank, lost * w further back than the motor moved
    _hold(plant, HOME - 2.0 * lost, 1)
    np.testing.assert_allclose(plant.approach, -1.0, atol=1e-12)
    np.testing.assert_allclose(plant.output_deg - before, -2.0 * lost + w * lost, atol=1e-6)
    assert plant.output_deg[0] - before[0] == pytest.approx(-lost[0], rel=1e-9)


def test_repeatability_is_drawn_per_move_not_per_cycle() -> None:
    twin = KR210Twin(BUDGET, seed=1, sources=ErrorSources.only("joint_noise", "cart_noise"))
    plant = TwinAxisPlant(twin, HOME)
    _hold(plant, POSE, 300)
    first, smr_first = plant.output_deg, plant.smr_base_mm()
    _hold(plant, POSE, 50)
    np.testing.assert_array_equal(plant.output_deg, first)  # holding still: no jitter
    _hold(plant, HOME, 300)
    _hold(plant, POSE, 300)
    change = plant.output_deg - first
    assert 0 < np.max(np.abs(change)) < 6 * max(BUDGET.repeatability.joint_sigma_deg)
    assert 0 < np.linalg.norm(plant.smr_base_mm() - smr_first) < 0.3


def test_grating_loop_on_the_plant_reaches_the_quasi_static_pose() -> None:
    """Paper loop (coarse + PD) through readheads on the output side, real backlash."""
    twin = KR210Twin(BUDGET, seed=2, sources=NO_NOISE)
    start = POSE - np.array([3.0, -2.0, 2.0, 1.0, 1.0, 1.0])
    plant = TwinAxisPlant(twin, start)
    joints = (1, 2, 3)
    readheads = {j: Readhead(twin.readhead_params(j), plant.angle_source(j)) for j in joints}
    calibrations = {j: twin.nominal_calibration(j) for j in joints}
    _hold(plant, POSE, 300)  # the PTP move, corrections held
    loop = JointLoop(6)
    loop.set_target(POSE, active=joints)
    correction = np.zeros(6)
    for _ in range(1500):
        measured = np.full(6, np.nan)
        for j in joints:
            measured[j - 1] = calibrations[j].counts_to_deg(readheads[j].read()[0])
        correction += np.array(loop.step(measured))
        plant.step(POSE + correction, CYCLE_S)
        if loop.settled:
            break
    assert loop.settled
    expected = twin.settle(POSE, np.sign(POSE - start), feedback_joints=joints, noise=False)
    residual = BUDGET.gratings.control_residual_deg
    np.testing.assert_allclose(plant.output_deg[:3], expected.q_out_deg[:3], atol=2 * residual)
    np.testing.assert_allclose(plant.output_deg[3:], expected.q_out_deg[3:], atol=1e-9)
    # the loop had to cross the twin's own errors (zero, twist, lost motion): tenths of mm
    assert np.max(np.abs(correction[:3])) > 5e-3
    assert np.linalg.norm(plant.smr_base_mm() - expected.smr_base_mm) < 0.03


@pytest.mark.parametrize(
    "sources",
    [ErrorSources(), ErrorSources(compliance=False, backlash=False)],
    ids=["all sources", "no compliance, no backlash"],
)
def test_per_cycle_output_angles_are_the_models_own(sources: ErrorSources) -> None:
    """output_deg_per_cycle (plain floats, every plant cycle) against output_deg (numpy)."""
    twin = KR210Twin(load_budget(seed=3), sources=sources)
    rng = np.random.default_rng(5)
    for _ in range(300):
        q = HOME + rng.uniform(-60.0, 60.0, 6)
        approach = rng.uniform(-1.5, 1.5, 6)  # outside +/-1 too: both clip
        approach[rng.integers(0, 6)] = 0.0
        noise = rng.normal(0.0, 0.001, 6)
        fast = twin.output_deg_per_cycle(q.tolist(), approach.tolist(), noise.tolist())
        np.testing.assert_allclose(fast, twin.output_deg(q, approach, noise), rtol=0, atol=1e-11)


def test_plant_cycles_follow_the_numpy_reference_dynamics() -> None:
    """The plant's per-cycle float arithmetic against the model written with numpy."""
    twin = KR210Twin(load_budget(seed=2))
    plant = TwinAxisPlant(twin, start_deg=HOME)
    d = plant.dynamics
    lost = twin.lost_motion_deg
    motor, play, last_dir = np.array(HOME, float), -lost / 2.0, np.ones(6)
    pending, target, time_s = [], motor.copy(), 0.0
    rng = np.random.default_rng(9)
    command = np.array(HOME, float)
    for cycle in range(400):
        if cycle % 50 == 0:
            command = np.array(HOME) + rng.uniform(-3.0, 3.0, 6)  # moves, reversals and rests
        plant.step(command, 0.012)
        pending.append((time_s + d.dead_time_s, command.copy()))
        time_s += 0.012
        while pending and pending[0][0] <= time_s + 1e-12:
            target = pending.pop(0)[1]
        limit = np.asarray(d.max_speed_deg_s) * 0.012
        delta = np.clip((1.0 - np.exp(-0.012 / d.lag_time_constant_s)) * (target - motor), -limit, limit)
        motor = motor + delta
        play = np.clip(play - delta, -lost / 2.0, lost / 2.0)
        last_dir = np.where(delta > 0, 1.0, np.where(delta < 0, -1.0, last_dir))
        approach = np.where(lost > 0, -2.0 * play / np.where(lost > 0, lost, 1.0), last_dir)
        np.testing.assert_array_equal(plant.actual_deg, motor)
        np.testing.assert_allclose(plant.approach, approach, rtol=0, atol=1e-12)
        np.testing.assert_allclose(
            plant.output_deg, twin.output_deg(motor, approach, plant._joint_noise), rtol=0, atol=1e-11
        )
