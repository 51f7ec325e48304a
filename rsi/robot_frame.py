"""What a `<Rob>` datagram from the robot means, and the strict generic scanner that reads any of them.

:class:`RobotFrame` (and :class:`EmptyRobFrame`, the nearly empty first datagram of old RSI
versions) is what the robot sent, every number finite and within its physical bound
(AXIS_VALUE_LIMIT_DEG_OR_MM, CARTESIAN_VALUE_LIMIT_MM_DEG, RSI_LONG_MAX for the Delay,
UINT64_MAX for IPOC); a value past its bound is RejectReason.OUT_OF_RANGE. :func:`scan_rob`
accepts any attribute order, quoting and spacing; :mod:`rsi.rob_parser` puts a learned
fast path in front of it that must give the same frame.
"""

from __future__ import annotations

from math import nan as _NAN
from types import MappingProxyType
from typing import Literal, Mapping, NamedTuple, Sequence, overload

from rsi import xml_scan
from rsi.elements import (
    AXIS_ATTRIBUTES,
    AXIS_VALUE_LIMIT_DEG_OR_MM,
    CARTESIAN_ATTRIBUTES,
    EXTERNAL_ATTRIBUTES,
    ROB_VALUE_LIMITS,
    RSI_LONG_MAX,
    UserElement,
)
from rsi.errors import RejectReason, RsiRejected
from rsi.xml_scan import (
    DEFAULT_MAX_ELEMENTS,
    attribute_pairs,
    check_number,
    diagnose,
    duplicate_element,
    numeric_attributes,
    parse_ipoc,
    refuse_text,
    too_many_elements,
)

__all__ = ["EmptyRobFrame", "NO_USER", "RobotFrame", "scan_rob"]

# Bound by assignment, not imported by name: see "Using the patterns" in rsi.xml_scan.
_CHILD = xml_scan.CHILD
_ROOT_CLOSE = xml_scan.ROOT_CLOSE
_ROOT_OPEN = xml_scan.ROOT_OPEN
_TRAILING_WS = xml_scan.TRAILING_WS
_UNSIGNED_RE = xml_scan.UNSIGNED_RE


class RobotFrame(NamedTuple):
    """One parsed `<Rob>` datagram. Absent elements are None.

    Cartesian tuples are (X, Y, Z, A, B, C) in mm and deg; axis tuples are A1..A6 in deg;
    external axes E1..E6 in deg or mm depending on the axis kind. Every number is finite and
    within its physical bound (AXIS_VALUE_LIMIT_DEG_OR_MM, CARTESIAN_VALUE_LIMIT_MM_DEG,
    RSI_LONG_MAX for the Delay, UINT64_MAX for IPOC).
    """

    type_name: str
    ipoc: int
    ipoc_text: str
    rist_mm_deg: tuple[float, ...] | None
    rsol_mm_deg: tuple[float, ...] | None
    aipos_deg: tuple[float, ...] | None
    aspos_deg: tuple[float, ...] | None
    eipos_deg_or_mm: tuple[float, ...] | None
    delay_count: int | None
    user_elements: Mapping[str, UserElement]
    # The axis correction the robot applies now (its AXISCORR output echoed on SEND channels,
    # A1..A6 in deg, nan for axes the element does not carry); None when the parser has no
    # applied-correction element configured or the datagram lacks it.
    applied_correction_deg: tuple[float, ...] | None = None


class EmptyRobFrame(NamedTuple):
    """The nearly empty first `<Rob>` of RSI <= 2.3: well formed, no IPOC, no robot data.

    Not an error: the endpoint skips it (answering is neither needed nor possible, there is
    no IPOC to echo).
    """

    type_name: str | None
    user_elements: Mapping[str, UserElement]


#: The user elements of a frame that has none: one shared mapping, so read-only.
NO_USER: Mapping[str, UserElement] = MappingProxyType({})


def _bounded(element: str, names: Sequence[str], values: tuple[float, ...], limit: float) -> tuple[float, ...]:
    """`values` if every one is within +-`limit` (no nan here: max/min would skip it)."""
    if values and (max(values) > limit or min(values) < -limit):
        bad = next(f"{n}={v!r}" for n, v in zip(names, values) if abs(v) > limit)
        raise RsiRejected(RejectReason.OUT_OF_RANGE, f"<{element}> {bad} is outside +-{limit:g}")
    return values


