import pytest

from control.joints import (
    JOINT_INDEX,
    JOINT_NUMBERS,
    axis_name,
    checked_joint_number,
    joint_index,
    joint_indexes,
    joint_number,
    joint_numbers,
)


def test_joint_numbers_and_indexes_are_inverse():
    assert JOINT_NUMBERS == (1, 2, 3, 4, 5, 6)
    assert [joint_index(j) for j in JOINT_NUMBERS] == [0, 1, 2, 3, 4, 5]
    assert joint_numbers(joint_indexes((3, 1, 2))) == (3, 1, 2)
    assert joint_number(0) == 1 and axis_name(6) == "A6"


@pytest.mark.parametrize("bad", [0, 7, -1, 1.5, True])
def test_a_zero_based_or_foreign_joint_is_refused_with_the_convention(bad):
    with pytest.raises(ValueError, match="joints count from 1"):
        joint_index(bad)


def test_index_outside_the_arm_is_refused():
    with pytest.raises(ValueError, match="outside 0..2"):
        joint_number(3, n_joints=3)


def test_the_precomputed_table_agrees_and_refuses_like_joint_index():
    assert [JOINT_INDEX[j] for j in JOINT_NUMBERS] == [joint_index(j) for j in JOINT_NUMBERS]
    for bad in (0, 7, -1):
        with pytest.raises(ValueError, match="joints count from 1"):
            JOINT_INDEX[bad]


def test_checked_joint_number_returns_the_number_or_refuses():
    assert checked_joint_number(3) == 3 and type(checked_joint_number(3.0)) is int
    with pytest.raises(ValueError, match="joints count from 1"):
        checked_joint_number(0)
    with pytest.raises(ValueError, match="joint 4 is not a joint number 1..3"):
        checked_joint_number(4, n_joints=3)
