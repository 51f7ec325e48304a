"""Rotation helpers: elementary rotations, URDF roll-pitch-yaw and KUKA A, B, C angles.

Both URDF rpy (roll, pitch, yaw) and KUKA A, B, C are ZYX Euler angles:
    R = Rz(yaw) Ry(pitch) Rx(roll)        (URDF, rpy = (roll, pitch, yaw))
    R = Rz(A)   Ry(B)     Rx(C)           (KUKA, abc = (A, B, C))
so abc = (yaw, pitch, roll) of the same matrix. All angles here are in degrees.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray


def rot_x(angle_deg: float) -> NDArray[np.float64]:
    """Rotation matrix about x by angle_deg."""
    c, s = math.cos(math.radians(angle_deg)), math.sin(math.radians(angle_deg))
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle_deg: float) -> NDArray[np.float64]:
    """Rotation matrix about y by angle_deg."""
    c, s = math.cos(math.radians(angle_deg)), math.sin(math.radians(angle_deg))
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(angle_deg: float) -> NDArray[np.float64]:
    """Rotation matrix about z by angle_deg."""
    c, s = math.cos(math.radians(angle_deg)), math.sin(math.radians(angle_deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def abc_to_matrix(abc_deg: ArrayLike) -> NDArray[np.float64]:
    """KUKA A, B, C (deg) -> rotation matrix R = Rz(A) Ry(B) Rx(C)."""
    a, b, c = _three(abc_deg, "abc_deg")
    return rot_z(a) @ rot_y(b) @ rot_x(c)


def matrix_to_abc(rotation: ArrayLike) -> NDArray[np.float64]:
    """Rotation matrix -> KUKA A, B, C (deg), B in [-90, 90].

    At gimbal lock (|B| = 90 deg) only A -/+ C is defined; C is then set to 0.
    """
    r = _rotation(rotation)
    cos_b = math.hypot(r[0, 0], r[1, 0])
    b = math.atan2(-r[2, 0], cos_b)
    if cos_b > 1e-12:
        a = math.atan2(r[1, 0], r[0, 0])
        c = math.atan2(r[2, 1], r[2, 2])
    else:  # gimbal lock: fold everything into A
        a = math.atan2(-r[0, 1], r[1, 1])
        c = 0.0
    return np.degrees(np.array([a, b, c]))


def rpy_to_matrix(rpy_deg: ArrayLike) -> NDArray[np.float64]:
    """URDF roll, pitch, yaw (deg) -> rotation matrix Rz(yaw) Ry(pitch) Rx(roll)."""
    roll, pitch, yaw = _three(rpy_deg, "rpy_deg")
    return rot_z(yaw) @ rot_y(pitch) @ rot_x(roll)


def matrix_to_rpy(rotation: ArrayLike) -> NDArray[np.float64]:
    """Rotation matrix -> URDF roll, pitch, yaw (deg)."""
    a, b, c = matrix_to_abc(rotation)
    return np.array([c, b, a])


def rotation_angle_deg(rotation_a: ArrayLike, rotation_b: ArrayLike) -> float:
    """Angle (deg) of the relative rotation between two rotation matrices."""
    rel = _rotation(rotation_a).T @ _rotation(rotation_b)
    cos_angle = min(1.0, max(-1.0, (np.trace(rel) - 1.0) / 2.0))
    # acos is inaccurate near 0; use the skew part there.
    skew = np.array([rel[2, 1] - rel[1, 2], rel[0, 2] - rel[2, 0], rel[1, 0] - rel[0, 1]])
    return math.degrees(math.atan2(0.5 * float(np.linalg.norm(skew)), cos_angle))


def _three(values: ArrayLike, name: str) -> tuple[float, float, float]:
    arr = np.asarray(values, dtype=float).reshape(-1)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be 3 finite numbers, got {values!r}")
    return float(arr[0]), float(arr[1]), float(arr[2])


def _rotation(rotation: ArrayLike) -> NDArray[np.float64]:
    r = np.asarray(rotation, dtype=float)
    if r.shape != (3, 3) or not np.all(np.isfinite(r)):
        raise ValueError(f"rotation must be a finite 3x3 matrix, got shape {r.shape}")
    return r
