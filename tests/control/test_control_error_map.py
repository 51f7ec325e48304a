"""Error mapping: the paper's least-squares form, the damped/weighted form, singular poses."""

from __future__ import annotations

import numpy as np
import pytest

from control.error_map import (
    ErrorMap,
    SingularPoseError,
    condition_number,
    damped_joint_error,
    paper_joint_error,
)
from control.kinematics import kr210_r2700_extra
from control.robot_description import x_normal_tool

Q_WORK = np.array([8.0, -72.0, 98.0, 6.0, 62.0, -12.0])


@pytest.fixture(scope="module")
def robot():
    return kr210_r2700_extra(x_normal_tool((100.0, 50.0, 300.0)))


def test_paper_form_equals_direct_formula(robot) -> None:
    jac = robot.position_jacobian(Q_WORK)
    dp = np.array([0.3, -0.2, 0.45])
    sub = jac[:, :3]
    expected = np.linalg.inv(sub.T @ sub) @ sub.T @ dp
    dq = paper_joint_error(jac, dp)
    np.testing.assert_allclose(dq[:3], expected, rtol=1e-12)
    np.testing.assert_array_equal(dq[3:], 0.0)
    np.testing.assert_allclose(sub @ dq[:3], dp, atol=1e-12)  # square: exact


def test_recovers_a_known_joint_error_to_first_order(robot) -> None:
    true_dq = np.array([0.012, -0.008, 0.015, 0.0, 0.0, 0.0])
    dp = robot.fk(Q_WORK + true_dq)[0] - robot.fk(Q_WORK)[0]
    mapper = ErrorMap(robot)
    # one-sided: second-order terms leave a few micro-degrees
    np.testing.assert_allclose(mapper.joint_error(Q_WORK, dp), true_dq, atol=1e-5)
    # central difference of the pose cancels the second order: only third order remains
    dp_central = (robot.fk(Q_WORK + true_dq)[0] - robot.fk(Q_WORK - true_dq)[0]) / 2
    np.testing.assert_allclose(mapper.joint_error(Q_WORK, dp_central), true_dq, atol=1e-9)


def test_two_joint_subset_is_weighted_least_squares(robot) -> None:
    jac = robot.position_jacobian(Q_WORK)
    dp = np.array([0.3, -0.2, 0.45])
    sub = jac[:, [1, 2]]
    np.testing.assert_allclose(
        paper_joint_error(jac, dp, joints=(2, 3))[[1, 2]], np.linalg.lstsq(sub, dp, rcond=None)[0], rtol=1e-10
    )
    w = np.diag([1.0, 4.0, 9.0])
    expected = np.linalg.solve(sub.T @ w @ sub, sub.T @ w @ dp)
    np.testing.assert_allclose(
        damped_joint_error(jac, dp, joints=(2, 3), weights=[1, 4, 9])[[1, 2]], expected, rtol=1e-10
    )


def test_damped_form(robot) -> None:
    jac = robot.position_jacobian(Q_WORK)
    dp = np.array([0.3, -0.2, 0.45])
    np.testing.assert_allclose(damped_joint_error(jac, dp), paper_joint_error(jac, dp), rtol=1e-12)
    lam = 2.0
    sub = jac[:, :3]
    np.testing.assert_allclose(
        damped_joint_error(jac, dp, damping_mm_per_deg=lam)[:3],
        np.linalg.solve(sub.T @ sub + lam**2 * np.eye(3), sub.T @ dp),
        rtol=1e-12,
    )
    # all six joints: minimum-norm exact solution
    dq6 = damped_joint_error(jac, dp, joints=range(1, 7))
    np.testing.assert_allclose(jac @ dq6, dp, atol=1e-10)
    np.testing.assert_allclose(dq6, np.linalg.pinv(jac) @ dp, rtol=1e-9, atol=1e-14)
    with pytest.raises(ValueError, match="use damped_joint_error"):
        paper_joint_error(jac, dp, joints=range(1, 7))


def test_workspace_condition_numbers_match_reference(robot) -> None:
    # over the paper's workspace cond(Jp[:, A1..A3]) is 2.2-3.7.
    conds = [
        condition_number(robot.position_jacobian(q))
        for q in (Q_WORK, [0, -60, 80, 0, 75, 0], [-18, -88, 112, -5, 40, 10])
    ]
    assert all(2.0 < c < 4.0 for c in conds)


def test_refuses_near_singular_pose_with_condition_number() -> None:
    flange_robot = kr210_r2700_extra()
    q_elbow = [0.0, -60.0, -6.0, 0.0, 30.0, 0.0]  # wrist centre nearly on the A2-A3 line
    jac = flange_robot.position_jacobian(q_elbow, frame="flange")
    cond = condition_number(jac)
    assert cond > 1000
    with pytest.raises(SingularPoseError, match=r"condition number \d") as info:
        paper_joint_error(jac, [0.1, 0.0, 0.0])
    assert info.value.condition_number == pytest.approx(cond)
    # the damped form still gives a bounded answer
    dq = damped_joint_error(jac, [0.1, 0.0, 0.0], damping_mm_per_deg=1.0)
    assert np.all(np.abs(dq) < 0.2)


def test_input_errors_name_the_problem(robot) -> None:
    jac = robot.position_jacobian(Q_WORK)
    with pytest.raises(ValueError, match="distinct joint numbers 1..6"):
        paper_joint_error(jac, [0, 0, 0], joints=(1, 1, 2))
    with pytest.raises(ValueError, match="joint 0 is not a joint number"):
        paper_joint_error(jac, [0, 0, 0], joints=(0, 1, 2))
    with pytest.raises(ValueError, match="joint 0 is not a joint number"):
        ErrorMap(kr210_r2700_extra(), joints=(0, 1, 2))
    with pytest.raises(ValueError, match="finite"):
        paper_joint_error(jac, [np.nan, 0, 0])
    with pytest.raises(ValueError, match="3 x n_joints"):
        paper_joint_error(jac[:2], [0, 0, 0])
