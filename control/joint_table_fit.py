"""Geometric calibration baseline: identify joint-table errors by Levenberg-Marquardt.

`geometric_calibration` identifies joint-placement errors (zero offsets, joint
origin translations and rotations, measurement-point offset) by Levenberg-Marquardt; the
base frame is not a separate parameter because joint 1's origin *is* the base frame in the
joint table (a base translation/rotation equals a joint-1 origin error exactly). Only an
identifiable subset is estimated (chosen from the identification Jacobian at the sample
poses: 27 parameters for a 6R robot measured in position, as the theory says: 4 per
revolute joint + 6 - 3 for an unmeasured tool orientation). `CalibratedErrorModel` turns
the result (optionally plus Kriging on its residuals) into an error model.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import scipy.optimize
from numpy.typing import ArrayLike, NDArray

from control.campaign_input import CampaignInputError, Progress, checked_matrix, checked_vector
from control.joints import axis_name, joint_number
from control.kinematics import Robot
from control.kriging import Kriging
from control.registration import error_stats
from control.robot_description import GeometryErrors, RobotDescription, perturbed_description
from control.rotations import rpy_to_matrix

#: Typical sizes used to scale parameters (typical error magnitudes of this robot class): deg, mm, deg, mm.
PARAMETER_SCALES = {"zero": 0.01, "trans": 0.2, "rot": 0.01, "tool": 0.15}


def parameter_pool(n_joints: int) -> list[str]:
    """All candidate geometric parameters, in selection priority order:
    zero offsets, joint origin translations, joint origin rotations, tool translation.
    Names: "A2.zero_deg", "A3.trans_y_mm", "A1.rot_x_deg", "tool.y_mm"; joints A1 first."""
    axes = [axis_name(joint_number(index, n_joints)) for index in range(n_joints)]
    names = [f"{axis}.zero_deg" for axis in axes]
    names += [f"{axis}.trans_{c}_mm" for axis in axes for c in "xyz"]
    names += [f"{axis}.rot_{c}_deg" for axis in axes for c in "xyz"]
    names += [f"tool.{c}_mm" for c in "xyz"]
    return names


def _pool_scales(n_joints: int) -> NDArray[np.float64]:
    s = PARAMETER_SCALES
    return np.concatenate(
        [
            np.full(n_joints, s["zero"]),
            np.full(3 * n_joints, s["trans"]),
            np.full(3 * n_joints, s["rot"]),
            np.full(3, s["tool"]),
        ]
    )


def errors_from_parameters(n_joints: int, values: ArrayLike) -> GeometryErrors:
    """GeometryErrors from a full parameter_pool vector."""
    v = checked_vector(values, 7 * n_joints + 3, "parameter values")
    n = n_joints
    return GeometryErrors(
        origin_translation_mm=v[n : 4 * n].reshape(n, 3).copy(),
        origin_rotation_deg=v[4 * n : 7 * n].reshape(n, 3).copy(),
        zero_offset_deg=v[:n].copy(),
        tool_translation_mm=v[7 * n :].copy(),
    )


def parameters_from_errors(errors: GeometryErrors) -> NDArray[np.float64]:
    """Full parameter_pool vector of GeometryErrors (tool rotation is not a parameter)."""
    return np.concatenate(
        [
            np.asarray(errors.zero_offset_deg, float).reshape(-1),
            np.asarray(errors.origin_translation_mm, float).reshape(-1),
            np.asarray(errors.origin_rotation_deg, float).reshape(-1),
            np.asarray(errors.tool_translation_mm, float).reshape(-1),
        ]
    )


class JointTableModel:
    """Vectorised FK of the measurement point of a RobotDescription with GeometryErrors
    applied exactly as control.robot_description.perturbed_description does (numpy, all poses at
    once: the LM needs hundreds of evaluations; Pinocchio one pose at a time is slower)."""

    def __init__(self, description: RobotDescription) -> None:
        self.description = description
        self.n_joints = len(description.joints)
        self._xyz = np.array([j.origin_xyz_mm for j in description.joints], dtype=float)
        self._rot = np.stack([rpy_to_matrix(j.origin_rpy_deg) for j in description.joints])
        axes = np.array([j.axis for j in description.joints], dtype=float)
        self._axes = axes / np.linalg.norm(axes, axis=1, keepdims=True)
        self._zero = description.zero_offset_deg
        self._flange = description.flange.matrix()
        self._tool = description.tool.matrix()

    def positions(self, q_deg: NDArray[np.float64], values: NDArray[np.float64]) -> NDArray[np.float64]:
        """Measurement-point positions (m x 3 mm) at commanded q for a full pool vector."""
        n = self.n_joints
        m = q_deg.shape[0]
        zero = values[:n]
        trans = values[n : 4 * n].reshape(n, 3)
        rot = values[4 * n : 7 * n].reshape(n, 3)
        tool_t = values[7 * n :]
        frame = np.broadcast_to(np.eye(4), (m, 4, 4)).copy()
        for i in range(n):
            origin = np.eye(4)
            origin[:3, :3] = rpy_to_matrix(rot[i]) @ self._rot[i]
            origin[:3, 3] = self._xyz[i] + trans[i]
            angle = np.radians(q_deg[:, i] + self._zero[i] + zero[i])
            joint = _axis_rotations(self._axes[i], angle)
            frame = frame @ origin
            frame[:, :3, :3] = frame[:, :3, :3] @ joint
        point = self._flange @ self._tool @ np.array([tool_t[0], tool_t[1], tool_t[2], 1.0])
        return np.einsum("mij,j->mi", frame[:, :3, :], point)


def _axis_rotations(axis: NDArray[np.float64], angle_rad: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rodrigues rotation matrices about a unit axis: (m,) angles -> (m, 3, 3)."""
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    s, c = np.sin(angle_rad)[:, None, None], np.cos(angle_rad)[:, None, None]
    return np.eye(3) + s * k + (1.0 - c) * (k @ k)


