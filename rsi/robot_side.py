"""The robot's side of RSI: building `<Rob>` datagrams and checking `<Sen>` replies as a picky controller would.

For the emulated KUKA controller (sim_devices/), the test benches and the fuzz corpus; the
gateway never runs this code (an import-linter contract keeps gateway/ from importing it).
:class:`RobBuilder` writes the SEND list of a :class:`rsi.rob_layout.RobLayout` from a ``%`` template
prepared once; :func:`parse_sen` validates a reply strictly (SENTYPE, the correction
element with exactly its attributes, the echoed IPOC, typed text channels) and raises
:class:`rsi.errors.RsiRejected` for any fault.
"""

from __future__ import annotations

from math import isfinite
from typing import Iterable, Mapping, NamedTuple, Sequence

from rsi import xml_scan
from rsi.elements import (
    AXIS_ATTRIBUTES,
    ROB_NUMERIC_ELEMENTS,
    UINT64_MAX,
    RsiDataType,
    TextElementSpec,
    UserElement,
    default_correction_attributes,
)
from rsi.errors import RejectReason, RsiRejected
from rsi.rob_layout import RobLayout
from rsi.xml_scan import (
    DEFAULT_MAX_DATAGRAM_BYTES,
    DEFAULT_MAX_ELEMENTS,
    FORMAT_BY_TYPE,
    attribute_pairs,
    check_name,
    check_number,
    checked_channel_value,
    checked_text,
    diagnose,
    duplicate_element,
    numeric_attributes,
    parse_ipoc,
    refuse_text,
    too_many_elements,
)

__all__ = ["RobBuilder", "SensorReply", "build_rob", "parse_sen"]

# Bound by assignment, not imported by name: see "Using the patterns" in rsi.xml_scan.
_CHILD = xml_scan.CHILD
_LONG_RE = xml_scan.LONG_RE
_ROOT_CLOSE = xml_scan.ROOT_CLOSE
_ROOT_OPEN = xml_scan.ROOT_OPEN
_TRAILING_WS = xml_scan.TRAILING_WS


# <Sen> parsing


class SensorReply(NamedTuple):
    """One parsed `<Sen>` reply as the robot side sees it."""

    sentype: str
    correction: tuple[float, ...]
    ipoc: int
    ipoc_text: str
    text_values: Mapping[str, bool | int | float | str]
    user_elements: Mapping[str, UserElement]


def _typed_text(tag: str, data_type: RsiDataType, body: str | None) -> bool | int | float | str:
    text = body or ""
    if data_type is RsiDataType.STRING:
        return text
    if data_type is RsiDataType.BOOL:
        if text == "1":
            return True
        if text == "0":
            return False
        raise RsiRejected(RejectReason.BAD_NUMBER, f"<{tag}> {text!r} is not a BOOL (0 or 1)")
    if data_type is RsiDataType.LONG:
        if _LONG_RE.fullmatch(text) is None:
            raise RsiRejected(RejectReason.BAD_NUMBER, f"<{tag}> {text!r} is not a LONG")
        return int(text)
    return check_number(tag, "text", text)


