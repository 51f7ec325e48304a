"""Campaign computation in numbers: pose planning, registration, Kriging fit/validation, LM calibration."""

from __future__ import annotations

import numpy as np
import pytest

from control.campaign_input import CampaignInputError
from control.error_model_fit import KrigingSettings, fit_error_model, kriging_inputs, validate
from control.joint_table_fit import (
    CalibratedErrorModel,
    JointTableModel,
    geometric_calibration,
    identifiable_parameters,
    parameter_pool,
    parameters_from_errors,
)
from control.pose_plan import approach_directions, box_coverage_points, plan_poses
from control.registration import RigidTransform, error_stats, measurement_errors, register_frames
from control.campaign_synthetic import SyntheticCell
from control.kinematics import Robot
from control.robot_description import KR210_HOME_DEG, kr210_r2700_extra_description, x_normal_tool
from control.rotations import rpy_to_matrix

BOX = dict(
    box_center_mm=[1900.0, 0.0, 1000.0],
    box_size_mm=[500.0, 1000.0, 800.0],
    nominal_abc_deg=[0.0, 70.0, 0.0],
    abc_halfrange_deg=15.0,
)
FAST = KrigingSettings(n_starts=3, n_screen=30, shared_theta=True)


@pytest.fixture(scope="module")
def nominal() -> Robot:
    return Robot(kr210_r2700_extra_description(x_normal_tool((100.0, 50.0, 300.0))))


@pytest.fixture(scope="module")
def campaign(nominal: Robot):
    """30 registration, 200 sample and 100 validation poses measured on a geometry-only cell."""
    rng = np.random.default_rng(11)
    reg = plan_poses(nominal, 30, rng=rng, **BOX)
    samples = plan_poses(nominal, 200, rng=rng, coverage="edges", **BOX)
    validation = plan_poses(nominal, 100, rng=rng, **BOX)
    return rng, reg, samples, validation


def test_plan_poses_reachable_inside_box_and_ik_round_trip(nominal: Robot) -> None:
    plan = plan_poses(
        nominal, 60, rng=np.random.default_rng(3), coverage="edges", edge_fraction=0.25, joint_margin_deg=2.0, **BOX
    )
    assert len(plan) == 60 and plan.q_deg.shape == (60, 6)
    lo, hi = (
        np.array(BOX["box_center_mm"]) - 250 - np.array([0, 250, 150]),
        np.array(BOX["box_center_mm"]) + 250 + np.array([0, 250, 150]),
    )
    assert np.all(plan.positions_mm >= lo - 1e-9) and np.all(plan.positions_mm <= hi + 1e-9)
    assert np.all(np.abs(plan.abc_deg - [0.0, 70.0, 0.0]) <= 15.0 + 1e-12)
    assert np.all(plan.q_deg >= nominal.lower_deg + 2.0) and np.all(plan.q_deg <= nominal.upper_deg - 2.0)
    assert np.all(np.abs(plan.q_deg[:, 4]) >= 5.0)
    positions, rotations = nominal.fk_batch(plan.q_deg)
    np.testing.assert_allclose(positions, plan.positions_mm, atol=1e-5)
    for rot, abc in zip(rotations, plan.abc_deg):
        np.testing.assert_allclose(rot, rpy_to_matrix(abc[::-1]), atol=1e-8)
    # 15 boundary points: the 8 corners first, then edge midpoints, exactly on the box
    assert (
        plan.kinds[:8] == ("corner",) * 8 and plan.kinds[8:15] == ("edge",) * 7 and set(plan.kinds[15:]) == {"random"}
    )
    corners = plan.positions_mm[:8]
    np.testing.assert_allclose(
        np.sort(np.abs(corners - BOX["box_center_mm"]), axis=0), np.tile([250.0, 500.0, 400.0], (8, 1))
    )
    assert len(set(plan.names)) == 60 and plan.names[0] == "P001"


def test_plan_poses_rejects_with_reasons(nominal: Robot) -> None:
    # a box partly beyond reach: rejections are counted by reason and the plan is still valid
    plan = plan_poses(
        nominal, 10, [2600.0, 0.0, 1000.0], [800.0, 400.0, 400.0], [0.0, 70.0, 0.0], 15.0, np.random.default_rng(0)
    )
    assert plan.rejected > 0 and sum(plan.rejected_reasons.values()) == plan.rejected
    assert all(
        key.split(":")[0] in {"ik", "joint_margin", "wrist_singularity", "condition"} for key in plan.rejected_reasons
    )
    with pytest.raises(CampaignInputError, match="only 0 of 5 poses"):
        plan_poses(
            nominal,
            5,
            [6000.0, 0.0, 1000.0],
            [10.0, 10.0, 10.0],
            [0.0, 70.0, 0.0],
            0.0,
            np.random.default_rng(0),
            max_attempts=20,
        )
    with pytest.raises(CampaignInputError, match="coverage"):
        plan_poses(nominal, 5, rng=np.random.default_rng(0), coverage="grid", **BOX)