def identifiable_parameters(
    description: RobotDescription, q_deg: ArrayLike, *, candidates: Sequence[str] | None = None, tolerance: float = 1e-6
) -> list[str]:
    """Greedy identifiable subset of the candidates (default parameter_pool order) at these
    poses: a parameter is kept when its scaled identification-Jacobian column is not (to
    `tolerance`, relative) in the span of the columns kept before it. Dependent sets are
    structural (e.g. A1's rotation about its own axis = its zero offset), so the order
    decides which member of a set is estimated."""
    q = checked_matrix(q_deg, len(description.joints), "q_deg")
    pool = parameter_pool(len(description.joints))
    names = list(candidates) if candidates is not None else pool
    unknown = [c for c in names if c not in pool]
    if unknown:
        raise CampaignInputError(f"unknown calibration parameters {unknown} (known: {pool})")
    jac = _pool_jacobian(JointTableModel(description), q, np.zeros(len(pool)))
    basis = np.zeros((jac.shape[0], 0))
    kept = []
    for name in names:
        col = jac[:, pool.index(name)]
        norm = float(np.linalg.norm(col))
        if norm == 0.0:
            continue
        rest = col - basis @ (basis.T @ col)
        rest = rest - basis @ (basis.T @ rest)  # re-orthogonalise (Gram-Schmidt twice)
        if np.linalg.norm(rest) > tolerance * norm:
            basis = np.hstack([basis, (rest / np.linalg.norm(rest))[:, None]])
            kept.append(name)
    return kept


def _pool_jacobian(model: JointTableModel, q: NDArray[np.float64], values: NDArray[np.float64]) -> NDArray[np.float64]:
    """d positions / d (pool values / scale), central differences, (3m x pool)."""
    scales = _pool_scales(model.n_joints)
    cols = []
    for k in range(len(values)):
        h = 1e-3 * scales[k]
        up, down = values.copy(), values.copy()
        up[k] += h
        down[k] -= h
        cols.append(((model.positions(q, up) - model.positions(q, down)) / (2 * h) * scales[k]).reshape(-1))
    return np.column_stack(cols)


@dataclass(frozen=True)
class CalibrationResult:
    """Outcome of geometric_calibration.

    robot / description: the calibrated model (nominal with the identified errors);
    errors: the identified GeometryErrors; parameter_names / parameter_values: the
    estimated subset (units in the names); residual_mm: measured - calibrated FK at the
    sample poses; stats: error_stats of its norms; initial_stats: same for the nominal.
    """

    robot: Robot
    description: RobotDescription
    errors: GeometryErrors
    parameter_names: tuple[str, ...]
    parameter_values: NDArray[np.float64]
    residual_mm: NDArray[np.float64]
    stats: dict[str, float]
    initial_stats: dict[str, float]
    n_evaluations: int
    fit_s: float
    status: str


