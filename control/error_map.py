"""Error mapping: a Cartesian position error -> the joint-angle error that explains it.

The paper's model (first order, least squares on a joint subset X, default A1..A3):
    dX = (Jp^T Jp)^-1 Jp^T dP,      Jp = d P / d X  (nominal model, commanded pose)
with dP = measured - nominal position (mm) and Jp in mm/deg, so dX is in deg. To remove the
error, command q - dX (the compensation planner does that). Joints are given by their
numbers: (1, 2, 3) means A1, A2, A3.

`paper_joint_error` is exactly that form and refuses near-singular poses (condition number
of Jp above max_condition) or subsets it cannot solve (more joints than error components).
`damped_joint_error` solves (Jp^T W Jp + lambda^2 I) dX = Jp^T W dP: it works for any
subset (up to all six joints: minimum-norm with lambda -> 0) and degrades gracefully near
singularities. `ErrorMap` binds a nominal Robot and a joint subset.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from control.joints import joint_indexes

if TYPE_CHECKING:  # a type only: mapping with a given Robot needs no Pinocchio import here
    from control.kinematics import Robot

DEFAULT_JOINTS = (1, 2, 3)  # A1..A3, the paper's
DEFAULT_MAX_CONDITION = 50.0


class SingularPoseError(ValueError):
    """The sub-Jacobian is too ill-conditioned to map an error (condition number in message)."""

    def __init__(self, message: str, condition_number: float) -> None:
        super().__init__(message)
        self.condition_number = condition_number


def _check(
    jacobian_mm_per_deg: ArrayLike, error_mm: ArrayLike, joints: Sequence[int]
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.intp]]:
    jac = np.asarray(jacobian_mm_per_deg, dtype=float)
    err = np.asarray(error_mm, dtype=float).reshape(-1)
    if jac.ndim != 2 or jac.shape[0] != err.shape[0]:
        raise ValueError(
            f"jacobian must be {err.shape[0]} x n_joints for an error of {err.shape[0]} components, got {jac.shape}"
        )
    if len(joints) == 0 or len(set(joints)) != len(joints):
        raise ValueError(f"joints must be distinct joint numbers 1..{jac.shape[1]}, got {list(joints)}")
    idx = np.asarray(joint_indexes(joints, jac.shape[1]), dtype=np.intp)
    if not np.all(np.isfinite(jac)) or not np.all(np.isfinite(err)):
        raise ValueError(f"jacobian and error must be finite (error_mm={err.tolist()})")
    return jac, err, idx


def condition_number(jacobian_mm_per_deg: ArrayLike, joints: Sequence[int] = DEFAULT_JOINTS) -> float:
    """2-norm condition number of the Jacobian's columns of joint numbers `joints`."""
    jac = np.asarray(jacobian_mm_per_deg, dtype=float)
    sub = jac[:, list(joint_indexes(joints, jac.shape[1]))]
    s = np.linalg.svd(sub, compute_uv=False)
    return float(s[0] / s[-1]) if s[-1] > 0 else float("inf")


def paper_joint_error(
    jacobian_mm_per_deg: ArrayLike,
    error_mm: ArrayLike,
    joints: Sequence[int] = DEFAULT_JOINTS,
    max_condition: float = DEFAULT_MAX_CONDITION,
) -> NDArray[np.float64]:
    """dX = (Jp^T Jp)^-1 Jp^T dP on `joints`; returns a full-length vector (deg), 0 elsewhere."""
    jac, err, idx = _check(jacobian_mm_per_deg, error_mm, joints)
    if idx.size > err.size:
        raise ValueError(
            f"{idx.size} joints cannot be solved from {err.size} error components "
            "with (Jp^T Jp)^-1: use damped_joint_error"
        )
    sub = jac[:, idx]
    cond = condition_number(jac, joints)
    if not cond <= max_condition:
        raise SingularPoseError(
            f"pose too close to a singularity for joints {list(joints)}: "
            f"condition number {cond:.3g} > {max_condition:g}",
            cond,
        )
    normal = sub.T @ sub
    dq = np.zeros(jac.shape[1])
    dq[idx] = np.linalg.solve(normal, sub.T @ err)
    return dq


def damped_joint_error(
    jacobian_mm_per_deg: ArrayLike,
    error_mm: ArrayLike,
    joints: Sequence[int] = DEFAULT_JOINTS,
    damping_mm_per_deg: float = 0.0,
    weights: ArrayLike | None = None,
) -> NDArray[np.float64]:
    """dX = (Jp^T W Jp + lambda^2 I)^-1 Jp^T W dP (minimum norm if lambda = 0 and underdetermined).

    weights: per-component weights (vector) or a symmetric positive matrix W; None: identity.
    """
    jac, err, idx = _check(jacobian_mm_per_deg, error_mm, joints)
    if damping_mm_per_deg < 0:
        raise ValueError(f"damping_mm_per_deg must be >= 0, got {damping_mm_per_deg}")
    if weights is None:
        w: NDArray[np.float64] = np.eye(err.size)
    else:
        given = np.asarray(weights, dtype=float)
        w = np.diag(given) if given.ndim == 1 else given
        if w.shape != (err.size, err.size) or not np.allclose(w, w.T) or np.any(np.linalg.eigvalsh(w) <= 0):
            raise ValueError(f"weights must be {err.size} positive values or a symmetric positive-definite matrix")
    sub = jac[:, idx]
    dq = np.zeros(jac.shape[1])
    if damping_mm_per_deg == 0.0 and idx.size > err.size:
        # minimum-norm weighted solution: Jp^T (Jp Jp^T)^-1 through the weighted system
        l_factor = np.linalg.cholesky(w)
        dq[idx] = np.linalg.pinv(l_factor.T @ sub) @ (l_factor.T @ err)
        return dq
    lhs = sub.T @ w @ sub + damping_mm_per_deg**2 * np.eye(idx.size)
    dq[idx] = np.linalg.solve(lhs, sub.T @ w @ err)
    return dq


class ErrorMap:
    """Error mapping on a nominal Robot: joint_error(q_commanded_deg, error_mm) -> dq (deg, 6)."""

    def __init__(
        self,
        robot: Robot,
        joints: Sequence[int] = DEFAULT_JOINTS,
        max_condition: float = DEFAULT_MAX_CONDITION,
        damping_mm_per_deg: float | None = None,
        weights: ArrayLike | None = None,
    ) -> None:
        self.robot = robot
        self.joints = tuple(int(j) for j in joints)
        self.max_condition = float(max_condition)
        self.damping_mm_per_deg = damping_mm_per_deg
        self.weights = weights
        _check(np.zeros((3, robot.n_joints)), np.zeros(3), self.joints)

    def joint_error(self, q_commanded_deg: ArrayLike, error_mm: ArrayLike) -> NDArray[np.float64]:
        """Joint error (deg, full length) explaining error_mm at the commanded pose.

        Paper form unless damping_mm_per_deg was given (then the damped/weighted form). The
        condition number is checked in both cases."""
        jac = self.robot.position_jacobian(q_commanded_deg)
        if self.damping_mm_per_deg is None:
            return paper_joint_error(jac, error_mm, self.joints, self.max_condition)
        if len(self.joints) <= 3:
            cond = condition_number(jac, self.joints)
            if not cond <= self.max_condition:
                raise SingularPoseError(
                    f"pose too close to a singularity for joints {list(self.joints)}: "
                    f"condition number {cond:.3g} > {self.max_condition:g}",
                    cond,
                )
        return damped_joint_error(jac, error_mm, self.joints, self.damping_mm_per_deg, self.weights)
