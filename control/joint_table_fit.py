"""Measurement campaigns: plan poses, register the tracker frame, fit and validate error models.

The same computation serves a real cell and the digital twin (pure numpy in/out, no I/O;
files and plots live in campaign.files / campaign.plots):

    plan = plan_poses(robot, 200, box_center_mm, box_size_mm, nominal_abc_deg, 15.0, rng)
    ... the robot visits plan.q_deg, the tracker measures the measurement point ...
    reg = register_frames(nominal_mm, measured_tracker_mm)     # tracker -> base rigid fit
    errors = measurement_errors(robot, q, reg.apply(measured_tracker_mm))
    model = fit_error_model(q, errors)                         # universal Kriging (paper)
    stats = validate(model, q_val, errors_val).stats           # mean/max/min/p95/rmse mm

Conventions: joint angles in deg (commanded), positions in mm in the robot base frame,
error = measured - nominal FK (what control.compensation expects of an error model).

Baselines: `geometric_calibration` identifies joint-placement errors (zero offsets, joint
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
from typing import Any, Callable, Literal, Sequence

import numpy as np
import scipy.optimize
from numpy.typing import ArrayLike, NDArray

from control.error_map import condition_number
from control.joints import axis_name, joint_indexes, joint_number
from control.kinematics import Robot
from control.robot_description import GeometryErrors, RobotDescription, perturbed_description
from control.kriging import Kriging
from control.rotations import matrix_to_abc, rpy_to_matrix

Progress = Callable[[str], None]

#: IK seed near the paper's workspace (tool tilted down in front of the robot).
DEFAULT_Q_SEED_DEG = (0.0, -70.0, 100.0, 0.0, 60.0, 0.0)


class CampaignInputError(ValueError):
    """Campaign data that cannot be used (shape, NaN, too few points); the message says which."""


# --------------------------------------------------------------------------------------
# pose planning
# --------------------------------------------------------------------------------------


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
    center = _vector(box_center_mm, 3, "box_center_mm")
    half = _vector(box_size_mm, 3, "box_size_mm") / 2.0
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
    center = _vector(box_center_mm, 3, "box_center_mm")
    size = _vector(box_size_mm, 3, "box_size_mm")
    if np.any(size < 0):
        raise CampaignInputError(f"box_size_mm must be >= 0, got {size.tolist()}")
    abc0 = _vector(nominal_abc_deg, 3, "nominal_abc_deg")
    if not abc_halfrange_deg >= 0:
        raise CampaignInputError(f"abc_halfrange_deg must be >= 0, got {abc_halfrange_deg}")
    if coverage not in ("random", "edges"):
        raise CampaignInputError(f"coverage must be 'random' or 'edges', got {coverage!r}")
    if not 0.0 <= edge_fraction <= 1.0:
        raise CampaignInputError(f"edge_fraction must be in [0, 1], got {edge_fraction}")
    seed = _vector(q_seed_deg, robot.n_joints, "q_seed_deg")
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
    q = _matrix(q_deg, None, "q_deg")
    start = _vector(q_start_deg, q.shape[1], "q_start_deg")
    previous = np.vstack([start, q[:-1]])
    step = q - previous
    out = np.empty_like(q)
    last = np.full(q.shape[1], float(np.sign(initial_direction) or 1.0))
    for i in range(q.shape[0]):
        moving = np.abs(step[i]) > 1e-9
        last = np.where(moving, np.sign(step[i]), last)
        out[i] = last
    return out


# --------------------------------------------------------------------------------------
# registration
# --------------------------------------------------------------------------------------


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
    nominal = _matrix(nominal_mm, 3, "nominal_mm")
    measured = _matrix(measured_mm, 3, "measured_mm")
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


# --------------------------------------------------------------------------------------
# errors, Kriging fit and validation
# --------------------------------------------------------------------------------------


def measurement_errors(robot_nominal: Robot, q_deg: ArrayLike, measured_base_mm: ArrayLike) -> NDArray[np.float64]:
    """e_i = measured (base frame) - nominal FK of the measurement point at q_i (m x 3 mm)."""
    q = _matrix(q_deg, robot_nominal.n_joints, "q_deg")
    measured = _matrix(measured_base_mm, 3, "measured_base_mm")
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


@dataclass(frozen=True)
class KrigingSettings:
    """The compensation's Kriging settings ([kriging] of the budget file) plus options.

    approach_joints: joint numbers (1 = A1) whose approach direction (+1/-1) becomes an extra
    Kriging input column (see kriging_inputs); empty = joint angles only, as in the paper.
    shared_theta: one theta for x, y, z (DACE, the paper's toolbox; default) or one per
    output (about 3x the fit time, no better on KR210-like data in bench_campaign).
    """

    trend: Literal["constant", "linear", "quadratic"] = "linear"
    theta_bounds: tuple[float, float] = (1e-3, 1e2)
    n_starts: int = 30
    n_screen: int = 100
    shared_theta: bool = True
    seed: int = 0
    approach_joints: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        # The gateway's planner builds the approach columns in ascending joint order; a model
        # fitted in another order would read each column as the wrong joint's direction.
        joints = [int(j) for j in self.approach_joints]
        if len(set(joints)) != len(joints):
            raise CampaignInputError(f"approach_joints {joints}: each joint once")
        object.__setattr__(self, "approach_joints", tuple(sorted(joints)))

    @staticmethod
    def from_section(section: dict, **overrides) -> "KrigingSettings":
        """From a budget file's [kriging] table (keys trend, theta_bounds, n_starts)."""
        known = {"trend", "theta_bounds", "n_starts"}
        unknown = set(section) - known
        if unknown:
            raise CampaignInputError(f"[kriging]: unknown keys {sorted(unknown)} (expected {sorted(known)})")
        values: dict[str, Any] = {}
        if "trend" in section:
            values["trend"] = str(section["trend"])
        if "theta_bounds" in section:
            bounds = section["theta_bounds"]
            if len(bounds) != 2:
                raise CampaignInputError(f"[kriging] theta_bounds must be [low, high], got {bounds!r}")
            values["theta_bounds"] = (float(bounds[0]), float(bounds[1]))
        if "n_starts" in section:
            values["n_starts"] = int(section["n_starts"])
        values.update(overrides)
        return KrigingSettings(**values)


def kriging_inputs(
    q_deg: ArrayLike, approach: ArrayLike | None = None, approach_joints: Sequence[int] = ()
) -> NDArray[np.float64]:
    """Kriging input rows: joint angles (deg), plus the approach direction (+1/-1) of each
    joint number in approach_joints (1 = A1) as extra columns, in that order.

    Why: lost motion shifts a joint by about +/- half its backlash depending on the side it
    came from; that is not a smooth function of q, so the joint angles alone cannot predict
    it, while a +/-1 column lets the model learn one offset per side (the model standardises
    columns and fits a correlation length per column, so the +/-1 scale does not matter).
    """
    q = _matrix(q_deg, None, "q_deg")
    joints = [int(j) for j in approach_joints]
    if not joints:
        return q
    if approach is None:
        raise CampaignInputError(f"approach directions are needed for approach_joints {joints}")
    a = _matrix(approach, q.shape[1], "approach")
    if a.shape[0] != q.shape[0]:
        raise CampaignInputError(f"approach has {a.shape[0]} rows, q_deg {q.shape[0]}")
    try:
        columns = list(joint_indexes(joints, q.shape[1]))
    except ValueError as exc:
        raise CampaignInputError(f"approach_joints {joints}: {exc}") from None
    return np.hstack([q, a[:, columns]])


def fit_error_model(
    q_deg: ArrayLike,
    errors_mm: ArrayLike,
    settings: KrigingSettings = KrigingSettings(),
    *,
    approach: ArrayLike | None = None,
    min_points: int | None = None,
    progress: Progress | None = None,
) -> Kriging:
    """Universal Kriging of the position error (m x 3 mm) over joint space (m x n deg).

    With settings.approach_joints the inputs get the approach-direction columns (approach:
    m x n signs, see approach_directions); predictions then need the same columns
    (kriging_inputs). min_points: refuse fewer samples (default: 2 per trend term)."""
    q = _matrix(q_deg, None, "q_deg")
    errors = _matrix(errors_mm, 3, "errors_mm")
    if errors.shape[0] != q.shape[0]:
        raise CampaignInputError(f"{q.shape[0]} poses but {errors.shape[0]} error rows")
    x = kriging_inputs(q, approach, settings.approach_joints)
    n_terms = {
        "constant": 1,
        "linear": 1 + x.shape[1],
        "quadratic": 1 + x.shape[1] + x.shape[1] * (x.shape[1] + 1) // 2,
    }.get(settings.trend)
    if n_terms is None:
        raise CampaignInputError(f"trend must be 'constant', 'linear' or 'quadratic', got {settings.trend!r}")
    need = min_points if min_points is not None else 2 * n_terms
    if q.shape[0] < need:
        raise CampaignInputError(
            f"{q.shape[0]} sample points are too few for a {settings.trend} Kriging "
            f"on {x.shape[1]} inputs (need >= {need})"
        )
    t0 = time.perf_counter()
    if progress:
        progress(f"fitting Kriging: {q.shape[0]} samples, {x.shape[1]} inputs, {settings.n_starts} starts")
    if settings.shared_theta:
        model = _kriging(settings, True).fit(x, errors)
    else:
        # one theta per output: fit output by output to report progress, then refit jointly at
        # the found thetas (cheap: no search) so the result is one model object
        thetas = []
        for k, axis in enumerate("xyz"):
            thetas.append(_kriging(settings, True).fit(x, errors[:, k]).theta)
            if progress:
                progress(f"  {axis}: theta found ({k + 1}/3, {time.perf_counter() - t0:.1f} s)")
        model = _kriging(settings, False).fit(x, errors, theta=np.stack(thetas))
    if progress:
        progress(f"Kriging fitted in {time.perf_counter() - t0:.1f} s")
    return model


def _kriging(settings: KrigingSettings, shared: bool) -> Kriging:
    return Kriging(
        regression=settings.trend,
        theta_bounds=settings.theta_bounds,
        shared_theta=shared,
        n_starts=settings.n_starts,
        n_screen=max(settings.n_screen, settings.n_starts),
        seed=settings.seed,
    )


@dataclass(frozen=True)
class ValidationResult:
    """Residual = measured error - predicted error at held-out poses."""

    residual_mm: NDArray[np.float64]
    residual_norm_mm: NDArray[np.float64]
    stats: dict[str, float]


def validate(model, q_deg: ArrayLike, errors_mm: ArrayLike, *, inputs: ArrayLike | None = None) -> ValidationResult:
    """Residual of an error model (anything with predict(X (k, n)) -> (k, 3) mm) at
    held-out poses; inputs overrides the model inputs (e.g. kriging_inputs with approach
    columns), default q_deg itself. model None: the errors themselves (uncompensated)."""
    q = _matrix(q_deg, None, "q_deg")
    errors = _matrix(errors_mm, 3, "errors_mm")
    if errors.shape[0] != q.shape[0]:
        raise CampaignInputError(f"{q.shape[0]} poses but {errors.shape[0]} error rows")
    if model is None:
        residual = errors.copy()
    else:
        x = q if inputs is None else _matrix(inputs, None, "inputs")
        residual = errors - np.asarray(model.predict(x), dtype=float).reshape(errors.shape)
    norms = np.linalg.norm(residual, axis=1)
    return ValidationResult(residual, norms, error_stats(norms))


# --------------------------------------------------------------------------------------
# model-based geometric calibration (Levenberg-Marquardt)
# --------------------------------------------------------------------------------------

#: Typical sizes used to scale parameters (kr210.md error magnitudes): deg, mm, deg, mm.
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
    v = _vector(values, 7 * n_joints + 3, "parameter values")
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
    q = _matrix(q_deg, len(description.joints), "q_deg")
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
    q = _matrix(q_deg, n, "q_deg")
    measured = _matrix(measured_mm, 3, "measured_mm")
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
    values = _vector(parameter_values, len(names), "parameter_values")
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


# --------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------


def _vector(values: ArrayLike, n: int, name: str) -> NDArray[np.float64]:
    try:
        v = np.asarray(values, dtype=float).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise CampaignInputError(f"{name} must be {n} numbers, got {values!r}") from exc
    if v.shape != (n,) or not np.all(np.isfinite(v)):
        raise CampaignInputError(f"{name} must be {n} finite numbers, got {np.asarray(values).tolist()!r}")
    return v


def _matrix(values: ArrayLike, n_cols: int | None, name: str) -> NDArray[np.float64]:
    try:
        a = np.asarray(values, dtype=float)
    except (TypeError, ValueError) as exc:
        raise CampaignInputError(f"{name} must be a numeric array") from exc
    if a.ndim != 2 or (n_cols is not None and a.shape[1] != n_cols):
        want = f"m x {n_cols}" if n_cols is not None else "2-D"
        raise CampaignInputError(f"{name} must be an {want} array, got shape {a.shape}")
    bad = np.argwhere(~np.isfinite(a))
    if bad.size:
        raise CampaignInputError(f"{name} row {int(bad[0, 0])} is not finite: {a[bad[0, 0]].tolist()}")
    return a


__all__ = [
    "CalibratedErrorModel",
    "CalibrationResult",
    "CampaignInputError",
    "DEFAULT_Q_SEED_DEG",
    "JointTableModel",
    "KrigingSettings",
    "PosePlan",
    "Registration",
    "RigidTransform",
    "ValidationResult",
    "approach_directions",
    "box_coverage_points",
    "calibrated_description",
    "calibration_residuals",
    "error_stats",
    "errors_from_parameters",
    "fit_error_model",
    "geometric_calibration",
    "identifiable_parameters",
    "kriging_inputs",
    "measurement_errors",
    "parameter_pool",
    "parameters_from_errors",
    "plan_poses",
    "register_frames",
    "validate",
]
