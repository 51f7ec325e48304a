"""Frame registration and measured errors: tracker -> base rigid fit, error = measured - nominal FK, statistics."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from control.campaign_input import CampaignInputError, checked_matrix
from control.kinematics import Robot
from control.rotations import matrix_to_abc


@dataclass(frozen=True)
class RigidTransform:
    """x_to = rotation @ x_from + translation_mm."""

    rotation: NDArray[np.float64]
    translation_mm: NDArray[np.float64]

    @property
    def matrix(self) -> NDArray[np.float64]:
        """4x4 homogeneous transform (mm)."""
        t = np.eye(4)
        t[:3, :3] = self.rotation
        t[:3, 3] = self.translation_mm
        return t

    def apply(self, points_mm: ArrayLike) -> NDArray[np.float64]:
        """Transform points: (3,) -> (3,), (k, 3) -> (k, 3)."""
        p = np.asarray(points_mm, dtype=float)
        return p @ self.rotation.T + self.translation_mm

    def inverse(self) -> "RigidTransform":
        """The transform back."""
        return RigidTransform(self.rotation.T.copy(), -self.rotation.T @ self.translation_mm)

    @staticmethod
    def from_matrix(matrix: ArrayLike) -> "RigidTransform":
        """From a 4x4 homogeneous transform (mm)."""
        t = np.asarray(matrix, dtype=float)
        if t.shape != (4, 4):
            raise CampaignInputError(f"transform matrix must be 4x4, got shape {t.shape}")
        return RigidTransform(t[:3, :3].copy(), t[:3, 3].copy())

    def to_dict(self) -> dict[str, list]:
        """JSON-friendly: matrix rows plus KUKA A, B, C (deg) and translation (mm)."""
        return {
            "matrix": self.matrix.tolist(),
            "translation_mm": self.translation_mm.tolist(),
            "abc_deg": matrix_to_abc(self.rotation).tolist(),
        }

    @staticmethod
    def from_dict(data: dict) -> "RigidTransform":
        """Inverse of to_dict (reads "matrix")."""
        if "matrix" not in data:
            raise CampaignInputError(f"transform needs a 'matrix' key, got keys {sorted(data)}")
        return RigidTransform.from_matrix(data["matrix"])


@dataclass(frozen=True)
class Registration:
    """Rigid best fit of measured (tracker frame) onto nominal (base frame) points.

    transform maps tracker coordinates to the base frame; residuals_mm = transform(measured)
    - nominal per point; rms/max/mean of their norms in mm.
    """

    transform: RigidTransform
    residuals_mm: NDArray[np.float64]
    rms_mm: float
    max_mm: float
    mean_mm: float
    n_points: int

    def apply(self, measured_mm: ArrayLike) -> NDArray[np.float64]:
        """Tracker-frame points to the base frame."""
        return self.transform.apply(measured_mm)


def register_frames(nominal_mm: ArrayLike, measured_mm: ArrayLike) -> Registration:
    """Kabsch/Umeyama rigid fit (rotation + translation, no scale) of measured to nominal.

    Minimises sum |R m_i + t - n_i|^2; needs at least 3 non-collinear points."""
    nominal = checked_matrix(nominal_mm, 3, "nominal_mm")
    measured = checked_matrix(measured_mm, 3, "measured_mm")
    if nominal.shape != measured.shape:
        raise CampaignInputError(
            f"nominal_mm {nominal.shape} and measured_mm {measured.shape} must have the same shape"
        )
    if nominal.shape[0] < 3:
        raise CampaignInputError(f"registration needs at least 3 points, got {nominal.shape[0]}")
    mean_n, mean_m = nominal.mean(axis=0), measured.mean(axis=0)
    cov = (nominal - mean_n).T @ (measured - mean_m)
    u, s, vt = np.linalg.svd(cov)
    if s[1] <= 1e-9 * max(s[0], 1e-300):
        raise CampaignInputError("registration points are collinear (or coincide): the rotation is undetermined")
    d = np.sign(np.linalg.det(u @ vt)) or 1.0  # no reflections
    rotation = u @ np.diag([1.0, 1.0, d]) @ vt
    translation = mean_n - rotation @ mean_m
    transform = RigidTransform(rotation, translation)
    residuals = transform.apply(measured) - nominal
    norms = np.linalg.norm(residuals, axis=1)
    return Registration(
        transform, residuals, float(np.sqrt(np.mean(norms**2))), float(norms.max()), float(norms.mean()), len(norms)
    )


def measurement_errors(robot_nominal: Robot, q_deg: ArrayLike, measured_base_mm: ArrayLike) -> NDArray[np.float64]:
    """e_i = measured (base frame) - nominal FK of the measurement point at q_i (m x 3 mm)."""
    q = checked_matrix(q_deg, robot_nominal.n_joints, "q_deg")
    measured = checked_matrix(measured_base_mm, 3, "measured_base_mm")
    if measured.shape[0] != q.shape[0]:
        raise CampaignInputError(f"{q.shape[0]} poses but {measured.shape[0]} measured points")
    return measured - robot_nominal.fk_batch(q)[0]


def error_stats(norms_mm: ArrayLike) -> dict[str, float]:
    """mean, max, min, p95 and rmse (mm) of error norms, plus n."""
    v = np.asarray(norms_mm, dtype=float).reshape(-1)
    if v.size == 0:
        raise CampaignInputError("no error values to summarise")
    return {
        "n": int(v.size),
        "mean_mm": float(v.mean()),
        "max_mm": float(v.max()),
        "min_mm": float(v.min()),
        "p95_mm": float(np.percentile(v, 95)),
        "rmse_mm": float(np.sqrt(np.mean(v**2))),
    }


__all__ = [
    "Registration",
    "RigidTransform",
    "error_stats",
    "measurement_errors",
    "register_frames",
]
