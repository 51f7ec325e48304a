"""The shape of the `<Rob>` datagram a controller sends (its SEND list): :class:`RobLayout`, :class:`UserElementSpec`.

A description, not code that runs on a cycle: :meth:`rsi.ethernet_config.EthernetConfig.rob_layout`
reads it from the robot's RSI_EthernetConfig.xml, :class:`rsi.robot_side.RobBuilder` writes
datagrams of that shape. Kept apart from rsi.robot_side so the product can read the robot's
file without importing the robot's side.
"""

from __future__ import annotations

from typing import NamedTuple

from rsi.elements import RsiDataType, TextElementSpec

__all__ = ["RobLayout", "UserElementSpec"]


class UserElementSpec(NamedTuple):
    """A user channel of <Rob>: `Elem` with attributes (TAG "Elem.Attr") or text (TAG "Elem")."""

    element: str
    attributes: tuple[TextElementSpec, ...] = ()  # attribute name + TYPE
    text_type: RsiDataType | None = None


class RobLayout(NamedTuple):
    """The shape of `<Rob>` a controller sends: element order follows the SEND list.

    `elements` names built-in elements (RIst, RSol, AIPos, ASPos, EIPos, Delay) and user
    element names from `user_elements`, in send order; IPOC always goes last.
    `attribute_order` is "natural" (A1..A6, X..C) or "alphabetical" (as one simulator
    does). `decimals=None` writes the shortest round-trip repr of each float.
    """

    elements: tuple[str, ...] = ("RIst", "AIPos", "ASPos", "Delay")
    user_elements: tuple[UserElementSpec, ...] = ()
    type_attribute: str = "Type"
    type_name: str = "KUKA"
    attribute_order: str = "natural"
    decimals: int | None = 6
    # The user element (in `user_elements`, attributes A1..A6) that echoes the applied axis
    # correction; RobBuilder.build fills it from `applied_correction_deg`.
    applied_correction_element: str | None = None
