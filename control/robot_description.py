"""What a serial robot is, free of any kinematics library: joint table, builders, KR210 facts.

Units: joint angles in degrees, lengths in millimetres. A robot is described by a
`RobotDescription` (a joint table in URDF style: origin xyz/rpy in the parent joint frame at
q = 0, axis, limits, max speed, zero offset; plus the flange and a tool/measurement-point
offset). Builders:

- `kr210_r2700_extra_description()`     the nominal KUKA KR210 R2700 extra (ROS-I URDF data)
- `description_from_dh(rows, ...)`      standard DH (optional Hayati beta) or modified DH (Craig)
- `description_from_urdf(xml_text)`     a URDF chain; `load_urdf_description(path)` reads a file
- `perturbed_description(nominal, errors)`  the "true" robot of the digital twin

The KR210 facts (HOME, geometry, joint limits, axis speeds) are defined here and only here;
`ROBOT_MODELS` names the built-in robots a cell file may choose ([robot] model).
`control.kinematics.Robot(description)` builds the Pinocchio model of a description; this
module does not import Pinocchio, so code that only needs limits or HOME stays light.

Why one module of about 500 lines: the description, its DH and URDF readers and writer, and the
perturbation the twin draws all build and read the same JointSpec chain.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable, Literal, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from control.joints import joint_number
from control.rotations import matrix_to_rpy, rot_x, rot_y, rot_z, rpy_to_matrix

_MM_PER_M = 1000.0


@dataclass(frozen=True)
class JointSpec:
    """One revolute joint, URDF style.

    origin_xyz_mm / origin_rpy_deg: joint frame in the parent joint frame at q = 0.
    axis: rotation axis in the joint frame (normalised by the builder).
    zero_offset_deg: true joint angle minus commanded angle (0 for a nominal robot).
    """

    name: str
    origin_xyz_mm: tuple[float, float, float]
    axis: tuple[float, float, float]
    lower_deg: float
    upper_deg: float
    origin_rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    max_speed_deg_s: float = math.inf
    zero_offset_deg: float = 0.0


@dataclass(frozen=True)
class Placement:
    """A fixed frame offset: translation (mm) and URDF rpy rotation (deg)."""

    xyz_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def matrix(self) -> NDArray[np.float64]:
        """4x4 homogeneous transform in mm."""
        t = np.eye(4)
        t[:3, :3] = rpy_to_matrix(self.rpy_deg)
        t[:3, 3] = self.xyz_mm
        return t

    @staticmethod
    def from_matrix(transform: ArrayLike) -> "Placement":
        """Placement from a 4x4 homogeneous transform in mm."""
        t = np.asarray(transform, dtype=float)
        return Placement(_tuple3(t[:3, 3]), _tuple3(matrix_to_rpy(t[:3, :3])))


@dataclass(frozen=True)
class RobotDescription:
    """Joint table + flange (in the last joint frame) + tool (in the flange frame)."""

    joints: tuple[JointSpec, ...]
    flange: Placement = Placement()
    tool: Placement = Placement()
    name: str = "robot"

    def with_tool(self, tool: Placement) -> "RobotDescription":
        """Same robot with another tool / measurement-point offset."""
        return replace(self, tool=tool)

    @property
    def lower_deg(self) -> NDArray[np.float64]:
        return np.array([j.lower_deg for j in self.joints])

    @property
    def upper_deg(self) -> NDArray[np.float64]:
        return np.array([j.upper_deg for j in self.joints])

    @property
    def zero_offset_deg(self) -> NDArray[np.float64]:
        return np.array([j.zero_offset_deg for j in self.joints])


# --------------------------------------------------------------------------------------
# KR210 R2700 extra
# --------------------------------------------------------------------------------------

#: HOME of KUKA robots, deg.
KR210_HOME_DEG = (0.0, -90.0, 90.0, 0.0, 0.0, 0.0)


def kr210_r2700_extra_description(tool: Placement | None = None) -> RobotDescription:
    """Joint table of the KR210 R2700 extra (ROS-Industrial kuka_experimental, kr210r2700extra macro).

    flange = tool0 (link 6 rpy 0, 90, 0)."""
    rows = [
        ("A1", (0.0, 0.0, 675.0), (0.0, 0.0, -1.0), -185.0, 185.0, 123.0),
        ("A2", (350.0, 0.0, 0.0), (0.0, 1.0, 0.0), -140.0, -5.0, 115.0),
        ("A3", (1150.0, 0.0, 0.0), (0.0, 1.0, 0.0), -120.0, 155.0, 112.0),
        ("A4", (0.0, 0.0, -41.0), (-1.0, 0.0, 0.0), -350.0, 350.0, 179.0),
        ("A5", (1200.0, 0.0, 0.0), (0.0, 1.0, 0.0), -125.0, 125.0, 172.0),
        ("A6", (215.0, 0.0, 0.0), (-1.0, 0.0, 0.0), -350.0, 350.0, 219.0),
    ]
    joints = tuple(JointSpec(name, xyz, axis, lo, hi, max_speed_deg_s=speed) for name, xyz, axis, lo, hi, speed in rows)
    return RobotDescription(
        joints=joints,
        flange=Placement((0.0, 0.0, 0.0), (0.0, 90.0, 0.0)),
        tool=tool or Placement(),
        name="KR210 R2700 extra",
    )


def joint_limits_deg(description: RobotDescription) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """(lower, upper) joint limits of a robot description, deg, one float per joint."""
    return tuple(j.lower_deg for j in description.joints), tuple(j.upper_deg for j in description.joints)


def kr210_joint_limits_deg() -> tuple[tuple[float, ...], tuple[float, ...]]:
    """(lower, upper) joint limits of the KR210 R2700 extra, deg (its description's joint table)."""
    return joint_limits_deg(kr210_r2700_extra_description())


def max_speeds_deg_s(description: RobotDescription) -> tuple[float, ...]:
    """Axis speed limits of a robot description, deg/s, one float per joint."""
    return tuple(j.max_speed_deg_s for j in description.joints)


#: The built-in robots by the name a cell file gives them ([robot] model): name -> builder(tool).
ROBOT_MODELS: dict[str, Callable[[Placement | None], RobotDescription]] = {
    "kr210_r2700_extra": kr210_r2700_extra_description,
}


def x_normal_tool(xyz_mm: Sequence[float] = (0.0, 0.0, 0.0)) -> Placement:
    """Tool frame at xyz_mm (tool0 axes) whose x axis is the flange normal (tool0 z).

    This is the frame in which the experiment's KUKA A, B, C are given (kr210_budget.toml
    [protocol]: "SMR frame, x = flange normal"); e.g. x_normal_tool((100, 50, 300)).
    """
    return Placement(_tuple3(xyz_mm), (0.0, -90.0, 0.0))


# --------------------------------------------------------------------------------------
# DH builders
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DhRow:
    """One DH row. theta = sign * q + theta_offset_deg.

    convention "dh" (standard, Hayati beta):  Rz(theta) Tz(d) Tx(a) Rx(alpha) Ry(beta)
    convention "mdh" (Craig modified; a, alpha, beta belong to the previous link):
                                              Rx(alpha) Ry(beta) Tx(a) Rz(theta) Tz(d)
    beta is Hayati's rotation for (nearly) parallel consecutive axes; set d = 0 with it.
    """

    d_mm: float
    a_mm: float
    alpha_deg: float
    theta_offset_deg: float = 0.0
    beta_deg: float = 0.0
    sign: float = 1.0
    lower_deg: float = -180.0
    upper_deg: float = 180.0
    name: str = ""


def dh_row_matrix(row: DhRow, q_deg: float, convention: Literal["dh", "mdh"] = "dh") -> NDArray[np.float64]:
    """4x4 transform (mm) of one DH row at joint angle q_deg (a direct formula)."""
    theta = row.sign * q_deg + row.theta_offset_deg
    if convention == "dh":
        return (
            _hom(rot_z(theta))
            @ _trans(0, 0, row.d_mm)
            @ _trans(row.a_mm, 0, 0)
            @ _hom(rot_x(row.alpha_deg))
            @ _hom(rot_y(row.beta_deg))
        )
    if convention == "mdh":
        return (
            _hom(rot_x(row.alpha_deg))
            @ _hom(rot_y(row.beta_deg))
            @ _trans(row.a_mm, 0, 0)
            @ _hom(rot_z(theta))
            @ _trans(0, 0, row.d_mm)
        )
    raise ValueError(f"convention must be 'dh' or 'mdh', got {convention!r}")


def description_from_dh(
    rows: Sequence[DhRow],
    convention: Literal["dh", "mdh"] = "dh",
    base: Placement = Placement(),
    flange: Placement = Placement(),
    tool: Placement = Placement(),
    name: str = "dh robot",
) -> RobotDescription:
    """Joint table from DH rows; flange is an extra offset after the last row's fixed part."""
    if convention not in ("dh", "mdh"):
        raise ValueError(f"convention must be 'dh' or 'mdh', got {convention!r}")
    if not rows:
        raise ValueError("rows must contain at least one DH row")
    joints = []
    pending = base.matrix()  # fixed transform between the previous joint frame and this one
    for i, row in enumerate(rows):
        if row.sign not in (1.0, -1.0):
            raise ValueError(f"rows[{i}].sign must be +1 or -1, got {row.sign}")
        if convention == "dh":
            before = _hom(rot_z(row.theta_offset_deg))
            after = (
                _trans(0, 0, row.d_mm) @ _trans(row.a_mm, 0, 0) @ _hom(rot_x(row.alpha_deg)) @ _hom(rot_y(row.beta_deg))
            )
        else:
            before = (
                _hom(rot_x(row.alpha_deg))
                @ _hom(rot_y(row.beta_deg))
                @ _trans(row.a_mm, 0, 0)
                @ _hom(rot_z(row.theta_offset_deg))
            )
            after = _trans(0, 0, row.d_mm)
        origin = Placement.from_matrix(pending @ before)
        joints.append(
            JointSpec(
                row.name or f"J{joint_number(i, len(rows))}",
                origin.xyz_mm,
                (0.0, 0.0, row.sign),
                row.lower_deg,
                row.upper_deg,
                origin_rpy_deg=origin.rpy_deg,
            )
        )
        pending = after
    return RobotDescription(tuple(joints), Placement.from_matrix(pending @ flange.matrix()), tool, name)


# --------------------------------------------------------------------------------------
# URDF
# --------------------------------------------------------------------------------------


def description_from_urdf(
    urdf_xml: str, tip_link: str = "tool0", tool: Placement = Placement(), name: str | None = None
) -> RobotDescription:
    """Joint table of the chain from the URDF's root link to tip_link.

    Revolute/continuous joints become JointSpecs; fixed joints are folded into the next
    joint origin (or into the flange after the last joint). Prismatic joints are refused.
    """
    root = ET.fromstring(urdf_xml)
    by_child: dict[str, ET.Element] = {}
    for joint in root.findall("joint"):
        child = joint.find("child")
        if child is None:
            raise ValueError(f"URDF joint {joint.get('name')!r} has no <child>")
        by_child[child.get("link", "")] = joint
    chain: list[ET.Element] = []
    link = tip_link
    while link in by_child:
        joint = by_child[link]
        chain.append(joint)
        parent = joint.find("parent")
        link = parent.get("link", "") if parent is not None else ""
        if len(chain) > 1000:
            raise ValueError("URDF joint graph has a cycle")
    if not chain:
        known = sorted(by_child)
        raise ValueError(f"tip_link {tip_link!r} is not the child of any URDF joint (children: {known})")
    chain.reverse()
    joints: list[JointSpec] = []
    pending = np.eye(4)
    for joint in chain:
        jname = joint.get("name", "")
        jtype = joint.get("type", "")
        origin = _urdf_origin(joint)
        if jtype == "fixed":
            pending = pending @ origin
            continue
        if jtype not in ("revolute", "continuous"):
            raise ValueError(f"URDF joint {jname!r}: type {jtype!r} not supported (revolute, continuous, fixed)")
        axis_el = joint.find("axis")
        axis = _floats(axis_el.get("xyz", "1 0 0") if axis_el is not None else "1 0 0", f"{jname} axis")
        limit = joint.find("limit")
        if jtype == "revolute" and limit is not None:
            lower = math.degrees(float(limit.get("lower", "0")))
            upper = math.degrees(float(limit.get("upper", "0")))
        else:
            lower, upper = -math.inf, math.inf
        velocity = limit.get("velocity") if limit is not None else None
        speed = math.degrees(float(velocity)) if velocity else math.inf
        placement = Placement.from_matrix(pending @ origin)
        joints.append(
            JointSpec(jname, placement.xyz_mm, _tuple3(axis), lower, upper, placement.rpy_deg, max_speed_deg_s=speed)
        )
        pending = np.eye(4)
    if not joints:
        raise ValueError(f"URDF chain to {tip_link!r} has no revolute joint")
    urdf_name: str = root.get("name", "urdf robot")
    return RobotDescription(tuple(joints), Placement.from_matrix(pending), tool, name or urdf_name)


def load_urdf_description(path: str | Path, tip_link: str = "tool0", tool: Placement = Placement()) -> RobotDescription:
    """Read a URDF file and return its chain to tip_link (see description_from_urdf)."""
    return description_from_urdf(Path(path).read_text(encoding="utf-8"), tip_link=tip_link, tool=tool)


def description_to_urdf(description: RobotDescription, tip_link: str = "tool0") -> str:
    """URDF text of a description (kinematics only; zero offsets and the tool are not kept)."""
    lines = [f'<robot name="{description.name}">', '  <link name="base_link"/>']
    parent = "base_link"
    for index, joint in enumerate(description.joints):
        child = f"link_{joint_number(index, len(description.joints))}"
        lines.append(f'  <link name="{child}"/>')
        lines.append(f'  <joint name="{joint.name}" type="revolute">')
        lines.append(f'    <origin xyz="{_m(joint.origin_xyz_mm)}" rpy="{_rad(joint.origin_rpy_deg)}"/>')
        lines.append(f'    <parent link="{parent}"/>\n    <child link="{child}"/>')
        lines.append('    <axis xyz="{} {} {}"/>'.format(*(repr(float(v)) for v in joint.axis)))
        speed = joint.max_speed_deg_s if math.isfinite(joint.max_speed_deg_s) else 1000.0
        lines.append(
            f'    <limit lower="{math.radians(joint.lower_deg)!r}" upper="{math.radians(joint.upper_deg)!r}" '
            f'effort="0" velocity="{math.radians(speed)!r}"/>'
        )
        lines.append("  </joint>")
        parent = child
    lines.append(f'  <link name="{tip_link}"/>')
    lines.append(f'  <joint name="{parent}-{tip_link}" type="fixed">')
    lines.append(f'    <origin xyz="{_m(description.flange.xyz_mm)}" rpy="{_rad(description.flange.rpy_deg)}"/>')
    lines.append(f'    <parent link="{parent}"/>\n    <child link="{tip_link}"/>\n  </joint>')
    lines.append("</robot>")
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------------------
# Perturbed ("true") robot
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class GeometryErrors:
    """Errors of a real robot against its nominal description (joint order as the table).

    origin_translation_mm[i]: added to joint i's origin, in its parent frame (x, y, z).
    origin_rotation_deg[i]: small rotation (rpy) applied to joint i's frame in the parent
        frame (axis misalignment; it also tilts everything downstream).
    zero_offset_deg[i]: added to joint i's zero offset.
    tool_translation_mm / tool_rotation_deg: tool (measurement point) error in the flange
        frame, applied after the nominal tool.
    """

    origin_translation_mm: NDArray[np.float64]
    origin_rotation_deg: NDArray[np.float64]
    zero_offset_deg: NDArray[np.float64]
    tool_translation_mm: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))
    tool_rotation_deg: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))

    @staticmethod
    def zeros(n_joints: int = 6) -> "GeometryErrors":
        """No error."""
        return GeometryErrors(np.zeros((n_joints, 3)), np.zeros((n_joints, 3)), np.zeros(n_joints))


