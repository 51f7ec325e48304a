"""Pose planning for a measurement campaign: reachable, well-conditioned tool poses in a box.

Also the approach direction of each joint along the planned visiting order (the Kriging's
lost-motion input columns, control.error_model_fit.kriging_inputs).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from control.campaign_input import CampaignInputError, checked_matrix, checked_vector
from control.error_map import condition_number
from control.kinematics import Robot

#: IK seed near the paper's workspace (tool tilted down in front of the robot).
DEFAULT_Q_SEED_DEG = (0.0, -70.0, 100.0, 0.0, 60.0, 0.0)


@dataclass(frozen=True)
class PosePlan:
    """Planned poses (rows in visiting order) and what was rejected on the way.

    kinds[i] is "random", "corner" or "edge". rejected_reasons counts candidate targets
    that failed, by reason ("ik: no_convergence", "joint_margin: A5", "wrist_singularity",
    "condition", ...); `rejected` is their total.
    """

    names: tuple[str, ...]
    positions_mm: NDArray[np.float64]
    abc_deg: NDArray[np.float64]
    q_deg: NDArray[np.float64]
    kinds: tuple[str, ...]
    rejected: int
    rejected_reasons: dict[str, int]

    def __len__(self) -> int:
        return len(self.names)

    def reordered(self, order: ArrayLike, name_prefix: str | None = None) -> "PosePlan":
        """The same poses visited in another order (a permutation of row indices); with
        name_prefix the points are renamed in the new visiting order."""
        idx = np.asarray(order, dtype=int).reshape(-1)
        if sorted(idx.tolist()) != list(range(len(self))):
            raise CampaignInputError(f"order must be a permutation of 0..{len(self) - 1}")
        names = tuple(self.names[i] for i in idx)
        if name_prefix is not None:
            width = max(3, len(str(len(self))))
            names = tuple(f"{name_prefix}{k + 1:0{width}d}" for k in range(len(self)))
        return PosePlan(
            names,
            self.positions_mm[idx],
            self.abc_deg[idx],
            self.q_deg[idx],
            tuple(self.kinds[i] for i in idx),
            self.rejected,
            dict(self.rejected_reasons),
        )


def box_coverage_points(
    box_center_mm: ArrayLike, box_size_mm: ArrayLike, n_points: int
) -> tuple[NDArray[np.float64], list[str]]:
    """Up to n_points on the box's boundary: the 8 corners first, then points spread along
    the 12 edges (midpoints, then quarter points, ...). Returns (k x 3 mm, kinds)."""
    center = checked_vector(box_center_mm, 3, "box_center_mm")
    half = checked_vector(box_size_mm, 3, "box_size_mm") / 2.0
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float)
    points = [center + s * half for s in signs]
    kinds = ["corner"] * 8
    # edges: two coordinates at +-half, one running along the edge
    edges = []
    for axis in range(3):
        others = [a for a in range(3) if a != axis]
        for s1 in (-1, 1):
            for s2 in (-1, 1):
                edges.append((axis, others, s1, s2))
    level = 1
    while len(points) < n_points and level < 8:
        fractions = [(2 * k + 1) / 2**level for k in range(2 ** (level - 1))]  # 1/2; 1/4, 3/4; ...
        for fraction in fractions:
            for axis, others, s1, s2 in edges:
                p = center.copy()
                p[axis] = center[axis] - half[axis] + 2 * half[axis] * fraction
                p[others[0]] = center[others[0]] + s1 * half[others[0]]
                p[others[1]] = center[others[1]] + s2 * half[others[1]]
                points.append(p)
                kinds.append("edge")
        level += 1
    return np.array(points[:n_points]), kinds[:n_points]


def plan_poses(
    robot: Robot,
    n: int,
    box_center_mm: ArrayLike,
    box_size_mm: ArrayLike,
    nominal_abc_deg: ArrayLike,
    abc_halfrange_deg: float,
    rng: np.random.Generator,
    *,
    q_seed_deg: ArrayLike = DEFAULT_Q_SEED_DEG,
    min_abs_q5_deg: float = 5.0,
    max_condition: float = 20.0,
    joint_margin_deg: float = 2.0,
    coverage: Literal["random", "edges"] = "random",
    edge_fraction: float = 0.2,
    name_prefix: str = "P",
    max_attempts: int | None = None,
) -> PosePlan:
    """n reachable poses of the robot's tool frame (the measurement point) in a box.

    Positions uniform in the box (base frame, mm), orientation KUKA A, B, C uniform within
    nominal_abc_deg +/- abc_halfrange_deg. Each target is solved by IK from q_seed_deg (one
    configuration branch) and kept only if it converged, every joint is at least
    joint_margin_deg inside its limits, |A5| >= min_abs_q5_deg (wrist singularity) and the
    A1-A3 position Jacobian's condition number is <= max_condition (the error map inverts
    it). coverage="edges": the first round(edge_fraction * n) targets are the box's corners
    and edge points (box_coverage_points, random orientation; a boundary point that fails is
    retried with another orientation, then replaced by a random one), the rest random; the
    boundary poses come first in the returned order (shuffle for random approach history).
    """
    if n < 1:
        raise CampaignInputError(f"n must be >= 1, got {n}")
    center = checked_vector(box_center_mm, 3, "box_center_mm")
    size = checked_vector(box_size_mm, 3, "box_size_mm")
    if np.any(size < 0):
        raise CampaignInputError(f"box_size_mm must be >= 0, got {size.tolist()}")
    abc0 = checked_vector(nominal_abc_deg, 3, "nominal_abc_deg")
    if not abc_halfrange_deg >= 0:
        raise CampaignInputError(f"abc_halfrange_deg must be >= 0, got {abc_halfrange_deg}")
    if coverage not in ("random", "edges"):
        raise CampaignInputError(f"coverage must be 'random' or 'edges', got {coverage!r}")
    if not 0.0 <= edge_fraction <= 1.0:
        raise CampaignInputError(f"edge_fraction must be in [0, 1], got {edge_fraction}")
    seed = checked_vector(q_seed_deg, robot.n_joints, "q_seed_deg")
    lower = robot.lower_deg + joint_margin_deg
    upper = robot.upper_deg - joint_margin_deg
    max_attempts = max_attempts if max_attempts is not None else 50 * n + 100

    boundary: list[NDArray[np.float64]] = []
    boundary_kinds: list[str] = []
    if coverage == "edges":
        pts, kinds = box_coverage_points(center, size, int(round(edge_fraction * n)))
        boundary, boundary_kinds = list(pts), kinds

    reasons: dict[str, int] = {}
    positions, orientations, solutions, kinds_out = [], [], [], []

    def attempt(position: NDArray[np.float64]) -> bool:
        abc = abc0 + rng.uniform(-abc_halfrange_deg, abc_halfrange_deg, 3)
        reason = _pose_problem(robot, position, abc, seed, lower, upper, min_abs_q5_deg, max_condition)
        if isinstance(reason, str):
            reasons[reason] = reasons.get(reason, 0) + 1
            return False
        positions.append(position)
        orientations.append(abc)
        solutions.append(reason)
        return True

    attempts = 0
    for position, kind in zip(boundary, boundary_kinds):
        for _ in range(5):
            attempts += 1
            if attempt(position):
                kinds_out.append(kind)
                break
    while len(solutions) < n:
        if attempts >= max_attempts:
            raise CampaignInputError(
                f"only {len(solutions)} of {n} poses found in {attempts} attempts (rejections: {reasons}); "
                "check the box, the orientation range and the IK seed"
            )
        attempts += 1
        if attempt(center + rng.uniform(-0.5, 0.5, 3) * size):
            kinds_out.append("random")
    width = max(3, len(str(n)))
    names = tuple(f"{name_prefix}{k + 1:0{width}d}" for k in range(n))
    return PosePlan(
        names,
        np.array(positions),
        np.array(orientations),
        np.array(solutions),
        tuple(kinds_out),
        int(sum(reasons.values())),
        reasons,
    )


def _pose_problem(
    robot: Robot,
    position: NDArray[np.float64],
    abc: NDArray[np.float64],
    seed: NDArray[np.float64],
    lower: NDArray[np.float64],
    upper: NDArray[np.float64],
    min_abs_q5_deg: float,
    max_condition: float,
) -> str | NDArray[np.float64]:
    """The joint solution of a target, or the reason it is rejected."""
    result = robot.ik(position, abc_deg=abc, q_seed_deg=seed)
    if not result.success:
        return f"ik: {result.reason.split(':')[0]}"
    q = result.q_deg
    outside = np.flatnonzero((q < lower) | (q > upper))
    if outside.size:
        return "joint_margin: " + ",".join(robot.description.joints[i].name for i in outside)
    if robot.n_joints >= 5 and abs(q[4]) < min_abs_q5_deg:
        return "wrist_singularity"
    if condition_number(robot.position_jacobian(q), (1, 2, 3)) > max_condition:
        return "condition"
    return q


def approach_directions(
    q_deg: ArrayLike, q_start_deg: ArrayLike, initial_direction: float = 1.0
) -> NDArray[np.float64]:
    """Direction (+1 / -1) in which each joint arrived at each pose, visiting the rows of
    q_deg in order from q_start_deg. A joint that does not move keeps its last direction
    (initial_direction before its first move). m x n."""
    q = checked_matrix(q_deg, None, "q_deg")
    start = checked_vector(q_start_deg, q.shape[1], "q_start_deg")
    previous = np.vstack([start, q[:-1]])
    step = q - previous
    out = np.empty_like(q)
    last = np.full(q.shape[1], float(np.sign(initial_direction) or 1.0))
    for i in range(q.shape[0]):
        moving = np.abs(step[i]) > 1e-9
        last = np.where(moving, np.sign(step[i]), last)
        out[i] = last
    return out


__all__ = [
    "DEFAULT_Q_SEED_DEG",
    "PosePlan",
    "approach_directions",
    "box_coverage_points",
    "plan_poses",
]
