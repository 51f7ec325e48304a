"""Campaign input checks: the error every campaign step raises and the array checks behind it.

The campaign computation serves a real cell and the digital twin alike (pure numpy in/out,
no I/O; files and plots live in campaign.files / campaign.plots). It is split by job, one module
each, all raising CampaignInputError:

    plan = plan_poses(robot, 200, box_center_mm, box_size_mm, nominal_abc_deg, 15.0, rng)  # control.pose_plan
    ... the robot visits plan.q_deg, the tracker measures the measurement point ...
    reg = register_frames(nominal_mm, measured_tracker_mm)     # control.registration: tracker -> base
    errors = measurement_errors(robot, q, reg.apply(measured_tracker_mm))  # control.registration
    model = fit_error_model(q, errors)                         # control.error_model_fit: universal Kriging
    stats = validate(model, q_val, errors_val).stats           # control.error_model_fit: mean/max/p95 mm
    cal = geometric_calibration(robot, q, reg.apply(measured_tracker_mm))  # control.joint_table_fit: LM

Conventions: joint angles in deg (commanded), positions in mm in the robot base frame,
error = measured - nominal FK (what control.compensation expects of an error model).
"""

from __future__ import annotations

from typing import Callable

import numpy as np
from numpy.typing import ArrayLike, NDArray

#: Progress callback of the long campaign steps (one line of text per call).
Progress = Callable[[str], None]


class CampaignInputError(ValueError):
    """Campaign data that cannot be used (shape, NaN, too few points); the message says which."""


def checked_vector(values: ArrayLike, n: int, name: str) -> NDArray[np.float64]:
    """values as n finite floats; CampaignInputError naming `name` otherwise."""
    try:
        v = np.asarray(values, dtype=float).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise CampaignInputError(f"{name} must be {n} numbers, got {values!r}") from exc
    if v.shape != (n,) or not np.all(np.isfinite(v)):
        raise CampaignInputError(f"{name} must be {n} finite numbers, got {np.asarray(values).tolist()!r}")
    return v


def checked_matrix(values: ArrayLike, n_cols: int | None, name: str) -> NDArray[np.float64]:
    """values as a finite 2-D float array (n_cols columns unless None); CampaignInputError naming `name` otherwise."""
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
    "CampaignInputError",
    "Progress",
    "checked_matrix",
    "checked_vector",
]
