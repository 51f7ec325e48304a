"""The RSI vocabulary both directions share: element and attribute names, physical bounds, channel types.

What the names in a `<Rob>` or `<Sen>` datagram mean, independent of how they are scanned
or written: the axis, Cartesian and external-axis attribute names (and the joint number of
each axis), the correction elements, the bound of every numeric value, the RSI channel
TYPEs and the correction modes.
"""

from __future__ import annotations

import enum
from typing import Mapping, NamedTuple, Sequence

__all__ = [
    "AXIS_ATTRIBUTES",
    "AXIS_VALUE_LIMIT_DEG_OR_MM",
    "CARTESIAN_ATTRIBUTES",
    "CARTESIAN_VALUE_LIMIT_MM_DEG",
    "CORRECTION_ATTRIBUTES",
    "CorrectionMode",
    "DEFAULT_APPLIED_CORRECTION_ELEMENT",
    "EXTERNAL_ATTRIBUTES",
    "JOINT_CORRECTION_ELEMENTS",
    "ROB_NUMERIC_ELEMENTS",
    "ROB_VALUE_LIMITS",
    "RSI_LONG_MAX",
    "RsiDataType",
    "TextElementSpec",
    "UINT64_MAX",
    "UserElement",
    "axis_index",
    "axis_joint",
    "correction_joints",
    "default_correction_attributes",
]

UINT64_MAX = 2**64 - 1
#: An RSI LONG is a signed 32-bit integer: the largest <Delay D> a controller can send (and
#: the largest value the gateway's status block stores for it).
RSI_LONG_MAX = 2**31 - 1
#: Largest |value| accepted for an axis position (AIPos, ASPos, EIPos, the applied axis
#: correction), deg or mm. A KR210's axes stay within +-360 deg and linear external axes
#: (tracks, in mm) far below 100 m; anything beyond is a corrupt or hostile datagram.
AXIS_VALUE_LIMIT_DEG_OR_MM = 1e5
#: Largest |value| accepted in RIst/RSol (X Y Z in mm, A B C in deg): a KR210 reaches 2.7 m,
#: a robot on a track a few tens of metres; 1 km is beyond any cell.
CARTESIAN_VALUE_LIMIT_MM_DEG = 1e6

AXIS_ATTRIBUTES: tuple[str, ...] = ("A1", "A2", "A3", "A4", "A5", "A6")
# Joint numbers count from 1 (A1 = 1) at every boundary; positions in AXIS_ATTRIBUTES and in
# six-value A1..A6 sequences count from 0. These two tables are rsi's only conversion (rsi
# imports nothing of control/, whose control.joints does the same for the rest of the product).
_JOINT_OF_AXIS: Mapping[str, int] = {axis: joint for joint, axis in enumerate(AXIS_ATTRIBUTES, start=1)}
_INDEX_OF_JOINT: Mapping[int, int] = {joint: AXIS_ATTRIBUTES.index(axis) for axis, joint in _JOINT_OF_AXIS.items()}
#: The `<Rob>` element the shipped RSI context uses to echo the axis correction the robot
#: applies (the AXISCORR object's output wired to SEND channels CorrAct.A1..A6, deg).
DEFAULT_APPLIED_CORRECTION_ELEMENT = "CorrAct"
CARTESIAN_ATTRIBUTES: tuple[str, ...] = ("X", "Y", "Z", "A", "B", "C")
EXTERNAL_ATTRIBUTES: tuple[str, ...] = ("E1", "E2", "E3", "E4", "E5", "E6")

#: Correction elements the robot understands and their attribute names.
CORRECTION_ATTRIBUTES: Mapping[str, tuple[str, ...]] = {
    "AKorr": AXIS_ATTRIBUTES,
    "AK": AXIS_ATTRIBUTES,
    "RKorr": CARTESIAN_ATTRIBUTES,
    "EKorr": EXTERNAL_ATTRIBUTES,
    "EK": EXTERNAL_ATTRIBUTES,
}

#: Elements of <Rob> with a fixed numeric attribute set.
ROB_NUMERIC_ELEMENTS: Mapping[str, tuple[str, ...]] = {
    "RIst": CARTESIAN_ATTRIBUTES,
    "RSol": CARTESIAN_ATTRIBUTES,
    "AIPos": AXIS_ATTRIBUTES,
    "ASPos": AXIS_ATTRIBUTES,
    "EIPos": EXTERNAL_ATTRIBUTES,
}