def test_box_coverage_points_are_on_edges() -> None:
    pts, kinds = box_coverage_points([0, 0, 0], [2, 4, 6], 20)
    assert kinds.count("corner") == 8 and kinds.count("edge") == 12
    on_face = np.isclose(np.abs(pts), [1, 2, 3])
    assert np.all(on_face.sum(axis=1) >= 2)  # every point on at least two faces: an edge


def test_registration_recovers_rigid_transform_exactly() -> None:
    rng = np.random.default_rng(5)
    nominal_pts = rng.uniform(-1000, 1000, (30, 3)) + [1900, 0, 1000]
    truth = RigidTransform(rpy_to_matrix([3.0, -20.0, 137.0]), np.array([-3000.0, 1200.0, -750.0]))
    measured = truth.inverse().apply(nominal_pts)  # tracker sees the points in its own frame
    reg = register_frames(nominal_pts, measured)
    np.testing.assert_allclose(reg.transform.matrix, truth.matrix, atol=1e-9)
    assert reg.rms_mm < 1e-9 and reg.max_mm < 1e-9
    np.testing.assert_allclose(reg.transform.inverse().apply(reg.apply(measured)), measured, atol=1e-9)
    # with noise: residual statistics are those of the noise
    noisy = measured + rng.normal(0, 0.02, measured.shape)
    reg2 = register_frames(nominal_pts, noisy)
    assert 0.02 < reg2.rms_mm < 0.05 and reg2.max_mm >= reg2.rms_mm >= reg2.mean_mm * 0.9
    assert np.isclose(reg2.rms_mm, np.sqrt(np.mean(np.sum(reg2.residuals_mm**2, axis=1))))
    np.testing.assert_allclose(RigidTransform.from_dict(reg2.transform.to_dict()).matrix, reg2.transform.matrix)


def test_registration_refuses_bad_input() -> None:
    with pytest.raises(CampaignInputError, match="at least 3"):
        register_frames(np.zeros((2, 3)), np.zeros((2, 3)))
    line = np.outer(np.arange(5.0), [1.0, 2.0, 3.0])
    with pytest.raises(CampaignInputError, match="collinear"):
        register_frames(line, line)
    pts = np.random.default_rng(0).normal(size=(5, 3))
    bad = pts.copy()
    bad[3, 1] = np.nan
    with pytest.raises(CampaignInputError, match="measured_mm row 3"):
        register_frames(pts, bad)


def test_error_stats_and_approach_directions() -> None:
    s = error_stats([0.1, 0.3, 0.2, 0.4])
    assert s["mean_mm"] == pytest.approx(0.25) and s["max_mm"] == 0.4 and s["min_mm"] == 0.1
    assert s["rmse_mm"] == pytest.approx(np.sqrt(0.075)) and s["p95_mm"] == pytest.approx(0.385)
    q = np.array([[1.0, 0.0], [0.5, 0.0], [0.5, 2.0], [3.0, 1.0]])
    np.testing.assert_array_equal(approach_directions(q, [0.0, 0.0]), [[1, 1], [-1, 1], [-1, 1], [1, -1]])


def test_approach_joints_are_joint_numbers() -> None:
    q = np.array([[1.0, 2.0], [3.0, 4.0]])
    a = np.array([[1.0, -1.0], [-1.0, 1.0]])
    np.testing.assert_array_equal(kriging_inputs(q, a, (2,)), [[1.0, 2.0, -1.0], [3.0, 4.0, 1.0]])  # A2's column
    with pytest.raises(CampaignInputError, match=r"approach_joints \[0\]: joint 0 is not a joint number 1..2"):
        kriging_inputs(q, a, (0,))


