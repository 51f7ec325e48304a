"""Kinematics: known poses, DH/URDF builders against direct formulas, Jacobian, IK, perturbation."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from control.kinematics import Robot, kr210_r2700_extra
from control.robot_description import (
    KR210_HOME_DEG,
    DhRow,
    GeometryErrors,
    Placement,
    description_from_dh,
    description_from_urdf,
    description_to_urdf,
    dh_row_matrix,
    draw_geometry_errors,
    kr210_joint_limits_deg,
    kr210_r2700_extra_description,
    perturbed_description,
    x_normal_tool,
)
from control.rotations import abc_to_matrix, matrix_to_abc, rot_x, rot_y, rot_z, rotation_angle_deg

# Standard DH of the KR210 R2700 extra, derived by hand from its URDF (theta = sign * q + offset).
KR210_DH = [
    DhRow(675, 350, -90, 0, sign=-1),
    DhRow(0, 1150, 0),
    DhRow(0, 41, 90, 90),
    DhRow(1200, 0, -90, sign=-1),
    DhRow(0, 0, 90),
    DhRow(215, 0, 0, sign=-1),
]

WORKSPACE_SEED_DEG = (0.0, -70.0, 100.0, 0.0, 60.0, 0.0)


def random_q(rng: np.random.Generator, n: int) -> np.ndarray:
    lower, upper = kr210_joint_limits_deg()
    return rng.uniform(lower, upper, size=(n, 6))


def workspace_targets(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The paper's box 500 x 1000 x 800 mm at (1900, 0, 1000), A,B,C = (0, 70, 0) +/- 15 deg."""
    pos = np.array([1900.0, 0.0, 1000.0]) + rng.uniform(-0.5, 0.5, (n, 3)) * [500.0, 1000.0, 800.0]
    abc = np.array([0.0, 70.0, 0.0]) + rng.uniform(-15.0, 15.0, (n, 3))
    return pos, abc


def test_home_puts_flange_at_datasheet_position() -> None:
    robot = kr210_r2700_extra()
    position, rotation = robot.fk(KR210_HOME_DEG, frame="flange")
    np.testing.assert_allclose(position, [1765.0, 0.0, 1784.0], atol=1e-9)
    # tool0 at HOME: z (flange normal) points along base +x, x points down.
    np.testing.assert_allclose(rotation, [[0, 0, 1], [0, 1, 0], [-1, 0, 0]], atol=1e-12)


def test_tool_offset_is_applied_in_flange_axes() -> None:
    robot = kr210_r2700_extra(x_normal_tool((100.0, 50.0, 300.0)))
    position, rotation = robot.fk(KR210_HOME_DEG)
    # tool0 axes at HOME: x -> -z_base, y -> y_base, z -> x_base.
    np.testing.assert_allclose(position, [1765.0 + 300.0, 50.0, 1784.0 - 100.0], atol=1e-9)
    # the measurement frame's x is the flange normal (+x base at HOME): A, B, C = 0.
    np.testing.assert_allclose(matrix_to_abc(rotation), [0, 0, 0], atol=1e-9)


def test_standard_dh_table_reproduces_urdf() -> None:
    urdf_robot = kr210_r2700_extra()
    dh_robot = Robot(description_from_dh(KR210_DH))
    qs = random_q(np.random.default_rng(1), 50)
    p_urdf, r_urdf = urdf_robot.fk_batch(qs, frame="flange")
    p_dh, r_dh = dh_robot.fk_batch(qs, frame="flange")
    np.testing.assert_allclose(p_dh, p_urdf, atol=1e-9)
    np.testing.assert_allclose(r_dh, r_urdf, atol=1e-12)


def direct_dh_fk(rows: list[DhRow], q_deg: np.ndarray, convention: str) -> np.ndarray:
    t = np.eye(4)
    for row, q in zip(rows, q_deg):
        t = t @ dh_row_matrix(row, q, convention)
    return t