def parse_sen(
    datagram: bytes | bytearray,
    expected_sentype: str,
    correction_tag: str = "AKorr",
    correction_attributes: tuple[str, ...] | None = None,
    *,
    text_elements: Mapping[str, RsiDataType] | Iterable[TextElementSpec] = (),
    expected_ipoc_text: str | None = None,
    max_bytes: int = DEFAULT_MAX_DATAGRAM_BYTES,
    reject_unknown_elements: bool = True,
    max_elements: int = DEFAULT_MAX_ELEMENTS,
) -> SensorReply:
    """Validate one `<Sen>` reply strictly, as a picky controller would.

    Requires root `<Sen Type=expected_sentype>`, the correction element with exactly its
    attributes as strict finite numbers, and a plain IPOC (equal to `expected_ipoc_text` when
    given). `text_elements` (tag -> TYPE) are optional text channels, typed on the way out.
    Raises RsiRejected for any fault.
    """
    attributes_expected = (
        tuple(correction_attributes)
        if correction_attributes is not None
        else default_correction_attributes(correction_tag)
    )
    if isinstance(text_elements, Mapping):
        text_types = dict(text_elements)
    else:
        text_types = {spec.tag: spec.data_type for spec in text_elements}
    text = checked_text(datagram, max_bytes)
    root_match = _ROOT_OPEN.match(text)
    if root_match is None:
        diagnose(text, 0)
    root, root_attrs, self_closing = root_match.groups()
    if root != "Sen":
        raise RsiRejected(RejectReason.WRONG_ROOT, f"root element is <{root}>, expected <Sen>")
    root_attributes = attribute_pairs(root, root_attrs)
    sentype = root_attributes.get("Type")
    if sentype is None:
        raise RsiRejected(RejectReason.MISSING_ATTRIBUTE, "<Sen> lacks attribute Type")
    if len(root_attributes) != 1:
        extra = [name for name in root_attributes if name != "Type"]
        raise RsiRejected(RejectReason.UNEXPECTED_ATTRIBUTE, f"<Sen> has unexpected attribute(s) {extra}")
    if sentype != expected_sentype:
        raise RsiRejected(RejectReason.WRONG_SENTYPE, f"<Sen Type={sentype!r}>, expected {expected_sentype!r}")
    pos = root_match.end()
    correction: tuple[float, ...] | None = None
    ipoc = -1
    ipoc_text: str | None = None
    values: dict[str, bool | int | float | str] = {}
    user: dict[str, UserElement] = {}
    if not self_closing:
        count = 0
        while True:
            child = _CHILD.match(text, pos)
            if child is None:
                break
            count += 1
            if count > max_elements:
                raise too_many_elements(root, max_elements)
            name, attrs, body, close = child.groups()
            pos = child.end()
            if close is not None and close != name:
                raise RsiRejected(RejectReason.MALFORMED, f"<{name}> closed by </{close}> at offset {pos}")
            if name in values or name in user:
                raise duplicate_element(name)
            if name == correction_tag:
                if correction is not None:
                    raise duplicate_element(name)
                refuse_text(name, body)
                correction = numeric_attributes(name, attrs, attributes_expected)
            elif name == "IPOC":
                if ipoc_text is not None:
                    raise duplicate_element(name)
                ipoc, ipoc_text = parse_ipoc(name, attrs, body)
            elif name in text_types:
                if attrs:
                    raise RsiRejected(RejectReason.UNEXPECTED_ATTRIBUTE, f"<{name}> takes no attributes")
                values[name] = _typed_text(name, text_types[name], body)
            elif reject_unknown_elements:
                raise RsiRejected(RejectReason.UNKNOWN_ELEMENT, f"unknown element <{name}> in <Sen>")
            else:
                user[name] = UserElement(attribute_pairs(name, attrs), body)
        close_match = _ROOT_CLOSE.fullmatch(text, pos)
        if close_match is None:
            diagnose(text, pos)
        if close_match.group(1) != root:
            raise RsiRejected(RejectReason.MALFORMED, f"<{root}> closed by </{close_match.group(1)}>")
    elif _TRAILING_WS.fullmatch(text, pos) is None:
        diagnose(text, pos)
    if correction is None:
        raise RsiRejected(RejectReason.MISSING_ELEMENT, f"<Sen> lacks the correction element <{correction_tag}>")
    if ipoc_text is None:
        raise RsiRejected(RejectReason.MISSING_IPOC, "<Sen> carries no <IPOC>")
    if expected_ipoc_text is not None and ipoc_text != expected_ipoc_text:
        raise RsiRejected(RejectReason.IPOC_MISMATCH, f"IPOC {ipoc_text} echoed, expected {expected_ipoc_text}")
    return SensorReply(sentype, correction, ipoc, ipoc_text, values, user)


# <Rob> building


