"""The gateway's reply: building `<Sen>` datagrams from a format string prepared once per layout (no sockets).

:class:`SenLayout` fixes what a reply carries (SENTYPE, the joint correction element and its
axes in the robot's RECEIVE order, stop/settled flags, text channels); :class:`SenBuilder`
turns it into one ``%`` template at start-up so a cycle's reply is a single format call.
The builder never emits a non-finite number, a bad IPOC or a Cartesian/external-axis
correction element filled with joint values (ValueError naming the input instead).
"""

from __future__ import annotations

from functools import lru_cache
from math import isfinite
from typing import NamedTuple, Sequence

from rsi.elements import TextElementSpec, axis_index, correction_joints, default_correction_attributes
from rsi.xml_scan import FORMAT_BY_TYPE, check_name, checked_channel_value, tuple_getter

__all__ = ["SenBuilder", "SenLayout", "build_sen"]


class SenLayout(NamedTuple):
    """What a `<Sen>` reply contains, fixed per configuration.

    `stop_tag` / `settled_tag`, when set, are sent every cycle as 0 or 1. `text_elements`
    are further text-content channels whose values the caller passes per cycle.
    """

    sentype: str
    correction_tag: str = "AKorr"
    correction_attributes: tuple[str, ...] | None = None
    decimals: int = 6
    stop_tag: str | None = None
    settled_tag: str | None = None
    text_elements: tuple[TextElementSpec, ...] = ()


class SenBuilder:
    """Builds `<Sen>` replies from a format string prepared once per layout.

    The correction element carries joint corrections only: its attributes are axis names
    A1..A6 (any order, any subset, each once); `corrected_joints` says which joint each one
    carries. RKorr, EKorr and EK are refused (ValueError), so joint values can never be sent
    as a Cartesian or external-axis correction.
    """

    __slots__ = (
        "layout",
        "correction_attributes",
        "corrected_joints",
        "_by_joint",
        "_template",
        "_count",
        "_has_stop",
        "_has_settled",
        "_text_types",
    )

    def __init__(self, layout: SenLayout) -> None:
        if not isinstance(layout.decimals, int) or not 0 <= layout.decimals <= 12:
            raise ValueError(f"decimals must be an int in 0..12, got {layout.decimals!r}")
        sentype = check_name("SENTYPE", layout.sentype)
        tag = check_name("correction tag", layout.correction_tag)
        attributes = (
            tuple(layout.correction_attributes)
            if layout.correction_attributes is not None
            else default_correction_attributes(tag)
        )
        if not attributes or len(set(attributes)) != len(attributes):
            raise ValueError(f"correction attributes {attributes!r} must be non-empty and unique")
        joints = correction_joints(tag, attributes)
        number = f"%.{layout.decimals}f"
        parts = [f'<Sen Type="{sentype}"><{tag}']
        for name in attributes:
            parts.append(f' {check_name("correction attribute", name)}="{number}"')
        parts.append("/>")
        tags_used = {tag}
        for extra in (layout.stop_tag, layout.settled_tag):
            if extra is not None:
                parts.append(f"<{check_name('text element', extra)}>%d</{extra}>")
                tags_used.add(extra)
        for spec in layout.text_elements:
            name = check_name("text element", spec.tag)
            fmt = FORMAT_BY_TYPE.get(spec.data_type, number)
            parts.append(f"<{name}>{fmt}</{name}>")
            tags_used.add(name)
        if (
            len(tags_used)
            != 1 + (layout.stop_tag is not None) + (layout.settled_tag is not None) + len(layout.text_elements)
            or "IPOC" in tags_used
        ):
            raise ValueError(f"element names in {layout!r} must be unique and not IPOC")
        parts.append("<IPOC>%s</IPOC></Sen>")
        self.layout = layout
        self.correction_attributes = attributes
        #: The 1-based joint each correction attribute carries, in attribute order.
        self.corrected_joints = joints
        self._by_joint = tuple_getter([axis_index(joint) for joint in joints])
        self._template = "".join(parts)
        self._count = len(attributes)
        self._has_stop = layout.stop_tag is not None
        self._has_settled = layout.settled_tag is not None
        self._text_types = tuple(spec.data_type for spec in layout.text_elements)

    def build(
        self,
        correction: Sequence[float],
        ipoc_text: str,
        *,
        stop: bool = False,
        settled: bool = False,
        text_values: Sequence[bool | int | float | str] = (),
    ) -> bytes:
        """One reply datagram. `correction` has one value per correction attribute.

        Raises ValueError (naming the input) for a wrong count, a non-finite correction, an
        IPOC that is not plain digits, or bad text-element values; never emits such bytes.
        """
        if len(correction) != self._count:
            raise ValueError(
                f"correction has {len(correction)} values, layout {self.layout.correction_tag} expects {self._count}"
            )
        if not all(map(isfinite, correction)):
            bad = [f"{n}={v!r}" for n, v in zip(self.correction_attributes, correction) if not isfinite(v)]
            raise ValueError(f"non-finite correction value(s): {', '.join(bad)}")
        if type(ipoc_text) is not str or not (ipoc_text.isdigit() and ipoc_text.isascii()):
            raise ValueError(f"IPOC text {ipoc_text!r} must be plain ASCII digits")
        args: list[object] = list(correction)
        if self._has_stop:
            args.append(1 if stop else 0)
        if self._has_settled:
            args.append(1 if settled else 0)
        if self._text_types:
            args.extend(self._checked_text_values(text_values))
        args.append(ipoc_text)
        return (self._template % tuple(args)).encode("ascii")

    def build_axes(
        self,
        correction_by_axis_deg: Sequence[float],
        ipoc_text: str,
        *,
        stop: bool = False,
        settled: bool = False,
        text_values: Sequence[bool | int | float | str] = (),
    ) -> bytes:
        """One reply from six corrections in axis order (A1 first, rsi.elements.axis_index), whatever order or
        subset of axes the robot's RECEIVE list names: each attribute gets its own joint's
        value. Joints the layout does not carry are not sent. Raises ValueError like build().
        """
        if len(correction_by_axis_deg) != 6:
            raise ValueError(f"correction_by_axis_deg has {len(correction_by_axis_deg)} values, expected 6 (A1..A6)")
        return self.build(
            self._by_joint(correction_by_axis_deg), ipoc_text, stop=stop, settled=settled, text_values=text_values
        )

    def _checked_text_values(self, values: Sequence[bool | int | float | str]) -> list[object]:
        if len(values) != len(self._text_types):
            raise ValueError(f"{len(values)} text values given, layout has {len(self._text_types)} text elements")
        checked: list[object] = []
        for spec, value in zip(self.layout.text_elements, values):
            checked.append(checked_channel_value(spec.tag, spec.data_type, value))
        return checked


@lru_cache(maxsize=32)
def _cached_sen_builder(layout: SenLayout) -> SenBuilder:
    return SenBuilder(layout)


def build_sen(
    sentype: str,
    correction: Sequence[float],
    ipoc_text: str,
    *,
    correction_tag: str = "AKorr",
    correction_attributes: tuple[str, ...] | None = None,
    decimals: int = 6,
    stop_tag: str | None = None,
    stop: bool = False,
    settled_tag: str | None = None,
    settled: bool = False,
) -> bytes:
    """Convenience form of SenBuilder(...).build(...); the builder is cached per layout.

    The loop should hold a SenBuilder itself to skip the cache lookup.
    """
    layout = SenLayout(sentype, correction_tag, correction_attributes, decimals, stop_tag, settled_tag)
    return _cached_sen_builder(layout).build(correction, ipoc_text, stop=stop, settled=settled)