def geometric_calibration(
    robot_nominal: Robot,
    q_deg: ArrayLike,
    measured_mm: ArrayLike,
    *,
    parameters: Sequence[str] | None = None,
    loss: str = "linear",
    progress: Progress | None = None,
) -> CalibrationResult:
    """Levenberg-Marquardt identification of joint-placement errors from measured
    measurement-point positions (base frame, mm) at commanded poses.

    parameters: names from parameter_pool; default identifiable_parameters at these poses
    (27 for the KR210 measured in position: zero offsets, joint origin translations and
    rotations, tool offset; joint 1's origin absorbs any residual base-frame error).
    loss: scipy least_squares loss ("linear" = plain LM; "soft_l1"/"huber" use the trust
    region solver, robust to a few bad measurements)."""
    description = robot_nominal.description
    n = robot_nominal.n_joints
    q = checked_matrix(q_deg, n, "q_deg")
    measured = checked_matrix(measured_mm, 3, "measured_mm")
    if measured.shape[0] != q.shape[0]:
        raise CampaignInputError(f"{q.shape[0]} poses but {measured.shape[0]} measured points")
    pool = parameter_pool(n)
    names = list(parameters) if parameters is not None else identifiable_parameters(description, q)
    unknown = [c for c in names if c not in pool]
    if unknown:
        raise CampaignInputError(f"unknown calibration parameters {unknown} (known: {pool})")
    if 3 * q.shape[0] < len(names):
        raise CampaignInputError(
            f"{q.shape[0]} points give {3 * q.shape[0]} equations for {len(names)} parameters: too few points"
        )
    model = JointTableModel(description)
    index = np.array([pool.index(c) for c in names], dtype=int)
    scales = _pool_scales(n)[index]

    def full(x_scaled: NDArray[np.float64]) -> NDArray[np.float64]:
        values = np.zeros(len(pool))
        values[index] = x_scaled * scales
        return values

    evaluations = 0

    def residual(x_scaled: NDArray[np.float64]) -> NDArray[np.float64]:
        nonlocal evaluations
        evaluations += 1
        return (model.positions(q, full(x_scaled)) - measured).reshape(-1)

    t0 = time.perf_counter()
    initial = np.linalg.norm(residual(np.zeros(len(names))).reshape(-1, 3), axis=1)
    if progress:
        progress(
            f"geometric calibration: {len(names)} parameters from {q.shape[0]} points "
            f"(initial mean {initial.mean():.3f} mm)"
        )
    method = "lm" if loss == "linear" else "trf"
    solution = scipy.optimize.least_squares(
        residual, np.zeros(len(names)), method=method, loss=loss, x_scale=1.0, xtol=1e-12, ftol=1e-12, gtol=1e-12
    )
    values = full(solution.x)
    errors = errors_from_parameters(n, values)
    calibrated_description = perturbed_description(description, errors)
    res = model.positions(q, values) - measured
    fit_s = time.perf_counter() - t0
    stats = error_stats(np.linalg.norm(res, axis=1))
    if progress:
        progress(
            f"geometric calibration done in {fit_s:.2f} s: "
            f"residual mean {stats['mean_mm']:.3f} mm, max {stats['max_mm']:.3f} mm"
        )
    return CalibrationResult(
        Robot(calibrated_description),
        calibrated_description,
        errors,
        tuple(names),
        values[index].copy(),
        res,
        stats,
        error_stats(initial),
        evaluations,
        fit_s,
        str(solution.message),
    )


def calibrated_description(
    nominal: RobotDescription, parameter_names: Sequence[str], parameter_values: ArrayLike
) -> RobotDescription:
    """The nominal description with named calibration parameters applied (others zero);
    e.g. from a calibration summary file."""
    n = len(nominal.joints)
    pool = parameter_pool(n)
    names = list(parameter_names)
    values = checked_vector(parameter_values, len(names), "parameter_values")
    unknown = [c for c in names if c not in pool]
    if unknown:
        raise CampaignInputError(f"unknown calibration parameters {unknown} (known: {pool})")
    full = np.zeros(len(pool))
    for name, value in zip(names, values):
        full[pool.index(name)] = value
    return perturbed_description(nominal, errors_from_parameters(n, full))


class CalibratedErrorModel:
    """Error model (measured - nominal, mm) of a geometric calibration, optionally plus a
    Kriging model of its residuals: predict(q) = FK_cal(q) - FK_nom(q) [+ kriging(q)].

    calibrated: a CalibrationResult or the calibrated RobotDescription. With residual
    inputs (approach columns) pass those rows to predict; the first n columns must be the
    joint angles."""

    def __init__(
        self,
        robot_nominal: Robot,
        calibrated: "CalibrationResult | RobotDescription",
        residual_model: Kriging | None = None,
    ) -> None:
        description = calibrated.description if isinstance(calibrated, CalibrationResult) else calibrated
        self.nominal = JointTableModel(robot_nominal.description)
        self.calibrated = JointTableModel(description)
        self.n_joints = robot_nominal.n_joints
        self.residual_model = residual_model
        self._zeros = np.zeros(7 * self.n_joints + 3)

    def predict(self, X: ArrayLike) -> NDArray[np.float64]:
        """Predicted error: (n,) -> (3,), (k, n [+ extra]) -> (k, 3)."""
        x = np.asarray(X, dtype=float)
        single = x.ndim == 1
        x2 = x[None, :] if single else x
        q = x2[:, : self.n_joints]
        out = self.calibrated.positions(q, self._zeros) - self.nominal.positions(q, self._zeros)
        if self.residual_model is not None:
            out = out + self.residual_model.predict(x2)
        return out[0] if single else out


def calibration_residuals(calibration: CalibrationResult) -> NDArray[np.float64]:
    """Measured - calibrated FK at the calibration's sample poses (what a residual Kriging fits)."""
    return calibration.residual_mm.copy()


__all__ = [
    "CalibratedErrorModel",
    "CalibrationResult",
    "JointTableModel",
    "PARAMETER_SCALES",
    "calibrated_description",
    "calibration_residuals",
    "errors_from_parameters",
    "geometric_calibration",
    "identifiable_parameters",
    "parameter_pool",
    "parameters_from_errors",
]