@pytest.mark.parametrize("convention", ["dh", "mdh"])
def test_dh_builder_matches_direct_product_with_hayati_beta(convention: str) -> None:
    rows = [
        DhRow(675, 350, -90, 3.0, sign=-1),
        DhRow(0, 1150, 0, -2.0, beta_deg=0.7),  # Hayati on the parallel pair A2/A3
        DhRow(0.3, 41, 90, 90, beta_deg=-0.2),
        DhRow(1200, 0.5, -90, sign=-1),
        DhRow(0, 0, 90),
        DhRow(215, 0, 0, sign=-1),
    ]
    robot = Robot(description_from_dh(rows, convention=convention))
    for q in random_q(np.random.default_rng(2), 20):
        expected = direct_dh_fk(rows, q, convention)
        position, rotation = robot.fk(q, frame="flange")
        np.testing.assert_allclose(position, expected[:3, 3], atol=1e-9)
        np.testing.assert_allclose(rotation, expected[:3, :3], atol=1e-12)


def test_modified_dh_table_of_kr210_reproduces_urdf() -> None:
    # Craig rows: (alpha, a) of the previous standard row, then (theta, d) of this one.
    std = KR210_DH
    mdh_rows = [
        DhRow(
            std[i].d_mm,
            std[i - 1].a_mm if i else 0.0,
            std[i - 1].alpha_deg if i else 0.0,
            std[i].theta_offset_deg,
            sign=std[i].sign,
        )
        for i in range(6)
    ]
    flange = Placement((std[5].a_mm, 0, 0), (std[5].alpha_deg, 0, 0))
    robot = Robot(description_from_dh(mdh_rows, convention="mdh", flange=flange))
    reference = kr210_r2700_extra()
    for q in random_q(np.random.default_rng(3), 20):
        np.testing.assert_allclose(robot.fk(q, "flange")[0], reference.fk(q, "flange")[0], atol=1e-9)
        np.testing.assert_allclose(robot.fk(q, "flange")[1], reference.fk(q, "flange")[1], atol=1e-12)


def test_urdf_round_trip_and_pinocchio_parser_agree() -> None:
    description = kr210_r2700_extra_description()
    urdf = description_to_urdf(description)
    parsed = Robot(description_from_urdf(urdf))
    reference = Robot(description)
    pin_model = pin.buildModelFromXML(urdf)
    pin_data = pin_model.createData()
    tool0 = pin_model.getFrameId("tool0")
    for q in random_q(np.random.default_rng(4), 20):
        p, r = parsed.fk(q, "flange")
        np.testing.assert_allclose(p, reference.fk(q, "flange")[0], atol=1e-9)
        pin.framesForwardKinematics(pin_model, pin_data, np.radians(q))
        np.testing.assert_allclose(p, pin_data.oMf[tool0].translation * 1000.0, atol=1e-9)
        np.testing.assert_allclose(r, pin_data.oMf[tool0].rotation, atol=1e-12)
    np.testing.assert_allclose(parsed.lower_deg, reference.lower_deg, atol=1e-9)


def test_urdf_fixed_joints_are_folded_and_prismatic_refused() -> None:
    urdf = """<robot name="two">
      <link name="base"/><link name="mount"/><link name="l1"/><link name="l2"/><link name="tip"/>
      <joint name="fix0" type="fixed"><parent link="base"/><child link="mount"/>
        <origin xyz="0 0 0.1" rpy="0 0 1.5707963267948966"/></joint>
      <joint name="j1" type="revolute"><parent link="mount"/><child link="l1"/>
        <origin xyz="0.2 0 0" rpy="0 0 0"/><axis xyz="0 0 1"/>
        <limit lower="-1" upper="1" effort="1" velocity="1"/></joint>
      <joint name="j2" type="continuous"><parent link="l1"/><child link="l2"/>
        <origin xyz="0.3 0 0" rpy="0 0 0"/><axis xyz="0 0 1"/></joint>
      <joint name="fix1" type="fixed"><parent link="l2"/><child link="tip"/>
        <origin xyz="0.05 0 0" rpy="0 0 0"/></joint>
    </robot>"""
    robot = Robot(description_from_urdf(urdf, tip_link="tip"))
    q1, q2 = 20.0, -35.0
    # planar arm rotated 90 deg about z by the mount: direct formula
    a1 = np.radians(90 + q1)
    a12 = np.radians(90 + q1 + q2)
    expected = [
        200 * np.cos(np.radians(90)) + 300 * np.cos(a1) + 50 * np.cos(a12),
        200 * np.sin(np.radians(90)) + 300 * np.sin(a1) + 50 * np.sin(a12),
        100.0,
    ]
    np.testing.assert_allclose(robot.fk([q1, q2], "flange")[0], expected, atol=1e-9)
    with pytest.raises(ValueError, match="prismatic"):
        description_from_urdf(urdf.replace('type="continuous"', 'type="prismatic"'), tip_link="tip")
    with pytest.raises(ValueError, match="nowhere"):
        description_from_urdf(urdf, tip_link="nowhere")


