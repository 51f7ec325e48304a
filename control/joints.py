"""Joint numbering, in one place.

Joints are numbered 1..6 (A1..A6, as KUKA numbers them) wherever they cross a boundary:
cell files, the CLI, trace columns, calibration and model files, public functions. Arrays
index from 0 inside functions; these helpers are the only place that converts, so that no
hand-written `joint - 1` can silently shift a correction to the neighbouring axis.
"""

from __future__ import annotations

from typing import Iterable, Mapping

N_JOINTS = 6
#: The joint numbers, A1 first.
JOINT_NUMBERS: tuple[int, ...] = tuple(range(1, N_JOINTS + 1))


def joint_index(joint: int, n_joints: int = N_JOINTS) -> int:
    """The array index of joint number `joint` (1-based); refuses anything outside 1..n_joints."""
    if isinstance(joint, bool) or int(joint) != joint or not 1 <= joint <= n_joints:
        raise ValueError(f"joint {joint!r} is not a joint number 1..{n_joints} (joints count from 1, A1 first)")
    return int(joint) - 1


def joint_indexes(joints: Iterable[int], n_joints: int = N_JOINTS) -> tuple[int, ...]:
    """Array indexes of several joint numbers, in their order."""
    return tuple(joint_index(joint, n_joints) for joint in joints)


def checked_joint_number(joint: int, n_joints: int = N_JOINTS) -> int:
    """`joint` as an int once it is known to be a joint number 1..n_joints (else ValueError)."""
    return joint_number(joint_index(joint, n_joints), n_joints)


def joint_number(index: int, n_joints: int = N_JOINTS) -> int:
    """The joint number (1-based) of array index `index`."""
    if isinstance(index, bool) or int(index) != index or not 0 <= index < n_joints:
        raise ValueError(f"joint index {index!r} is outside 0..{n_joints - 1}")
    return int(index) + 1


def joint_numbers(indexes: Iterable[int], n_joints: int = N_JOINTS) -> tuple[int, ...]:
    """Joint numbers of several array indexes, in their order."""
    return tuple(joint_number(index, n_joints) for index in indexes)


def axis_name(joint: int) -> str:
    """KUKA's name of joint number `joint`: A1..A6."""
    return f"A{checked_joint_number(joint)}"


class _JointIndexTable(dict[int, int]):
    """{joint number: array index}; a lookup outside it raises joint_index's ValueError."""

    def __missing__(self, joint: int) -> int:
        return joint_index(joint)  # raises: every joint number is in the table


#: joint number -> array index, precomputed for per-cycle code: `JOINT_INDEX[joint]` costs a
#: dict lookup, and a joint that is not a joint number raises the same ValueError as joint_index.
#: (Like any dict it takes True for 1 and 1.0 for 1: check foreign input with joint_index.)
JOINT_INDEX: Mapping[int, int] = _JointIndexTable((joint, joint_index(joint)) for joint in JOINT_NUMBERS)