#: The physical bound of each numeric element of <Rob> (see the constants above).
ROB_VALUE_LIMITS: Mapping[str, float] = {
    "RIst": CARTESIAN_VALUE_LIMIT_MM_DEG,
    "RSol": CARTESIAN_VALUE_LIMIT_MM_DEG,
    "AIPos": AXIS_VALUE_LIMIT_DEG_OR_MM,
    "ASPos": AXIS_VALUE_LIMIT_DEG_OR_MM,
    "EIPos": AXIS_VALUE_LIMIT_DEG_OR_MM,
}


def axis_joint(axis: str) -> int:
    """The joint number (1-based) of axis attribute name `axis` ("A1" -> 1 ... "A6" -> 6)."""
    try:
        return _JOINT_OF_AXIS[axis]
    except KeyError:
        raise ValueError(f"axis {axis!r} is not one of {' '.join(AXIS_ATTRIBUTES)}") from None


def axis_index(joint: int) -> int:
    """The position of joint number `joint` (1-based) in AXIS_ATTRIBUTES and in a six-value A1..A6 sequence."""
    if isinstance(joint, bool) or not isinstance(joint, int) or joint not in _INDEX_OF_JOINT:
        raise ValueError(f"joint {joint!r} is not a joint number 1..{len(AXIS_ATTRIBUTES)} (A1 = 1)")
    return _INDEX_OF_JOINT[joint]


class CorrectionMode(enum.Enum):
    """How the robot applies corrections (the RSI_ON argument)."""

    ABSOLUTE = "absolute"  # each correction is the total offset from the pose at RSI start
    RELATIVE = "relative"  # each correction is this cycle's increment


class RsiDataType(enum.Enum):
    """TYPE of an RSI Ethernet channel."""

    BOOL = "BOOL"
    STRING = "STRING"
    LONG = "LONG"
    DOUBLE = "DOUBLE"


class UserElement(NamedTuple):
    """An element of a datagram the codec has no fixed meaning for: raw attribute text and text."""

    attributes: Mapping[str, str]
    text: str | None


class TextElementSpec(NamedTuple):
    """A text-content element (`<Tag>value</Tag>`) and the RSI TYPE of its value."""

    tag: str
    data_type: RsiDataType


def default_correction_attributes(tag: str) -> tuple[str, ...]:
    """The attribute names of correction element `tag` (AKorr -> A1..A6, RKorr -> X..C, ...)."""
    try:
        return CORRECTION_ATTRIBUTES[tag]
    except KeyError:
        raise ValueError(
            f"correction tag {tag!r} has no default attribute names; known: "
            f"{', '.join(CORRECTION_ATTRIBUTES)} (or pass correction_attributes)"
        ) from None


#: The correction elements that carry joint (axis) corrections, attributes A1..A6 in deg.
JOINT_CORRECTION_ELEMENTS: tuple[str, ...] = ("AKorr", "AK")
# Correction elements the robot applies in another space: never fill them with joint values.
_NON_JOINT_CORRECTION_ELEMENTS: Mapping[str, str] = {
    "RKorr": "a Cartesian correction (X Y Z A B C)",
    "EKorr": "an external-axis correction (E1..E6)",
    "EK": "an external-axis correction (E1..E6)",
}


def correction_joints(tag: str, attributes: Sequence[str], where: str = "the <Sen> layout") -> tuple[int, ...]:
    """The 1-based joint of each correction attribute ("A1" -> 1 ... "A6" -> 6), in order.

    Raises ValueError naming `where` (the file or list the names come from) for an element
    that is not a joint correction (RKorr, EKorr, EK), an attribute that is not A1..A6, or
    an axis listed twice.
    """
    if tag in _NON_JOINT_CORRECTION_ELEMENTS:
        raise ValueError(
            f"{where}: correction element {tag} is {_NON_JOINT_CORRECTION_ELEMENTS[tag]}; the "
            f"gateway sends joint corrections only: use {' or '.join(JOINT_CORRECTION_ELEMENTS)} "
            "with attributes A1..A6"
        )
    joints: list[int] = []
    for name in attributes:
        if name not in AXIS_ATTRIBUTES:
            raise ValueError(
                f"{where}: correction attribute {tag}.{name} is not a joint axis ({' '.join(AXIS_ATTRIBUTES)})"
            )
        joint = axis_joint(name)
        if joint in joints:
            raise ValueError(f"{where}: correction attribute {tag}.{name} is listed twice")
        joints.append(joint)
    if not joints:
        raise ValueError(f"{where}: correction element {tag} has no attributes")
    return tuple(joints)