def draw_geometry_errors(
    rng: np.random.Generator,
    trans_sigma_mm: ArrayLike,
    rot_sigma_deg: ArrayLike,
    zero_sigma_deg: ArrayLike,
    tool_sigma_mm: float = 0.0,
) -> GeometryErrors:
    """Zero-mean normal draw of GeometryErrors (per-joint sigmas, each axis independent)."""
    trans = np.asarray(trans_sigma_mm, dtype=float).reshape(-1)
    rot = np.asarray(rot_sigma_deg, dtype=float).reshape(-1)
    zero = np.asarray(zero_sigma_deg, dtype=float).reshape(-1)
    n = trans.size
    if rot.size != n or zero.size != n:
        raise ValueError(f"sigma lengths differ: trans {trans.size}, rot {rot.size}, zero {zero.size}")
    return GeometryErrors(
        origin_translation_mm=rng.normal(size=(n, 3)) * trans[:, None],
        origin_rotation_deg=rng.normal(size=(n, 3)) * rot[:, None],
        zero_offset_deg=rng.normal(size=n) * zero,
        tool_translation_mm=rng.normal(size=3) * tool_sigma_mm,
        tool_rotation_deg=np.zeros(3),
    )


def perturbed_description(nominal: RobotDescription, errors: GeometryErrors) -> RobotDescription:
    """The "true" robot: nominal description with GeometryErrors applied (pure function)."""
    n = len(nominal.joints)
    trans = np.asarray(errors.origin_translation_mm, dtype=float)
    rot = np.asarray(errors.origin_rotation_deg, dtype=float)
    zero = np.asarray(errors.zero_offset_deg, dtype=float).reshape(-1)
    for label, arr, shape in (
        ("origin_translation_mm", trans, (n, 3)),
        ("origin_rotation_deg", rot, (n, 3)),
        ("zero_offset_deg", zero, (n,)),
    ):
        if arr.shape != shape:
            raise ValueError(f"GeometryErrors.{label} must have shape {shape}, got {arr.shape}")
    joints = []
    for i, joint in enumerate(nominal.joints):
        rotation = rpy_to_matrix(rot[i]) @ rpy_to_matrix(joint.origin_rpy_deg)
        joints.append(
            replace(
                joint,
                origin_xyz_mm=_tuple3(np.asarray(joint.origin_xyz_mm) + trans[i]),
                origin_rpy_deg=_tuple3(matrix_to_rpy(rotation)),
                zero_offset_deg=joint.zero_offset_deg + float(zero[i]),
            )
        )
    tool_error = Placement(_tuple3(errors.tool_translation_mm), _tuple3(errors.tool_rotation_deg))
    tool = Placement.from_matrix(nominal.tool.matrix() @ tool_error.matrix())
    return replace(nominal, joints=tuple(joints), tool=tool, name=nominal.name + " (perturbed)")