@pytest.mark.slow
def test_end_to_end_registration_kriging_far_below_uncompensated(nominal: Robot, campaign) -> None:
    rng, reg_plan, samples, validation = campaign
    cell = SyntheticCell.draw(nominal.description, seed=7, non_geometric=False)
    tracker_reg = cell.measure(reg_plan.q_deg, rng=rng)
    reg = register_frames(nominal.fk_batch(reg_plan.q_deg)[0], tracker_reg)
    assert 0.01 < reg.rms_mm < 0.5  # the best fit absorbs most of the geometry, not all
    e_s = measurement_errors(nominal, samples.q_deg, reg.apply(cell.measure(samples.q_deg, rng=rng)))
    e_v = measurement_errors(nominal, validation.q_deg, reg.apply(cell.measure(validation.q_deg, rng=rng)))
    none = validate(None, validation.q_deg, e_v).stats
    model = fit_error_model(samples.q_deg, e_s, FAST)
    fitted = validate(model, validation.q_deg, e_v).stats
    assert 0.05 < none["mean_mm"] < 0.5
    assert fitted["mean_mm"] < 0.5 * none["mean_mm"] and fitted["max_mm"] < none["max_mm"]
    assert 0.012 < fitted["mean_mm"] < 0.05  # noise floor: about 0.025 mm norm of 4 noise sources
    # a real frame construction is off by its residual ([registration] 0.25 mm, 0.008 deg):
    # the uncompensated error grows to the paper's size, the Kriging trend absorbs it
    off = RigidTransform(rpy_to_matrix([0.008, -0.008, 0.008]), np.array([0.25, -0.25, 0.25]))
    to_base = RigidTransform.from_matrix(off.matrix @ reg.transform.matrix)
    e_s2 = measurement_errors(nominal, samples.q_deg, to_base.apply(cell.measure(samples.q_deg, rng=rng)))
    e_v2 = measurement_errors(nominal, validation.q_deg, to_base.apply(cell.measure(validation.q_deg, rng=rng)))
    none2 = validate(None, validation.q_deg, e_v2).stats
    fitted2 = validate(fit_error_model(samples.q_deg, e_s2, FAST), validation.q_deg, e_v2).stats
    assert (
        0.35 < none2["mean_mm"] < 1.0
        and fitted2["mean_mm"] < 0.15 * none2["mean_mm"]
        and fitted2["max_mm"] < 0.3 * none2["max_mm"]
    )
    # noise-free: the smooth geometric error is interpolated almost exactly
    exact = SyntheticCell.draw(nominal.description, seed=7, non_geometric=False, noise=False)
    e_s0 = exact.true_positions_mm(samples.q_deg) - nominal.fk_batch(samples.q_deg)[0]
    e_v0 = exact.true_positions_mm(validation.q_deg) - nominal.fk_batch(validation.q_deg)[0]
    exact_fit = validate(fit_error_model(samples.q_deg, e_s0, FAST), validation.q_deg, e_v0).stats
    assert exact_fit["max_mm"] < 0.01 < error_stats(np.linalg.norm(e_v0, axis=1))["mean_mm"]


@pytest.mark.slow
def test_approach_inputs_capture_lost_motion(nominal: Robot, campaign) -> None:
    rng, _, samples, validation = campaign
    cell = SyntheticCell.draw(nominal.description, seed=8, non_geometric=True, noise=False)
    q_s, q_v = samples.q_deg[:150], validation.q_deg[:60]
    a_s = approach_directions(q_s, KR210_HOME_DEG)
    a_v = approach_directions(q_v, KR210_HOME_DEG)
    e_s = cell.true_positions_mm(q_s, a_s) - nominal.fk_batch(q_s)[0]
    e_v = cell.true_positions_mm(q_v, a_v) - nominal.fk_batch(q_v)[0]
    plain = validate(fit_error_model(q_s, e_s, FAST), q_v, e_v).stats
    settings = KrigingSettings(n_starts=3, n_screen=30, shared_theta=True, approach_joints=(1, 2, 3, 4, 5, 6))
    with_approach = fit_error_model(q_s, e_s, settings, approach=a_s)
    assert with_approach.theta.shape == (12,)
    better = validate(with_approach, q_v, e_v, inputs=kriging_inputs(q_v, a_v, settings.approach_joints)).stats
    assert better["mean_mm"] < 0.5 * plain["mean_mm"] and better["max_mm"] < plain["max_mm"]
    with pytest.raises(CampaignInputError, match="approach directions are needed"):
        fit_error_model(q_s, e_s, settings)


def test_fit_error_model_refuses_bad_input(nominal: Robot) -> None:
    q = np.random.default_rng(0).normal(size=(10, 6))
    with pytest.raises(CampaignInputError, match="too few"):
        fit_error_model(q, np.zeros((10, 3)), FAST)
    e = np.zeros((10, 3))
    e[4, 2] = np.inf
    with pytest.raises(CampaignInputError, match="errors_mm row 4"):
        fit_error_model(q, e, FAST, min_points=2)
    with pytest.raises(CampaignInputError, match="10 poses but 9"):
        fit_error_model(q, np.zeros((9, 3)), FAST)


def test_joint_table_model_matches_pinocchio(nominal: Robot, campaign) -> None:
    _, _, samples, _ = campaign
    cell = SyntheticCell.draw(nominal.description, seed=3)
    values = parameters_from_errors(cell.errors)
    model = JointTableModel(nominal.description)
    np.testing.assert_allclose(
        model.positions(samples.q_deg, values), Robot(cell.true_description).fk_batch(samples.q_deg)[0], atol=1e-9
    )