@pytest.mark.parametrize("perturbed", [False, True])
def test_position_jacobian_matches_central_differences(perturbed: bool) -> None:
    description = kr210_r2700_extra_description(x_normal_tool((100.0, 50.0, 300.0)))
    if perturbed:
        errors = draw_geometry_errors(np.random.default_rng(5), [0.2] * 6, [0.01] * 6, [0.01] * 6, 0.15)
        description = perturbed_description(description, errors)
    robot = Robot(description)
    h_deg = 1e-4
    for q in random_q(np.random.default_rng(6), 10):
        jac = robot.position_jacobian(q)
        fd = np.empty((3, 6))
        for k in range(6):
            dq = np.zeros(6)
            dq[k] = h_deg
            fd[:, k] = (robot.fk(q + dq)[0] - robot.fk(q - dq)[0]) / (2 * h_deg)
        np.testing.assert_allclose(jac, fd, atol=1e-6, rtol=0)
    batch = robot.position_jacobian_batch(random_q(np.random.default_rng(7), 3))
    assert batch.shape == (3, 3, 6)
    np.testing.assert_allclose(batch[1], robot.position_jacobian(random_q(np.random.default_rng(7), 3)[1]))


def test_jacobian_value_at_home() -> None:
    # At HOME, A1 (axis -z) moves the flange (1765, 0, 1784) along -y: d y/d q1 = -1765 mm/rad.
    jac = kr210_r2700_extra().position_jacobian(KR210_HOME_DEG, frame="flange")
    np.testing.assert_allclose(jac[:, 0], [0.0, -1765.0 * np.pi / 180.0, 0.0], atol=1e-9)
    # A2 (axis +y at the shoulder (350, 0, 675)): lever (1415, 0, 1109) -> v = y x r = (1109, 0, -1415).
    np.testing.assert_allclose(jac[:, 1], np.array([1109.0, 0.0, -1415.0]) * np.pi / 180.0, atol=1e-9)


def test_ik_round_trips_over_the_paper_workspace() -> None:
    robot = kr210_r2700_extra(x_normal_tool((100.0, 50.0, 300.0)))
    positions, abcs = workspace_targets(np.random.default_rng(8), 60)
    a5 = []
    for position, abc in zip(positions, abcs):
        result = robot.ik(position, abc_deg=abc, q_seed_deg=WORKSPACE_SEED_DEG)
        assert result.success, result
        p, r = robot.fk(result.q_deg)
        np.testing.assert_allclose(p, position, atol=1e-5)
        assert rotation_angle_deg(r, abc_to_matrix(abc)) < 1e-5
        assert robot.within_limits(result.q_deg)
        a5.append(result.q_deg[4])
    # The budget's comment: tilting the tool 70 deg down keeps A5 in about 23..97 deg.
    assert 20.0 < min(a5) and max(a5) < 100.0


def test_ik_position_only_and_rotation_matrix_input() -> None:
    robot = kr210_r2700_extra()
    q_true = np.array([10.0, -80.0, 95.0, 5.0, 40.0, -10.0])
    p, r = robot.fk(q_true)
    result = robot.ik(p, r, q_seed_deg=q_true + 3.0)
    assert result.success
    np.testing.assert_allclose(result.q_deg, q_true, atol=1e-6)
    position_only = robot.ik(p + [5.0, -5.0, 5.0], q_seed_deg=q_true)
    assert position_only.success and position_only.rotation_error_deg == 0.0
    np.testing.assert_allclose(robot.fk(position_only.q_deg)[0], p + [5.0, -5.0, 5.0], atol=1e-5)


def test_ik_reports_failure_instead_of_a_wrong_pose() -> None:
    robot = kr210_r2700_extra()
    far = robot.ik([6000.0, 0.0, 1000.0], abc_deg=[0, 70, 0], q_seed_deg=WORKSPACE_SEED_DEG)
    assert not far.success and far.position_error_mm > 100.0
    # Reachable only with A2 beyond its -5 deg limit (arm leaning far forward, low).
    q_outside = np.array([0.0, 10.0, 60.0, 0.0, 30.0, 0.0])
    p, r = robot.fk(q_outside)
    limited = robot.ik(p, r, q_seed_deg=WORKSPACE_SEED_DEG)
    assert not limited.success
    assert robot.within_limits(limited.q_deg)
    bad = robot.ik([np.nan, 0, 0])
    assert not bad.success and bad.reason.startswith("bad_input")