# --------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------


def _hom(rotation: NDArray[np.float64]) -> NDArray[np.float64]:
    t = np.eye(4)
    t[:3, :3] = rotation
    return t


def _trans(x: float, y: float, z: float) -> NDArray[np.float64]:
    t = np.eye(4)
    t[:3, 3] = (x, y, z)
    return t


def _tuple3(values: ArrayLike) -> tuple[float, float, float]:
    arr = np.asarray(values, dtype=float).reshape(-1)
    if arr.shape != (3,):
        raise ValueError(f"expected 3 values, got {values!r}")
    return float(arr[0]), float(arr[1]), float(arr[2])


def _floats(text: str, what: str) -> NDArray[np.float64]:
    try:
        values = np.array([float(v) for v in text.split()])
    except ValueError as exc:
        raise ValueError(f"URDF {what}: {text!r} is not a list of numbers") from exc
    if values.shape != (3,):
        raise ValueError(f"URDF {what}: expected 3 numbers, got {text!r}")
    return values


def _urdf_origin(joint: ET.Element) -> NDArray[np.float64]:
    origin = joint.find("origin")
    name = joint.get("name", "")
    xyz = _floats(origin.get("xyz", "0 0 0"), f"{name} origin xyz") if origin is not None else np.zeros(3)
    rpy = _floats(origin.get("rpy", "0 0 0"), f"{name} origin rpy") if origin is not None else np.zeros(3)
    t = np.eye(4)
    t[:3, :3] = rpy_to_matrix(np.degrees(rpy))
    t[:3, 3] = xyz * _MM_PER_M
    return t


def _m(xyz_mm: Sequence[float]) -> str:
    return " ".join(repr(float(v) / _MM_PER_M) for v in xyz_mm)


def _rad(rpy_deg: Sequence[float]) -> str:
    return " ".join(repr(math.radians(float(v))) for v in rpy_deg)


__all__ = [
    "DhRow",
    "GeometryErrors",
    "JointSpec",
    "KR210_HOME_DEG",
    "Placement",
    "ROBOT_MODELS",
    "RobotDescription",
    "description_from_dh",
    "description_from_urdf",
    "description_to_urdf",
    "dh_row_matrix",
    "draw_geometry_errors",
    "joint_limits_deg",
    "kr210_joint_limits_deg",
    "kr210_r2700_extra_description",
    "load_urdf_description",
    "max_speeds_deg_s",
    "perturbed_description",
    "x_normal_tool",
]