def test_identifiable_set_has_27_parameters(nominal: Robot, campaign) -> None:
    _, _, samples, _ = campaign
    names = identifiable_parameters(nominal.description, samples.q_deg)
    assert len(names) == 27
    assert all(f"A{i}.zero_deg" in names for i in range(1, 7))
    assert "A1.rot_z_deg" not in names  # a rotation of A1 about its own axis is its zero offset
    assert set(names) <= set(parameter_pool(6))


@pytest.mark.slow
def test_lm_recovers_injected_offsets_noise_free(nominal: Robot, campaign) -> None:
    _, _, samples, validation = campaign
    pool = parameter_pool(6)
    truth = np.zeros(len(pool))
    injected = {
        "A1.zero_deg": 0.012,
        "A2.zero_deg": -0.009,
        "A3.zero_deg": 0.015,
        "A5.zero_deg": -0.02,
        "A6.zero_deg": 0.01,
        "A2.trans_x_mm": 0.3,
        "A3.trans_x_mm": -0.25,
        "A1.trans_z_mm": 0.4,
        "A5.trans_z_mm": 0.2,
        "tool.y_mm": -0.15,
    }
    for name, value in injected.items():
        truth[pool.index(name)] = value
    measured = JointTableModel(nominal.description).positions(samples.q_deg, truth)
    result = geometric_calibration(nominal, samples.q_deg, measured)
    assert len(result.parameter_names) == 27
    estimate = dict(zip(result.parameter_names, result.parameter_values))
    for name, value in injected.items():
        assert estimate[name] == pytest.approx(value, abs=1e-7), name
    others = [abs(v) for k, v in estimate.items() if k not in injected]
    assert max(others) < 1e-7
    assert result.stats["max_mm"] < 1e-8 and result.initial_stats["mean_mm"] > 0.3
    # the calibrated robot predicts the error at unseen poses
    model = CalibratedErrorModel(nominal, result)
    truth_v = (
        JointTableModel(nominal.description).positions(validation.q_deg, truth) - nominal.fk_batch(validation.q_deg)[0]
    )
    assert validate(model, validation.q_deg, truth_v).stats["max_mm"] < 1e-8
    np.testing.assert_allclose(
        result.robot.fk_batch(validation.q_deg)[0] - nominal.fk_batch(validation.q_deg)[0], truth_v, atol=1e-8
    )


@pytest.mark.slow
def test_lm_reduces_error_on_noisy_data(nominal: Robot, campaign) -> None:
    rng, reg_plan, samples, validation = campaign
    cell = SyntheticCell.draw(nominal.description, seed=9, non_geometric=False)
    reg = register_frames(nominal.fk_batch(reg_plan.q_deg)[0], cell.measure(reg_plan.q_deg, rng=rng))
    m_s = reg.apply(cell.measure(samples.q_deg, rng=rng))
    e_v = measurement_errors(nominal, validation.q_deg, reg.apply(cell.measure(validation.q_deg, rng=rng)))
    result = geometric_calibration(nominal, samples.q_deg, m_s)
    none = validate(None, validation.q_deg, e_v).stats
    calibrated = validate(CalibratedErrorModel(nominal, result), validation.q_deg, e_v).stats
    assert calibrated["mean_mm"] < 0.5 * none["mean_mm"] and calibrated["max_mm"] < none["max_mm"]
    assert 0.01 < calibrated["mean_mm"] < 0.045  # geometry is removed down to the noise
    assert result.stats["mean_mm"] < result.initial_stats["mean_mm"]
    # residual Kriging on top: a valid combined model of the same size of error
    residual_model = fit_error_model(samples.q_deg, result.residual_mm, FAST)
    combined = validate(CalibratedErrorModel(nominal, result, residual_model), validation.q_deg, e_v).stats
    assert combined["mean_mm"] < 0.6 * none["mean_mm"]
    with pytest.raises(CampaignInputError, match="unknown calibration parameters"):
        geometric_calibration(nominal, samples.q_deg, m_s, parameters=["A7.zero_deg"])
    with pytest.raises(CampaignInputError, match="too few points"):
        geometric_calibration(nominal, samples.q_deg[:5], m_s[:5], parameters=result.parameter_names)


def test_approach_joints_are_kept_in_the_order_the_gateway_builds_them() -> None:
    # The planner (control.compensation) builds approach columns A4 before A6 whatever the
    # cell file's order; a fit given "6,4" must produce the same column order.
    assert KrigingSettings(approach_joints=(6, 4)).approach_joints == (4, 6)
    with pytest.raises(CampaignInputError, match="each joint once"):
        KrigingSettings(approach_joints=(4, 4))