class RobBuilder:
    """Builds `<Rob>` datagrams from a format string prepared once per layout."""

    def __init__(self, layout: RobLayout) -> None:
        if layout.type_attribute not in ("Type", "TYPE"):
            raise ValueError(f"type_attribute must be 'Type' or 'TYPE', got {layout.type_attribute!r}")
        if layout.attribute_order not in ("natural", "alphabetical"):
            raise ValueError(f"attribute_order must be 'natural' or 'alphabetical', got {layout.attribute_order!r}")
        if layout.decimals is not None and not 0 <= layout.decimals <= 12:
            raise ValueError(f"decimals must be None or 0..12, got {layout.decimals!r}")
        check_name("Type value", layout.type_name)
        number = "%r" if layout.decimals is None else f"%.{layout.decimals}f"
        user_by_name = {spec.element: spec for spec in layout.user_elements}
        if len(user_by_name) != len(layout.user_elements):
            raise ValueError("user element names must be unique")
        if len(set(layout.elements)) != len(layout.elements):
            raise ValueError(f"element list {layout.elements!r} repeats a name")
        parts = [f'<Rob {layout.type_attribute}="{layout.type_name}">']
        # Each slot: (kind, element, attribute index permutation) so build() can order args.
        self._slots: list[tuple[str, str, tuple[int, ...]]] = []
        for element in layout.elements:
            if element in ROB_NUMERIC_ELEMENTS:
                names = ROB_NUMERIC_ELEMENTS[element]
                order = self._order(names, layout.attribute_order)
                attrs = "".join(f' {names[i]}="{number}"' for i in order)
                parts.append(f"<{element}{attrs}/>")
                self._slots.append(("numeric", element, order))
            elif element == "Delay":
                parts.append('<Delay D="%d"/>')
                self._slots.append(("delay", element, ()))
            elif element in user_by_name and element == layout.applied_correction_element:
                spec = user_by_name[element]
                names = tuple(a.tag for a in spec.attributes)
                if (
                    not names
                    or any(name not in AXIS_ATTRIBUTES for name in names)
                    or (len(set(names)) != len(names) or spec.text_type is not None)
                ):
                    raise ValueError(
                        f"applied-correction element {element!r} needs attributes among A1..A6, "
                        f"each once, and no text; got {names}"
                    )
                order = self._order(names, layout.attribute_order)
                attrs = "".join(f' {names[i]}="{number}"' for i in order)
                parts.append(f"<{check_name('user element', element)}{attrs}/>")
                # The slot's permutation gives, in written order, the joint index (0-based).
                self._slots.append(("applied", element, tuple(AXIS_ATTRIBUTES.index(names[i]) for i in order)))
            elif element in user_by_name:
                spec = user_by_name[element]
                check_name("user element", element)
                names = tuple(a.tag for a in spec.attributes)
                order = self._order(names, layout.attribute_order)
                attrs = "".join(
                    f' {check_name("attribute", names[i])}="{FORMAT_BY_TYPE.get(spec.attributes[i].data_type, number)}"'
                    for i in order
                )
                if spec.text_type is None:
                    parts.append(f"<{element}{attrs}/>")
                else:
                    text_fmt = FORMAT_BY_TYPE.get(spec.text_type, number)
                    parts.append(f"<{element}{attrs}>{text_fmt}</{element}>")
                self._slots.append(("user", element, order))
            else:
                raise ValueError(
                    f"element {element!r} is neither built in "
                    f"({', '.join([*ROB_NUMERIC_ELEMENTS, 'Delay'])}) nor a user element"
                )
        parts.append("<IPOC>%d</IPOC></Rob>")
        self.layout = layout
        self._user_specs = user_by_name
        self._template = "".join(parts)

    @staticmethod
    def _order(names: Sequence[str], attribute_order: str) -> tuple[int, ...]:
        indices = range(len(names))
        if attribute_order == "alphabetical":
            return tuple(sorted(indices, key=lambda i: names[i]))
        return tuple(indices)

    def build(
        self,
        ipoc: int,
        *,
        rist_mm_deg: Sequence[float] | None = None,
        rsol_mm_deg: Sequence[float] | None = None,
        aipos_deg: Sequence[float] | None = None,
        aspos_deg: Sequence[float] | None = None,
        eipos_deg_or_mm: Sequence[float] | None = None,
        delay_count: int = 0,
        user_values: Mapping[str, object] | None = None,
        applied_correction_deg: Sequence[float] | None = None,
    ) -> bytes:
        """One `<Rob>` datagram; every element in the layout needs its values.

        `user_values` maps "Elem.Attr" (or "Elem" for the text) to a value; missing ones are 0.
        `applied_correction_deg` (six values, A1 first) fills the layout's applied-correction
        element, which then must be given.
        """
        if not 0 <= ipoc <= UINT64_MAX:
            raise ValueError(f"IPOC {ipoc} outside 0..2**64-1")
        numeric = {
            "RIst": rist_mm_deg,
            "RSol": rsol_mm_deg,
            "AIPos": aipos_deg,
            "ASPos": aspos_deg,
            "EIPos": eipos_deg_or_mm,
        }
        args: list[object] = []
        for kind, element, order in self._slots:
            if kind == "numeric":
                values = numeric[element]
                if values is None or len(values) != 6:
                    raise ValueError(f"<{element}> needs 6 values, got {values!r}")
                if not all(map(isfinite, values)):
                    raise ValueError(f"<{element}> values must be finite, got {values!r}")
                args.extend(float(values[i]) for i in order)
            elif kind == "delay":
                args.append(int(delay_count))
            elif kind == "applied":
                values = applied_correction_deg
                if values is None or len(values) != 6 or not all(map(isfinite, values)):
                    raise ValueError(
                        f"<{element}> needs applied_correction_deg: six finite values (A1..A6), got {values!r}"
                    )
                args.extend(float(values[joint]) for joint in order)
            else:
                spec = self._user_specs[element]
                given = user_values or {}
                for i in order:
                    attribute = spec.attributes[i]
                    args.append(
                        checked_channel_value(
                            f"{element}.{attribute.tag}",
                            attribute.data_type,
                            given.get(f"{element}.{attribute.tag}", _zero(attribute.data_type)),
                        )
                    )
                if spec.text_type is not None:
                    args.append(
                        checked_channel_value(element, spec.text_type, given.get(element, _zero(spec.text_type)))
                    )
        args.append(ipoc)
        return (self._template % tuple(args)).encode("ascii")


def _zero(data_type: RsiDataType) -> object:
    return "" if data_type is RsiDataType.STRING else 0


def build_rob(layout: RobLayout, ipoc: int, **values: object) -> bytes:
    """Convenience form of RobBuilder(layout).build(ipoc, **values) (builds the template each call)."""
    return RobBuilder(layout).build(ipoc, **values)  # type: ignore[arg-type]
