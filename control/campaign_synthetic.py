"""A synthetic measurement cell for campaign tests and benchmarks (no twin, no I/O).

A "true" KR210 (control.robot_description.perturbed_description with sigmas from the budget's
[geometry] and [tool] sections) seen by a tracker in its own frame (a rigid transform away
from the robot base), with per-measurement noise. Optional non-geometric errors, simplified
on purpose (the digital twin in sim_devices/ is the faithful model):

- gravity twist of A2 and A3: joint angle error proportional to the horizontal lever arms of
  the upper arm and forearm (cos of their elevation), zero at the mastering pose (HOME),
  amplitude `twist_deg` at the largest lever;
- lost motion: each joint sits -share * lost/2 * s off its command, s = +1/-1 the direction
  it arrived from (control.pose_plan.approach_directions);
- repeatability: joint noise (deg) before the kinematics and Cartesian noise (mm) after.

    cell = SyntheticCell.draw(nominal_description, seed=1)
    measured_tracker_mm = cell.measure(q_deg, approach, rng)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from control.registration import RigidTransform
from control.kinematics import Robot
from control.robot_description import (
    KR210_HOME_DEG,
    GeometryErrors,
    RobotDescription,
    draw_geometry_errors,
    perturbed_description,
)
from control.rotations import rpy_to_matrix

#: [geometry] and [tool] sigmas of the shipped budget (kr210_budget.toml).
BUDGET_TRANS_SIGMA_MM = (0.2, 0.2, 0.2, 0.15, 0.15, 0.1)
BUDGET_ROT_SIGMA_DEG = (0.01,) * 6
BUDGET_ZERO_SIGMA_DEG = (0.01, 0.01, 0.01, 0.01, 0.015, 0.015)
BUDGET_SMR_SIGMA_MM = 0.15
#: [backlash] lost_motion_arcmin of the shipped budget.
BUDGET_LOST_MOTION_DEG = tuple(v / 60.0 for v in (0.5, 1.0, 1.0, 1.0, 1.0, 1.0))


@dataclass(frozen=True)
class SyntheticCell:
    """True robot + tracker placement + error options (see module docstring)."""

    nominal: RobotDescription
    errors: GeometryErrors
    tracker_from_base: RigidTransform
    tracker_sigma_mm: float = 0.010
    cart_sigma_mm: float = 0.010
    joint_sigma_deg: tuple[float, ...] = (0.0003, 0.0003, 0.0003, 0.0005, 0.0005, 0.0005)
    twist_deg: float = 0.0
    lost_motion_deg: tuple[float, ...] = (0.0,) * 6
    lost_motion_share: float = 0.6

    @staticmethod
    def draw(
        nominal: RobotDescription,
        seed: int,
        *,
        non_geometric: bool = True,
        noise: bool = True,
        tracker_distance_mm: float = 3500.0,
    ) -> "SyntheticCell":
        """A cell with budget-sized geometry errors; non_geometric adds twist (0.01 deg) and
        the budget's lost motion; noise=False makes measurements exact."""
        rng = np.random.default_rng(seed)
        errors = draw_geometry_errors(
            rng, BUDGET_TRANS_SIGMA_MM, BUDGET_ROT_SIGMA_DEG, BUDGET_ZERO_SIGMA_DEG, BUDGET_SMR_SIGMA_MM
        )
        yaw = rng.uniform(-180.0, 180.0)
        rotation = rpy_to_matrix([rng.normal(0, 0.5), rng.normal(0, 0.5), yaw])
        # tracker a few metres away, looking at the box: base origin seen from the tracker
        translation = np.array(
            [
                tracker_distance_mm * math.cos(math.radians(yaw)),
                tracker_distance_mm * math.sin(math.radians(yaw)),
                -800.0,
            ]
        )
        return SyntheticCell(
            nominal,
            errors,
            RigidTransform(rotation, translation),
            tracker_sigma_mm=0.010 if noise else 0.0,
            cart_sigma_mm=0.010 if noise else 0.0,
            joint_sigma_deg=(0.0003, 0.0003, 0.0003, 0.0005, 0.0005, 0.0005) if noise else (0.0,) * 6,
            twist_deg=0.010 if non_geometric else 0.0,
            lost_motion_deg=BUDGET_LOST_MOTION_DEG if non_geometric else (0.0,) * 6,
        )

    @property
    def true_description(self) -> RobotDescription:
        return perturbed_description(self.nominal, self.errors)

    def joint_errors_deg(
        self, q_deg: ArrayLike, approach: ArrayLike | None, rng: np.random.Generator | None
    ) -> NDArray[np.float64]:
        """True minus commanded joint angles (deg) from twist, lost motion and noise."""
        q = np.asarray(q_deg, dtype=float)
        out = np.zeros_like(q)
        if self.twist_deg:
            out += self._twist(q) - self._twist(np.asarray(KR210_HOME_DEG)[None, :])
        if any(self.lost_motion_deg):
            if approach is None:
                raise ValueError("approach directions are needed when the cell has lost motion")
            out -= self.lost_motion_share * 0.5 * np.asarray(self.lost_motion_deg) * np.asarray(approach, dtype=float)
        if rng is not None and any(self.joint_sigma_deg):
            out += rng.normal(size=q.shape) * np.asarray(self.joint_sigma_deg)
        return out

    def _twist(self, q: NDArray[np.float64]) -> NDArray[np.float64]:
        upper = np.cos(np.radians(q[:, 1]))  # upper arm horizontal share (vertical at A2 = -90)
        fore = np.cos(np.radians(q[:, 1] + q[:, 2]))  # forearm horizontal share (HOME: horizontal)
        out = np.zeros_like(q)
        # torque on A2 from both links (forearm heavier lever), on A3 from the forearm; a
        # loaded joint sags downward: negative for A2 leaning forward in this convention
        out[:, 1] = -self.twist_deg * (0.4 * upper + 0.6 * fore)
        out[:, 2] = -self.twist_deg * 0.7 * fore
        return out

    def true_positions_mm(
        self, q_deg: ArrayLike, approach: ArrayLike | None = None, rng: np.random.Generator | None = None
    ) -> NDArray[np.float64]:
        """Measurement-point positions in the robot base frame (mm), with the noise of rng."""
        q = np.asarray(q_deg, dtype=float)
        robot = Robot(self.true_description)
        positions = robot.fk_batch(q + self.joint_errors_deg(q, approach, rng))[0]
        if rng is not None and self.cart_sigma_mm:
            positions = positions + rng.normal(0.0, self.cart_sigma_mm, positions.shape)
        return positions

    def measure(
        self, q_deg: ArrayLike, approach: ArrayLike | None = None, rng: np.random.Generator | None = None
    ) -> NDArray[np.float64]:
        """What the tracker reports (its own frame, mm), with tracker noise from rng."""
        positions = self.tracker_from_base.apply(self.true_positions_mm(q_deg, approach, rng))
        if rng is not None and self.tracker_sigma_mm:
            positions = positions + rng.normal(0.0, self.tracker_sigma_mm, positions.shape)
        return positions
