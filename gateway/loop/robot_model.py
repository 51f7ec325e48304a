"""The robot the cell file selects ([robot] model or urdf), with control.tool_xyz_mm as its tool.

Read once at start-up, never in the cycle. Its joint limits bound every correction
(gateway.loop.settings.safety_limits) and the compensator's kinematics is built from it
(gateway.loop.control_setup.build_compensator). No Pinocchio here: the limits stay cheap.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET

from control.robot_description import (
    ROBOT_MODELS,
    Placement,
    RobotDescription,
    joint_limits_deg,
    load_urdf_description,
)
from drivers.options import ConfigError
from gateway.config import CellConfig

#: The gateway corrects A1..A6: the robot model must have six joints.
ROBOT_JOINTS = 6


def robot_description(config: CellConfig) -> RobotDescription:
    """The cell's robot: the built-in [robot] model, or the chain of [robot] urdf up to tip_link."""
    x, y, z = config.control.tool_xyz_mm
    tool = Placement((float(x), float(y), float(z)))
    robot = config.robot
    if not robot.urdf:
        return ROBOT_MODELS[robot.model](tool)  # a name gateway.config has checked
    path = config.resolve(robot.urdf)
    try:
        description = load_urdf_description(path, tip_link=robot.tip_link, tool=tool)
    except (OSError, ValueError, ET.ParseError) as exc:
        raise ConfigError("robot.urdf", str(path), f"a readable URDF with a chain to robot.tip_link ({exc})") from exc
    names = [joint.name for joint in description.joints]
    if len(names) != ROBOT_JOINTS:
        raise ConfigError(
            "robot.urdf",
            str(path),
            f"{ROBOT_JOINTS} revolute joints (A1..A6) up to {robot.tip_link!r}; the chain has {len(names)}: {names}",
        )
    lower, upper = joint_limits_deg(description)
    unbounded = [
        name for name, low, high in zip(names, lower, upper) if not (math.isfinite(low) and math.isfinite(high))
    ]
    if unbounded:
        raise ConfigError(
            "robot.urdf", str(path), f"revolute joints with finite <limit> (the safety limits): {unbounded} have none"
        )
    return description