def _applied_correction(element: str, attr_text: str) -> tuple[float, ...]:
    """A1..A6 of the applied-correction element (any subset, any order), nan where absent."""
    attributes = attribute_pairs(element, attr_text)
    extra = [name for name in attributes if name not in AXIS_ATTRIBUTES]
    if extra:
        raise RsiRejected(
            RejectReason.UNEXPECTED_ATTRIBUTE,
            f"<{element}> has unexpected attribute(s) {', '.join(extra)}; expected A1..A6",
        )
    if not attributes:
        raise RsiRejected(RejectReason.MISSING_ATTRIBUTE, f"<{element}> carries no axis A1..A6")
    values = tuple(
        check_number(element, name, attributes[name]) if name in attributes else _NAN for name in AXIS_ATTRIBUTES
    )
    present = tuple(attributes)
    _bounded(element, present, tuple(float(attributes[name]) for name in present), AXIS_VALUE_LIMIT_DEG_OR_MM)
    return values


@overload
def _root_type(root: str, attr_text: str, *, required: Literal[True]) -> str: ...
@overload
def _root_type(root: str, attr_text: str, *, required: bool) -> str | None: ...
def _root_type(root: str, attr_text: str, *, required: bool) -> str | None:
    """The value of the root's Type (or TYPE) attribute; nothing else is allowed there."""
    if not attr_text:
        if required:
            raise RsiRejected(RejectReason.MISSING_ATTRIBUTE, f"<{root}> lacks attribute Type")
        return None
    attributes = attribute_pairs(root, attr_text)
    if "Type" in attributes and "TYPE" in attributes:
        raise RsiRejected(RejectReason.DUPLICATE_ATTRIBUTE, f"<{root}> carries both Type and TYPE")
    value = attributes.get("Type", attributes.get("TYPE"))
    if len(attributes) != (value is not None):
        extra = [name for name in attributes if name not in ("Type", "TYPE")]
        raise RsiRejected(
            RejectReason.UNEXPECTED_ATTRIBUTE,
            f"<{root}> has unexpected attribute(s) {', '.join(extra)}",
        )
    if value is None and required:
        raise RsiRejected(RejectReason.MISSING_ATTRIBUTE, f"<{root}> lacks attribute Type")
    return value