def test_kuka_abc_helpers() -> None:
    np.testing.assert_allclose(abc_to_matrix([30, 0, 0]), rot_z(30), atol=1e-15)
    np.testing.assert_allclose(abc_to_matrix([10, 20, 30]), rot_z(10) @ rot_y(20) @ rot_x(30), atol=1e-15)
    rng = np.random.default_rng(9)
    for abc in rng.uniform([-180, -89, -180], [180, 89, 180], (50, 3)):
        np.testing.assert_allclose(matrix_to_abc(abc_to_matrix(abc)), abc, atol=1e-9)
    # Gimbal lock: B = 90, only A - C is defined.
    locked = matrix_to_abc(abc_to_matrix([40, 90, 15]))
    np.testing.assert_allclose(abc_to_matrix(locked), abc_to_matrix([40, 90, 15]), atol=1e-12)
    assert locked[2] == 0.0
    assert rotation_angle_deg(rot_x(0.0), rot_x(1e-6)) == pytest.approx(1e-6, rel=1e-6)


def test_perturbed_robot_elementary_errors() -> None:
    nominal_desc = kr210_r2700_extra_description(x_normal_tool((100.0, 50.0, 300.0)))
    nominal = Robot(nominal_desc)
    q = np.array([12.0, -75.0, 100.0, 8.0, 55.0, -20.0])
    same = Robot(perturbed_description(nominal_desc, GeometryErrors.zeros()))
    np.testing.assert_allclose(same.fk(q)[0], nominal.fk(q)[0], atol=1e-9)

    zero = GeometryErrors.zeros()
    zero.zero_offset_deg[2] = 0.01
    np.testing.assert_allclose(
        Robot(perturbed_description(nominal_desc, zero)).fk(q)[0], nominal.fk(q + [0, 0, 0.01, 0, 0, 0])[0], atol=1e-9
    )

    lift = GeometryErrors.zeros()
    lift.origin_translation_mm[0] = [0.0, 0.0, 0.2]
    np.testing.assert_allclose(
        Robot(perturbed_description(nominal_desc, lift)).fk(q)[0], nominal.fk(q)[0] + [0, 0, 0.2], atol=1e-9
    )

    # A z misalignment of A1 (axis -z) is the same as a zero offset of the opposite sign.
    twist = GeometryErrors.zeros()
    twist.origin_rotation_deg[0] = [0.0, 0.0, 0.02]
    np.testing.assert_allclose(
        Robot(perturbed_description(nominal_desc, twist)).fk(q)[0], nominal.fk(q - [0.02, 0, 0, 0, 0, 0])[0], atol=1e-9
    )

    tool = GeometryErrors.zeros()
    tool.tool_translation_mm[:] = [0.1, -0.2, 0.3]
    p_tool, _ = Robot(perturbed_description(nominal_desc, tool)).fk(q)
    _, r_tool_nominal = nominal.fk(q)  # tool axes are x_normal_tool's: error is in those axes
    np.testing.assert_allclose(p_tool, nominal.fk(q)[0] + r_tool_nominal @ [0.1, -0.2, 0.3], atol=1e-9)


def test_perturbed_robot_error_magnitude_is_budget_like() -> None:
    nominal_desc = kr210_r2700_extra_description(x_normal_tool((100.0, 50.0, 300.0)))
    errors = draw_geometry_errors(
        np.random.default_rng(3),
        [0.2, 0.2, 0.2, 0.15, 0.15, 0.1],
        [0.01] * 6,
        [0.01, 0.01, 0.01, 0.01, 0.015, 0.015],
        0.15,
    )
    true_robot = Robot(perturbed_description(nominal_desc, errors))
    nominal = Robot(nominal_desc)
    qs = np.array([[0, -70, 100, 0, 60, 0], [15, -60, 80, 10, 70, -10], [-15, -85, 110, -10, 40, 20.0]])
    delta = np.linalg.norm(true_robot.fk_batch(qs)[0] - nominal.fk_batch(qs)[0], axis=1)
    # A few tenths of a millimetre up to about 2 mm: geometry alone, before any compensation.
    assert np.all(delta > 0.05) and np.all(delta < 3.0)