def scan_rob(
    text: str,
    reject_unknown_elements: bool,
    max_elements: int = DEFAULT_MAX_ELEMENTS,
    applied_element: str | None = None,
) -> RobotFrame | EmptyRobFrame:
    """The strict general scanner (any attribute order, quoting and spacing) over a checked text.

    `text` has passed :func:`rsi.xml_scan.checked_text`. :class:`rsi.rob_parser.RobParser` is
    the parser to hold; it calls this for every layout it has not learned.
    """
    root_match = _ROOT_OPEN.match(text)
    if root_match is None:
        diagnose(text, 0)
    root, root_attrs, self_closing = root_match.groups()
    if root != "Rob":
        raise RsiRejected(RejectReason.WRONG_ROOT, f"root element is <{root}>, expected <Rob>")
    pos = root_match.end()

    rist = rsol = aipos = aspos = eipos = applied = None
    delay: int | None = None
    ipoc = -1
    ipoc_text: str | None = None
    user: dict[str, UserElement] | None = None
    if not self_closing:
        match_child = _CHILD.match
        count = 0
        while True:
            child = match_child(text, pos)
            if child is None:
                break
            count += 1
            if count > max_elements:
                raise too_many_elements(root, max_elements)
            name, attrs, body, close = child.groups()
            pos = child.end()
            if close is not None and close != name:
                raise RsiRejected(RejectReason.MALFORMED, f"<{name}> closed by </{close}> at offset {pos}")
            if name == "AIPos":
                if aipos is not None:
                    raise duplicate_element(name)
                refuse_text(name, body)
                aipos = _bounded(
                    name, AXIS_ATTRIBUTES, numeric_attributes(name, attrs, AXIS_ATTRIBUTES), ROB_VALUE_LIMITS[name]
                )
            elif name == "ASPos":
                if aspos is not None:
                    raise duplicate_element(name)
                refuse_text(name, body)
                aspos = _bounded(
                    name, AXIS_ATTRIBUTES, numeric_attributes(name, attrs, AXIS_ATTRIBUTES), ROB_VALUE_LIMITS[name]
                )
            elif name == "RIst":
                if rist is not None:
                    raise duplicate_element(name)
                refuse_text(name, body)
                rist = _bounded(
                    name,
                    CARTESIAN_ATTRIBUTES,
                    numeric_attributes(name, attrs, CARTESIAN_ATTRIBUTES),
                    ROB_VALUE_LIMITS[name],
                )
            elif name == "RSol":
                if rsol is not None:
                    raise duplicate_element(name)
                refuse_text(name, body)
                rsol = _bounded(
                    name,
                    CARTESIAN_ATTRIBUTES,
                    numeric_attributes(name, attrs, CARTESIAN_ATTRIBUTES),
                    ROB_VALUE_LIMITS[name],
                )
            elif name == "EIPos":
                if eipos is not None:
                    raise duplicate_element(name)
                refuse_text(name, body)
                eipos = _bounded(
                    name,
                    EXTERNAL_ATTRIBUTES,
                    numeric_attributes(name, attrs, EXTERNAL_ATTRIBUTES),
                    ROB_VALUE_LIMITS[name],
                )
            elif name == "Delay":
                if delay is not None:
                    raise duplicate_element(name)
                refuse_text(name, body)
                delay = _delay_count(attrs)
            elif name == "IPOC":
                if ipoc_text is not None:
                    raise duplicate_element(name)
                ipoc, ipoc_text = parse_ipoc(name, attrs, body)
            elif name == applied_element:
                if applied is not None:
                    raise duplicate_element(name)
                refuse_text(name, body)
                applied = _applied_correction(name, attrs)
            else:
                if reject_unknown_elements:
                    raise RsiRejected(RejectReason.UNKNOWN_ELEMENT, f"unknown element <{name}> in <Rob>")
                if user is None:
                    user = {}
                elif name in user:
                    raise duplicate_element(name)
                user[name] = UserElement(attribute_pairs(name, attrs), body)
        close_match = _ROOT_CLOSE.fullmatch(text, pos)
        if close_match is None:
            diagnose(text, pos)
        if close_match.group(1) != root:
            raise RsiRejected(RejectReason.MALFORMED, f"<{root}> closed by </{close_match.group(1)}>")
    elif _TRAILING_WS.fullmatch(text, pos) is None:
        diagnose(text, pos)

    user_elements: Mapping[str, UserElement] = user if user is not None else NO_USER
    if ipoc_text is None:
        if (
            rist is None
            and rsol is None
            and aipos is None
            and aspos is None
            and (eipos is None and delay is None and applied is None)
        ):
            return EmptyRobFrame(_root_type(root, root_attrs, required=False), user_elements)
        raise RsiRejected(RejectReason.MISSING_IPOC, "<Rob> carries robot data but no <IPOC>")
    return RobotFrame(
        _root_type(root, root_attrs, required=True),
        ipoc,
        ipoc_text,
        rist,
        rsol,
        aipos,
        aspos,
        eipos,
        delay,
        user_elements,
        applied,
    )


def _delay_count(attr_text: str) -> int:
    attributes = attribute_pairs("Delay", attr_text)
    value = attributes.get("D")
    if value is None:
        raise RsiRejected(RejectReason.MISSING_ATTRIBUTE, "<Delay> lacks attribute D")
    if len(attributes) != 1:
        extra = [name for name in attributes if name != "D"]
        raise RsiRejected(RejectReason.UNEXPECTED_ATTRIBUTE, f"<Delay> has unexpected attribute(s) {extra}")
    if _UNSIGNED_RE.fullmatch(value) is None:
        raise RsiRejected(RejectReason.BAD_NUMBER, f"<Delay> D={value!r} is not an unsigned decimal integer")
    count = int(value)
    if count > RSI_LONG_MAX:
        raise RsiRejected(RejectReason.OUT_OF_RANGE, f"<Delay> D={value} exceeds an RSI LONG (2**31-1)")
    return count
