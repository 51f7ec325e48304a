"""KUKA RSI codec: strict parsing and building of `<Rob>` and `<Sen>` datagrams (no sockets).

Both directions live here so the gateway and the emulated controller share one grammar:

* gateway side: :func:`parse_rob` and :class:`SenBuilder` / :func:`build_sen`;
* robot side (emulator): :class:`RobBuilder` / :func:`build_rob` and :func:`parse_sen`.

Parsing is a strict hand-written scanner over a deliberately small XML subset: one root
element whose children carry attributes and/or plain text, nothing deeper, no DTD, entity,
character reference, comment, CDATA or processing instruction, printable ASCII only. That is
everything RSI sends, and it lets the common packet go through a few compiled regular
expressions without building a DOM. Anything outside that subset raises
:class:`RsiRejected` carrying a :class:`RejectReason`; no other exception escapes the parsers.
Numbers must match a strict ASCII decimal pattern (``float()`` alone would accept "nan",
"inf", "1_0", " 1" and non-ASCII digits), must be finite and within a physical bound
(AXIS_VALUE_LIMIT_DEG_OR_MM, CARTESIAN_VALUE_LIMIT_MM_DEG, RSI_LONG_MAX for the Delay,
UINT64_MAX for IPOC); a value past its bound is RejectReason.OUT_OF_RANGE.
"""

from __future__ import annotations

import enum
import re
from functools import lru_cache
from math import isfinite, nan as _NAN
from operator import itemgetter
from types import MappingProxyType
from typing import Callable, Iterable, Literal, Mapping, NamedTuple, NoReturn, Sequence, TypeVar, overload

__all__ = [
    "AXIS_ATTRIBUTES",
    "AXIS_VALUE_LIMIT_DEG_OR_MM",
    "CARTESIAN_ATTRIBUTES",
    "CARTESIAN_VALUE_LIMIT_MM_DEG",
    "CORRECTION_ATTRIBUTES",
    "CorrectionMode",
    "DEFAULT_APPLIED_CORRECTION_ELEMENT",
    "DEFAULT_MAX_DATAGRAM_BYTES",
    "DEFAULT_MAX_ELEMENTS",
    "EXTERNAL_ATTRIBUTES",
    "EmptyRobFrame",
    "JOINT_CORRECTION_ELEMENTS",
    "RejectReason",
    "RobBuilder",
    "RobLayout",
    "RobParser",
    "RSI_LONG_MAX",
    "RobotFrame",
    "RsiDataType",
    "RsiRejected",
    "SenBuilder",
    "SenLayout",
    "SensorReply",
    "TextElementSpec",
    "UINT64_MAX",
    "UserElement",
    "UserElementSpec",
    "build_rob",
    "build_sen",
    "correction_joints",
    "parse_rob",
    "parse_sen",
    "parse_strict_float",
]

DEFAULT_MAX_DATAGRAM_BYTES = 4096
# RSI carries at most 64 user channels per direction plus a handful of built-in elements;
# the cap bounds the generic scanner's work on hostile input (about 0.6 ms at 4 KiB without it).
DEFAULT_MAX_ELEMENTS = 96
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

# Elements of <Rob> with a fixed numeric attribute set.
_ROB_NUMERIC_ELEMENTS: Mapping[str, tuple[str, ...]] = {
    "RIst": CARTESIAN_ATTRIBUTES,
    "RSol": CARTESIAN_ATTRIBUTES,
    "AIPos": AXIS_ATTRIBUTES,
    "ASPos": AXIS_ATTRIBUTES,
    "EIPos": EXTERNAL_ATTRIBUTES,
}

# The physical bound of each numeric element of <Rob> (see the constants above).
_ROB_VALUE_LIMITS: Mapping[str, float] = {
    "RIst": CARTESIAN_VALUE_LIMIT_MM_DEG,
    "RSol": CARTESIAN_VALUE_LIMIT_MM_DEG,
    "AIPos": AXIS_VALUE_LIMIT_DEG_OR_MM,
    "ASPos": AXIS_VALUE_LIMIT_DEG_OR_MM,
    "EIPos": AXIS_VALUE_LIMIT_DEG_OR_MM,
}


class RejectReason(enum.Enum):
    """Why a datagram was refused. The value is a stable lower-case token for counters/traces."""

    OVERSIZE = "oversize"
    EMPTY = "empty"
    NON_ASCII = "non_ascii"
    CONTROL_CHARACTER = "control_character"
    DTD = "dtd"
    ENTITY = "entity"
    PROCESSING_INSTRUCTION = "processing_instruction"
    COMMENT = "comment"
    CDATA = "cdata"
    MALFORMED = "malformed"
    WRONG_ROOT = "wrong_root"
    NESTING_TOO_DEEP = "nesting_too_deep"
    TOO_MANY_ELEMENTS = "too_many_elements"
    DUPLICATE_ELEMENT = "duplicate_element"
    DUPLICATE_ATTRIBUTE = "duplicate_attribute"
    MISSING_ATTRIBUTE = "missing_attribute"
    UNEXPECTED_ATTRIBUTE = "unexpected_attribute"
    UNEXPECTED_TEXT = "unexpected_text"
    UNKNOWN_ELEMENT = "unknown_element"
    BAD_NUMBER = "bad_number"
    NON_FINITE = "non_finite"
    MISSING_IPOC = "missing_ipoc"
    BAD_IPOC = "bad_ipoc"
    # A well-formed number outside its physical bound (an axis beyond AXIS_VALUE_LIMIT_DEG_OR_MM,
    # a Delay beyond RSI_LONG_MAX, ...): refused before it can reach the loop or the status block.
    OUT_OF_RANGE = "out_of_range"
    # Only from parse_sen (robot side checking a reply):
    WRONG_SENTYPE = "wrong_sentype"
    MISSING_ELEMENT = "missing_element"
    IPOC_MISMATCH = "ipoc_mismatch"


class RsiRejected(ValueError):
    """A datagram refused by the codec; ``reason`` is typed, ``detail`` names the bad input."""

    def __init__(self, reason: RejectReason, detail: str) -> None:
        super().__init__(f"{reason.value}: {detail}")
        self.reason = reason
        self.detail = detail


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


class SensorReply(NamedTuple):
    """One parsed `<Sen>` reply as the robot side sees it."""

    sentype: str
    correction: tuple[float, ...]
    ipoc: int
    ipoc_text: str
    text_values: Mapping[str, bool | int | float | str]
    user_elements: Mapping[str, UserElement]


# --------------------------------------------------------------------------------------
# Grammar. Everything is printable ASCII; whitespace is the XML set only.

_WS = r"[ \t\r\n]"
_NAME = r"[A-Za-z_][A-Za-z0-9_.\-]*+"
# Printable ASCII without the quote in use, '&' and '<'.
_DQ_CHARS = r"[ !#-%'-;=-~]"
_SQ_CHARS = r"[ -%(-;=-~]"
# Text content: printable ASCII and XML whitespace without '&' and '<'.
_TEXT_CHARS = r"[\t\n\r !-%'-;=-~]"
# Possessive quantifiers: the grammar never needs to give characters back, and it keeps
# the backtracking engine from retrying alternatives on hostile input.
_ATTR_LIST = rf"(?:{_WS}++{_NAME}{_WS}*+={_WS}*+(?:\"{_DQ_CHARS}*+\"|'{_SQ_CHARS}*+'))*+"
_NUMBER = r"[+-]?[0-9]+(?:\.[0-9]+)?(?:[eE][+-]?[0-9]+)?"

_ROOT_OPEN = re.compile(rf"{_WS}*<({_NAME})({_ATTR_LIST}){_WS}*(/?)>", re.ASCII)
_CHILD = re.compile(
    rf"{_WS}*+<({_NAME})({_ATTR_LIST}){_WS}*+(?:/>|>({_TEXT_CHARS}*+)</({_NAME}){_WS}*+>)",
    re.ASCII,
)
_ROOT_CLOSE = re.compile(rf"{_WS}*</({_NAME}){_WS}*>{_WS}*", re.ASCII)
_TRAILING_WS = re.compile(rf"{_WS}*", re.ASCII)
_ATTR = re.compile(rf"({_NAME}){_WS}*+={_WS}*+(?:\"({_DQ_CHARS}*+)\"|'({_SQ_CHARS}*+)')", re.ASCII)
# Values joined by "<", which no attribute value can contain.
_NUMBER_LIST = re.compile(rf"{_NUMBER}(?:<{_NUMBER})*", re.ASCII)
_NUMBER_RE = re.compile(_NUMBER, re.ASCII)
_UNSIGNED_RE = re.compile(r"0|[1-9][0-9]{0,19}", re.ASCII)
_LONG_RE = re.compile(r"[+-]?(?:0|[1-9][0-9]{0,18})", re.ASCII)
_NAME_RE = re.compile(_NAME, re.ASCII)
_TEXT_RE = re.compile(rf"{_TEXT_CHARS}*", re.ASCII)
_CONTROL_RE = re.compile(r"[\x00-\x08\x0b\x0c\x0e-\x1f\x7f]")
_OPEN_TAG = re.compile(rf"{_WS}*<({_NAME})({_ATTR_LIST}){_WS}*>({_TEXT_CHARS}*)<", re.ASCII)


def _snippet(text: str, pos: int) -> str:
    return repr(text[max(0, pos - 10) : pos + 30])


def _checked_text(datagram: bytes | bytearray | memoryview, max_bytes: int) -> str:
    """Size and character-set gate; returns the datagram as str."""
    if isinstance(datagram, memoryview):  # e.g. a slice of a recv_into buffer
        datagram = datagram.tobytes()
    if not isinstance(datagram, (bytes, bytearray)):
        raise RsiRejected(RejectReason.MALFORMED, f"datagram must be bytes, got {type(datagram).__name__}")
    size = len(datagram)
    if size > max_bytes:
        raise RsiRejected(RejectReason.OVERSIZE, f"datagram of {size} bytes exceeds the cap of {max_bytes}")
    if size == 0:
        raise RsiRejected(RejectReason.EMPTY, "zero-length datagram")
    if not datagram.isascii():
        offset = next(i for i, byte in enumerate(datagram) if byte > 0x7F)
        raise RsiRejected(
            RejectReason.NON_ASCII,
            f"byte 0x{datagram[offset]:02x} at offset {offset} is not ASCII",
        )
    return datagram.decode("ascii")


def _diagnose(text: str, pos: int) -> NoReturn:
    """Slow path: the fast scanner failed at `pos`; raise the most specific reason."""
    control = _CONTROL_RE.search(text)
    if control is not None:
        raise RsiRejected(
            RejectReason.CONTROL_CHARACTER,
            f"control character 0x{ord(control.group()):02x} at offset {control.start()}",
        )
    markup = text.find("<!")
    if markup >= 0:
        head = text[markup : markup + 9]
        if head.startswith("<!--"):
            raise RsiRejected(RejectReason.COMMENT, f"comment at offset {markup}")
        if head.startswith("<![CDATA["):
            raise RsiRejected(RejectReason.CDATA, f"CDATA section at offset {markup}")
        raise RsiRejected(RejectReason.DTD, f"markup declaration {head!r} at offset {markup} (DTD)")
    pi = text.find("<?")
    if pi >= 0:
        raise RsiRejected(
            RejectReason.PROCESSING_INSTRUCTION,
            f"processing instruction or XML declaration at offset {pi}",
        )
    amp = text.find("&")
    if amp >= 0:
        raise RsiRejected(RejectReason.ENTITY, f"entity or character reference at offset {amp}: {_snippet(text, amp)}")
    nested = _OPEN_TAG.match(text, pos)
    if nested is not None and pos > 0:
        inner_end = nested.end()
        if inner_end < len(text) and text[inner_end] != "/":
            raise RsiRejected(
                RejectReason.NESTING_TOO_DEEP,
                f"element <{nested.group(1)}> contains a child element at offset "
                f"{inner_end - 1}; RSI sends only root and one level of children",
            )
    raise RsiRejected(RejectReason.MALFORMED, f"not a well-formed RSI datagram at offset {pos}: {_snippet(text, pos)}")


def _attribute_pairs(element: str, attr_text: str) -> dict[str, str]:
    """All attributes of one element as raw text, refusing duplicates."""
    pairs = _ATTR.findall(attr_text)
    attributes = {name: dq or sq for name, dq, sq in pairs}
    if len(attributes) != len(pairs):
        _raise_duplicate_attribute(element, [name for name, _, _ in pairs])
    return attributes


def _raise_duplicate_attribute(element: str, names: Sequence[str]) -> NoReturn:
    seen: set[str] = set()
    for name in names:
        if name in seen:
            break
        seen.add(name)
    else:  # pragma: no cover - only called when a duplicate exists
        name = "?"
    raise RsiRejected(RejectReason.DUPLICATE_ATTRIBUTE, f"attribute {name!r} repeated in <{element}>")


def _check_number(element: str, name: str, value: str) -> float:
    if _NUMBER_RE.fullmatch(value) is None:
        raise RsiRejected(
            RejectReason.BAD_NUMBER,
            f"<{element}> {name}={value!r} is not a strict ASCII decimal number",
        )
    number = float(value)
    if not isfinite(number):
        raise RsiRejected(RejectReason.NON_FINITE, f"<{element}> {name}={value!r} is not finite")
    return number


def _numeric_attributes(element: str, attr_text: str, names: tuple[str, ...]) -> tuple[float, ...]:
    """The values of exactly the attributes `names` (any order), as finite floats."""
    attributes = _attribute_pairs(element, attr_text)
    # One regex over all values at once; on failure find the culprit for the message.
    if _NUMBER_LIST.fullmatch("<".join(attributes.values())) is None:
        for name, value in attributes.items():
            _check_number(element, name, value)
    try:
        raw = [attributes[name] for name in names]
    except KeyError:
        missing = [name for name in names if name not in attributes]
        raise RsiRejected(
            RejectReason.MISSING_ATTRIBUTE,
            f"<{element}> lacks attribute(s) {', '.join(missing)}; expected {' '.join(names)}",
        ) from None
    if len(attributes) != len(names):
        extra = [name for name in attributes if name not in names]
        raise RsiRejected(
            RejectReason.UNEXPECTED_ATTRIBUTE,
            f"<{element}> has unexpected attribute(s) {', '.join(extra)}",
        )
    values = tuple(map(float, raw))
    if not all(map(isfinite, values)):
        for name, value in zip(names, raw):
            _check_number(element, name, value)
    return values


def _bounded(element: str, names: Sequence[str], values: tuple[float, ...], limit: float) -> tuple[float, ...]:
    """`values` if every one is within +-`limit` (no nan here: max/min would skip it)."""
    if values and (max(values) > limit or min(values) < -limit):
        bad = next(f"{n}={v!r}" for n, v in zip(names, values) if abs(v) > limit)
        raise RsiRejected(RejectReason.OUT_OF_RANGE, f"<{element}> {bad} is outside +-{limit:g}")
    return values


def _applied_correction(element: str, attr_text: str) -> tuple[float, ...]:
    """A1..A6 of the applied-correction element (any subset, any order), nan where absent."""
    attributes = _attribute_pairs(element, attr_text)
    extra = [name for name in attributes if name not in AXIS_ATTRIBUTES]
    if extra:
        raise RsiRejected(
            RejectReason.UNEXPECTED_ATTRIBUTE,
            f"<{element}> has unexpected attribute(s) {', '.join(extra)}; expected A1..A6",
        )
    if not attributes:
        raise RsiRejected(RejectReason.MISSING_ATTRIBUTE, f"<{element}> carries no axis A1..A6")
    values = tuple(
        _check_number(element, name, attributes[name]) if name in attributes else _NAN for name in AXIS_ATTRIBUTES
    )
    present = tuple(attributes)
    _bounded(element, present, tuple(float(attributes[name]) for name in present), AXIS_VALUE_LIMIT_DEG_OR_MM)
    return values


def _ipoc(element: str, attr_text: str, body: str | None) -> tuple[int, str]:
    if attr_text:
        raise RsiRejected(RejectReason.UNEXPECTED_ATTRIBUTE, f"<{element}> takes no attributes")
    if not body or _UNSIGNED_RE.fullmatch(body) is None:
        raise RsiRejected(
            RejectReason.BAD_IPOC,
            f"IPOC {body!r} is not a plain unsigned decimal integer (no sign, spaces or leading zeros)",
        )
    value = int(body)
    if value > UINT64_MAX:
        raise RsiRejected(RejectReason.BAD_IPOC, f"IPOC {body} exceeds 2**64-1")
    return value, body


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
    attributes = _attribute_pairs(root, attr_text)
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


def _no_text(element: str, body: str | None) -> None:
    if body:
        raise RsiRejected(RejectReason.UNEXPECTED_TEXT, f"<{element}> must not carry text, got {body[:20]!r}")


def _duplicate(element: str) -> RsiRejected:
    return RsiRejected(RejectReason.DUPLICATE_ELEMENT, f"element <{element}> appears twice")


def parse_strict_float(text: str, what: str = "value") -> float:
    """`text` as a finite float if it matches the strict ASCII decimal pattern.

    Raises RsiRejected (BAD_NUMBER or NON_FINITE) naming `what` otherwise.
    """
    if not isinstance(text, str) or not text.isascii():
        raise RsiRejected(RejectReason.BAD_NUMBER, f"{what}={text!r} is not ASCII text")
    if _NUMBER_RE.fullmatch(text) is None:
        raise RsiRejected(RejectReason.BAD_NUMBER, f"{what}={text!r} is not a strict ASCII decimal number")
    number = float(text)
    if not isfinite(number):
        raise RsiRejected(RejectReason.NON_FINITE, f"{what}={text!r} is not finite")
    return number


def _too_many(root: str, max_elements: int) -> RsiRejected:
    return RsiRejected(RejectReason.TOO_MANY_ELEMENTS, f"<{root}> has more than {max_elements} child elements")


def _parse_rob_generic(
    text: str,
    reject_unknown_elements: bool,
    max_elements: int = DEFAULT_MAX_ELEMENTS,
    applied_element: str | None = None,
) -> RobotFrame | EmptyRobFrame:
    """The strict general scanner (any attribute order, quoting and spacing)."""
    root_match = _ROOT_OPEN.match(text)
    if root_match is None:
        _diagnose(text, 0)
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
                raise _too_many(root, max_elements)
            name, attrs, body, close = child.groups()
            pos = child.end()
            if close is not None and close != name:
                raise RsiRejected(RejectReason.MALFORMED, f"<{name}> closed by </{close}> at offset {pos}")
            if name == "AIPos":
                if aipos is not None:
                    raise _duplicate(name)
                _no_text(name, body)
                aipos = _bounded(
                    name, AXIS_ATTRIBUTES, _numeric_attributes(name, attrs, AXIS_ATTRIBUTES), _ROB_VALUE_LIMITS[name]
                )
            elif name == "ASPos":
                if aspos is not None:
                    raise _duplicate(name)
                _no_text(name, body)
                aspos = _bounded(
                    name, AXIS_ATTRIBUTES, _numeric_attributes(name, attrs, AXIS_ATTRIBUTES), _ROB_VALUE_LIMITS[name]
                )
            elif name == "RIst":
                if rist is not None:
                    raise _duplicate(name)
                _no_text(name, body)
                rist = _bounded(
                    name,
                    CARTESIAN_ATTRIBUTES,
                    _numeric_attributes(name, attrs, CARTESIAN_ATTRIBUTES),
                    _ROB_VALUE_LIMITS[name],
                )
            elif name == "RSol":
                if rsol is not None:
                    raise _duplicate(name)
                _no_text(name, body)
                rsol = _bounded(
                    name,
                    CARTESIAN_ATTRIBUTES,
                    _numeric_attributes(name, attrs, CARTESIAN_ATTRIBUTES),
                    _ROB_VALUE_LIMITS[name],
                )
            elif name == "EIPos":
                if eipos is not None:
                    raise _duplicate(name)
                _no_text(name, body)
                eipos = _bounded(
                    name,
                    EXTERNAL_ATTRIBUTES,
                    _numeric_attributes(name, attrs, EXTERNAL_ATTRIBUTES),
                    _ROB_VALUE_LIMITS[name],
                )
            elif name == "Delay":
                if delay is not None:
                    raise _duplicate(name)
                _no_text(name, body)
                delay = _delay_count(attrs)
            elif name == "IPOC":
                if ipoc_text is not None:
                    raise _duplicate(name)
                ipoc, ipoc_text = _ipoc(name, attrs, body)
            elif name == applied_element:
                if applied is not None:
                    raise _duplicate(name)
                _no_text(name, body)
                applied = _applied_correction(name, attrs)
            else:
                if reject_unknown_elements:
                    raise RsiRejected(RejectReason.UNKNOWN_ELEMENT, f"unknown element <{name}> in <Rob>")
                if user is None:
                    user = {}
                elif name in user:
                    raise _duplicate(name)
                user[name] = UserElement(_attribute_pairs(name, attrs), body)
        close_match = _ROOT_CLOSE.fullmatch(text, pos)
        if close_match is None:
            _diagnose(text, pos)
        if close_match.group(1) != root:
            raise RsiRejected(RejectReason.MALFORMED, f"<{root}> closed by </{close_match.group(1)}>")
    elif _TRAILING_WS.fullmatch(text, pos) is None:
        _diagnose(text, pos)

    user_elements: Mapping[str, UserElement] = user if user is not None else _NO_USER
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


# A subset of _NUMBER that cannot overflow to inf (at most 200 integer digits, 2 exponent
# digits: below 1e300), possessive so matching never backtracks into numbers.
_FINITE_NUMBER = r"[+-]?+[0-9]{1,200}+(?:\.[0-9]++)?+(?:[eE][+-]?+[0-9]{1,2}+)?+"
# Lists of values joined by '"', the one character the fast path's values cannot contain.
_FINITE_LIST = re.compile(rf'{_FINITE_NUMBER}(?:"{_FINITE_NUMBER})*+', re.ASCII)
_DQ_LIST = re.compile(rf'{_DQ_CHARS}*+(?:"{_DQ_CHARS}*+)*+', re.ASCII)
_TEXT_LIST = re.compile(rf"{_TEXT_CHARS}*+", re.ASCII)  # _TEXT_CHARS includes '"'

# Cuts a markup piece (text between attribute values) at element text content.
_TEXT_SPLIT = re.compile(r'>([^<&"]*)<')

# Field positions in RobotFrame of the numeric elements (after type_name, ipoc, ipoc_text).
_NUMERIC_FIELD_INDEX = {"RIst": 0, "RSol": 1, "AIPos": 2, "ASPos": 3, "EIPos": 4}


_T = TypeVar("_T")


def _tuple_getter(indices: Sequence[int]) -> Callable[[Sequence[_T]], tuple[_T, ...]]:
    """Like operator.itemgetter(*indices) but always returning a tuple."""
    if not indices:
        return lambda _sequence: ()
    if len(indices) == 1:
        index = indices[0]
        return lambda sequence: (sequence[index],)
    return itemgetter(*indices)


class _NotLearnable(Exception):
    pass


class _LearnedLayout:
    """The skeleton of a datagram already accepted by the generic scanner.

    `str.split('"')` cuts a datagram into markup pieces and attribute values. A later
    datagram takes the fast path only if its markup pieces equal the learned ones exactly
    (same element and attribute names, order, spacing), the root Type and whitespace between
    elements are unchanged, and every value matches the pattern the generic scanner enforces
    for its slot. Values cannot contain the split character, so the datagram is the learned
    one with only values replaced: the generic scanner would accept it and give the same
    frame. Any miss falls back to the generic path. Learning compiles no regex, so the first
    datagram of a layout costs tens of microseconds, not milliseconds.
    """

    __slots__ = (
        "piece_count",
        "fixed",
        "fixed_values",
        "literal_quoted",
        "literal_quoted_values",
        "variable",
        "numbers",
        "slices",
        "limits",
        "tightest_limit",
        "delay_index",
        "applied",
        "applied_plan",
        "user_attr",
        "user_plan",
        "type_name",
    )

    def __init__(self, text: str, frame: RobotFrame, applied_element: str | None = None) -> None:
        root_match = _ROOT_OPEN.match(text)
        if root_match is None or "'" in text:
            raise _NotLearnable("single quotes or no root")
        attributes: list[tuple[str, str, str]] = []  # document order: (kind, element, attribute)
        bodies: dict[int, tuple[str, str]] = {}  # text offset -> ("ipoc"|"user_text", element)
        for _ in _ATTR.finditer(text, root_match.start(2), root_match.end(2)):
            attributes.append(("literal", "", ""))
        user_order: list[str] = []
        pos = root_match.end()
        while True:
            child = _CHILD.match(text, pos)
            if child is None:
                break
            name = child.group(1)
            pos = child.end()
            builtin = name in _ROB_NUMERIC_ELEMENTS or name in ("Delay", "IPOC") or (name == applied_element)
            if not builtin:
                user_order.append(name)
            for attr in _ATTR.finditer(text, child.start(2), child.end(2)):
                kind = (
                    "number"
                    if name in _ROB_NUMERIC_ELEMENTS
                    else "delay"
                    if name == "Delay"
                    else "applied"
                    if name == applied_element
                    else "user_attr"
                )
                attributes.append((kind, name, attr.group(1)))
            if child.group(3) is not None and name == "IPOC":
                bodies[child.start(3)] = ("ipoc", name)
            elif child.group(3) is not None and not builtin:
                bodies[child.start(3)] = ("user_text", name)
        pieces = text.split('"')
        if len(pieces) != 2 * len(attributes) + 1:
            raise _NotLearnable("quote count disagrees with the attribute count")
        markup = pieces[0::2]
        piece_offsets = []
        offset = 0
        for piece in pieces:
            piece_offsets.append(offset)
            offset += len(piece) + 1  # the quote removed by the split
        offsets = piece_offsets[0::2]
        # Which markup piece holds each variable text.
        by_piece: dict[int, list[tuple[int, tuple[str, str]]]] = {}
        for start, what in bodies.items():
            index = max(i for i, o in enumerate(offsets) if o <= start)
            if start > offsets[index] + len(markup[index]):
                raise _NotLearnable("text inside an attribute value")
            by_piece.setdefault(index, []).append((start - offsets[index], what))
        # Per variable piece: (piece index, fixed sub-markup, literal-text getter, literal
        # texts as learned, ((text index, "ipoc"|"user_text", element), ...)).
        variable: list[
            tuple[
                int,
                list[str],
                Callable[[Sequence[str]], tuple[str, ...]],
                tuple[str, ...],
                tuple[tuple[int, str, str], ...],
            ]
        ] = []
        for index, wanted in by_piece.items():
            piece = markup[index]
            wanted_at = dict(wanted)
            literal: list[int] = []
            slots: list[tuple[int, str, str]] = []
            for text_index, match in enumerate(_TEXT_SPLIT.finditer(piece)):
                found = wanted_at.pop(match.start(1), None)
                if found is None:
                    if match.group(1).strip(" \t\r\n"):
                        raise _NotLearnable("unexpected text")
                    literal.append(text_index)
                else:
                    slots.append((text_index, found[0], found[1]))
            if wanted_at:
                raise _NotLearnable("variable text not found")
            cut = _TEXT_SPLIT.split(piece)
            getter = _tuple_getter(literal)
            variable.append((index, cut[0::2], getter, getter(cut[1::2]), tuple(slots)))
        if not any(slot[1] == "ipoc" for v in variable for slot in v[4]):
            raise _NotLearnable("no IPOC")
        literal_quoted: list[int] = []
        number_index: dict[tuple[str, str], int] = {}
        user_attr: list[int] = []
        user_plan: dict[str, list[tuple[str, int]]] = {name: [] for name in user_order}
        delay_index = None
        applied_index: dict[str, int] = {}  # axis name -> quoted index
        for index, (kind, element, attribute) in enumerate(attributes):
            if kind == "literal":
                literal_quoted.append(index)
            elif kind == "number":
                number_index[(element, attribute)] = index
            elif kind == "delay":
                delay_index = index
            elif kind == "applied":
                applied_index[attribute] = index
            else:
                user_plan[element].append((attribute, len(user_attr)))
                user_attr.append(index)
        numbers: list[int] = []
        slices: list[slice | None] = [None] * 5  # per RobotFrame numeric field
        limits: list[tuple[slice, float]] = []  # (numbers slice, physical bound) per element
        for element, names in _ROB_NUMERIC_ELEMENTS.items():
            if (element, names[0]) in number_index:
                start = len(numbers)
                numbers.extend(number_index[(element, name)] for name in names)
                field_slice = slice(start, len(numbers))
                slices[_NUMERIC_FIELD_INDEX[element]] = field_slice
                limits.append((field_slice, _ROB_VALUE_LIMITS[element]))
        fixed = [i for i in range(len(markup)) if i not in by_piece]
        quoted = pieces[1::2]
        self.piece_count = len(pieces)
        self.fixed = _tuple_getter(fixed)
        self.fixed_values = self.fixed(markup)
        self.literal_quoted = _tuple_getter(literal_quoted)
        self.literal_quoted_values = self.literal_quoted(quoted)
        self.variable = tuple(variable)
        self.numbers = _tuple_getter(numbers)
        self.slices = tuple(slices)
        self.limits = tuple(limits)
        self.tightest_limit = min((limit for _, limit in limits), default=float("inf"))
        self.delay_index = delay_index
        # The applied correction: a getter over its value texts (document order) and, per
        # axis A1..A6, the position in them (-1 = axis absent, nan in the frame).
        applied_order = list(applied_index)
        self.applied: Callable[[Sequence[str]], tuple[str, ...]] | None = (
            _tuple_getter(list(applied_index.values())) if frame.applied_correction_deg else None
        )
        self.applied_plan = tuple(
            applied_order.index(name) if name in applied_index else -1 for name in AXIS_ATTRIBUTES
        )
        self.user_attr = _tuple_getter(user_attr)
        self.user_plan = tuple((element, tuple(attrs)) for element, attrs in user_plan.items())
        self.type_name = frame.type_name

    def frame(self, text: str) -> RobotFrame | None:
        """The frame for `text` if it fits this skeleton, else None (use the generic path)."""
        pieces = text.split('"')
        if len(pieces) != self.piece_count:
            return None
        markup = pieces[0::2]
        quoted = pieces[1::2]
        if self.fixed(markup) != self.fixed_values or self.literal_quoted(quoted) != self.literal_quoted_values:
            return None
        ipoc_text = ""
        user_texts: dict[str, str] | None = None
        for piece, sub_markup, literal, literal_values, slots in self.variable:
            cut = _TEXT_SPLIT.split(markup[piece])
            if cut[0::2] != sub_markup:
                return None
            texts = cut[1::2]
            if literal(texts) != literal_values:
                return None
            for text_index, kind, element in slots:
                if kind == "ipoc":
                    ipoc_text = texts[text_index]
                else:
                    if user_texts is None:
                        user_texts = {}
                    user_texts[element] = texts[text_index]
        if _UNSIGNED_RE.fullmatch(ipoc_text) is None:
            return None
        number_texts = self.numbers(quoted)
        if number_texts and _FINITE_LIST.fullmatch('"'.join(number_texts)) is None:
            return None
        delay = None
        if self.delay_index is not None:
            delay_text = quoted[self.delay_index]
            if _UNSIGNED_RE.fullmatch(delay_text) is None:
                return None
            delay = int(delay_text)
            if delay > RSI_LONG_MAX:
                return None
        user: Mapping[str, UserElement] = _NO_USER
        if self.user_plan:
            attr_values = self.user_attr(quoted)
            if _DQ_LIST.fullmatch('"'.join(attr_values)) is None or (
                user_texts is not None and _TEXT_LIST.fullmatch('"'.join(user_texts.values())) is None
            ):
                return None
            user = {
                element: UserElement(
                    {name: attr_values[i] for name, i in attrs},
                    None if user_texts is None else user_texts.get(element),
                )
                for element, attrs in self.user_plan
            }
        ipoc = int(ipoc_text)
        if ipoc > UINT64_MAX:
            return None
        numbers = tuple(map(float, number_texts))
        tightest = self.tightest_limit
        if numbers and (max(numbers) > tightest or min(numbers) < -tightest):
            for part, limit in self.limits:
                values = numbers[part]
                if max(values) > limit or min(values) < -limit:
                    return None  # out of bounds: the generic scanner names the value
        applied = None
        if self.applied is not None:
            applied_texts = self.applied(quoted)
            if _FINITE_LIST.fullmatch('"'.join(applied_texts)) is None:
                return None
            values = tuple(map(float, applied_texts))
            if max(values) > AXIS_VALUE_LIMIT_DEG_OR_MM or min(values) < -AXIS_VALUE_LIMIT_DEG_OR_MM:
                return None
            applied = tuple(_NAN if position < 0 else values[position] for position in self.applied_plan)
        rist, rsol, aipos, aspos, eipos = self.slices
        return RobotFrame(
            self.type_name,
            ipoc,
            ipoc_text,
            None if rist is None else numbers[rist],
            None if rsol is None else numbers[rsol],
            None if aipos is None else numbers[aipos],
            None if aspos is None else numbers[aspos],
            None if eipos is None else numbers[eipos],
            delay,
            user,
            applied,
        )


class RobParser:
    """Strict `<Rob>` parser that learns the layout the controller sends.

    A datagram of a new layout goes through the general strict scanner; once accepted, its
    skeleton is remembered (at most `max_layouts`, at most twice that many attempts, so
    hostile traffic cannot grow it) and later datagrams of that layout are checked against
    it in one split plus a few matches. Learning costs tens of microseconds and compiles
    nothing. :meth:`prepare` learns from a sample datagram at start-up.

    `applied_correction_element` (e.g. "CorrAct") names the element that echoes the axis
    correction the robot applies; it fills `RobotFrame.applied_correction_deg` (A1..A6, deg,
    nan for absent axes, bounded like the axes) instead of `user_elements`.
    """

    def __init__(
        self,
        *,
        max_bytes: int = DEFAULT_MAX_DATAGRAM_BYTES,
        reject_unknown_elements: bool = False,
        max_layouts: int = 4,
        learn: bool = True,
        max_elements: int = DEFAULT_MAX_ELEMENTS,
        applied_correction_element: str | None = None,
    ) -> None:
        if applied_correction_element is not None and (
            _NAME_RE.fullmatch(applied_correction_element) is None
            or applied_correction_element in (*_ROB_NUMERIC_ELEMENTS, "Delay", "IPOC")
        ):
            raise ValueError(
                f"applied_correction_element {applied_correction_element!r} must be an element name "
                "other than the built-in ones"
            )
        self.applied_correction_element = applied_correction_element
        self.max_bytes = max_bytes
        self.max_elements = max_elements
        self.reject_unknown_elements = reject_unknown_elements
        self.max_layouts = max_layouts
        self.learn = learn
        self._layouts: list[_LearnedLayout] = []
        self._learn_attempts = 0

    def parse(self, datagram: bytes | bytearray) -> RobotFrame | EmptyRobFrame:
        """Parse one `<Rob>` datagram (see :func:`parse_rob`)."""
        text = _checked_text(datagram, self.max_bytes)
        for layout in self._layouts:
            learned = layout.frame(text)
            if learned is not None:
                return learned
        frame = _parse_rob_generic(
            text, self.reject_unknown_elements, self.max_elements, self.applied_correction_element
        )
        if (
            self.learn
            and type(frame) is RobotFrame
            and len(self._layouts) < self.max_layouts
            and self._learn_attempts < 2 * self.max_layouts
        ):
            self._learn(text, frame)
        return frame

    def prepare(self, datagram: bytes | bytearray) -> RobotFrame | EmptyRobFrame:
        """Parse a representative datagram now so its layout is known before the loop."""
        return self.parse(datagram)

    @property
    def learned_layouts(self) -> int:
        """How many layouts have a fast path."""
        return len(self._layouts)

    def _learn(self, text: str, frame: RobotFrame) -> None:
        self._learn_attempts += 1
        try:
            layout = _LearnedLayout(text, frame, self.applied_correction_element)
        except _NotLearnable:
            return
        if layout.frame(text) == frame:
            self._layouts.append(layout)


_DEFAULT_PARSERS: dict[tuple[int, bool, str | None], RobParser] = {}


def parse_rob(
    datagram: bytes | bytearray,
    *,
    max_bytes: int = DEFAULT_MAX_DATAGRAM_BYTES,
    reject_unknown_elements: bool = False,
    applied_correction_element: str | None = None,
) -> RobotFrame | EmptyRobFrame:
    """Parse one `<Rob>` datagram strictly.

    Returns a RobotFrame, or an EmptyRobFrame for the nearly empty first frame of old RSI
    versions (no IPOC and none of RIst/RSol/AIPos/ASPos/EIPos/Delay). Raises RsiRejected
    for anything else. Unknown elements are kept in `user_elements` by name unless
    `reject_unknown_elements` is set. Uses a shared :class:`RobParser` per option set; the
    loop should own its own RobParser.
    """
    key = (max_bytes, reject_unknown_elements, applied_correction_element)
    parser = _DEFAULT_PARSERS.get(key)
    if parser is None:
        parser = _DEFAULT_PARSERS.setdefault(
            key,
            RobParser(
                max_bytes=max_bytes,
                reject_unknown_elements=reject_unknown_elements,
                applied_correction_element=applied_correction_element,
            ),
        )
    return parser.parse(datagram)


_NO_USER: Mapping[str, UserElement] = MappingProxyType({})  # shared, so read-only


def _delay_count(attr_text: str) -> int:
    attributes = _attribute_pairs("Delay", attr_text)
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


# --------------------------------------------------------------------------------------
# <Sen> building (gateway side)


class TextElementSpec(NamedTuple):
    """A text-content element (`<Tag>value</Tag>`) and the RSI TYPE of its value."""

    tag: str
    data_type: RsiDataType


def _check_name(what: str, name: str) -> str:
    if not isinstance(name, str) or _NAME_RE.fullmatch(name) is None:
        raise ValueError(f"{what} {name!r} is not a valid RSI element/attribute name")
    return name


def _default_correction_attributes(tag: str) -> tuple[str, ...]:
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
        joint = AXIS_ATTRIBUTES.index(name) + 1
        if joint in joints:
            raise ValueError(f"{where}: correction attribute {tag}.{name} is listed twice")
        joints.append(joint)
    if not joints:
        raise ValueError(f"{where}: correction element {tag} has no attributes")
    return tuple(joints)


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


_FORMAT_BY_TYPE = {RsiDataType.BOOL: "%d", RsiDataType.LONG: "%d", RsiDataType.STRING: "%s"}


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
        sentype = _check_name("SENTYPE", layout.sentype)
        tag = _check_name("correction tag", layout.correction_tag)
        attributes = (
            tuple(layout.correction_attributes)
            if layout.correction_attributes is not None
            else _default_correction_attributes(tag)
        )
        if not attributes or len(set(attributes)) != len(attributes):
            raise ValueError(f"correction attributes {attributes!r} must be non-empty and unique")
        joints = correction_joints(tag, attributes)
        number = f"%.{layout.decimals}f"
        parts = [f'<Sen Type="{sentype}"><{tag}']
        for name in attributes:
            parts.append(f' {_check_name("correction attribute", name)}="{number}"')
        parts.append("/>")
        tags_used = {tag}
        for extra in (layout.stop_tag, layout.settled_tag):
            if extra is not None:
                parts.append(f"<{_check_name('text element', extra)}>%d</{extra}>")
                tags_used.add(extra)
        for spec in layout.text_elements:
            name = _check_name("text element", spec.tag)
            fmt = _FORMAT_BY_TYPE.get(spec.data_type, number)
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
        self._by_joint = _tuple_getter([joint - 1 for joint in joints])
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
        """One reply from six corrections indexed by joint - 1 (A1 first), whatever order or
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
            checked.append(_checked_channel_value(spec.tag, spec.data_type, value))
        return checked


def _checked_channel_value(tag: str, data_type: RsiDataType, value: object) -> object:
    if data_type is RsiDataType.STRING:
        if not isinstance(value, str) or _TEXT_RE.fullmatch(value) is None:
            raise ValueError(f"<{tag}> value {value!r} must be printable ASCII without < or &")
        return value
    if data_type is RsiDataType.DOUBLE:
        if not isinstance(value, (int, float)) or not isfinite(value):
            raise ValueError(f"<{tag}> value {value!r} must be a finite number")
        return value
    if data_type is RsiDataType.BOOL:
        return 1 if value else 0
    if not isinstance(value, int):
        raise ValueError(f"<{tag}> value {value!r} must be an integer (LONG)")
    return value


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


# --------------------------------------------------------------------------------------
# <Sen> parsing (robot side)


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
    return _check_number(tag, "text", text)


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
        else _default_correction_attributes(correction_tag)
    )
    if isinstance(text_elements, Mapping):
        text_types = dict(text_elements)
    else:
        text_types = {spec.tag: spec.data_type for spec in text_elements}
    text = _checked_text(datagram, max_bytes)
    root_match = _ROOT_OPEN.match(text)
    if root_match is None:
        _diagnose(text, 0)
    root, root_attrs, self_closing = root_match.groups()
    if root != "Sen":
        raise RsiRejected(RejectReason.WRONG_ROOT, f"root element is <{root}>, expected <Sen>")
    root_attributes = _attribute_pairs(root, root_attrs)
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
                raise _too_many(root, max_elements)
            name, attrs, body, close = child.groups()
            pos = child.end()
            if close is not None and close != name:
                raise RsiRejected(RejectReason.MALFORMED, f"<{name}> closed by </{close}> at offset {pos}")
            if name in values or name in user:
                raise _duplicate(name)
            if name == correction_tag:
                if correction is not None:
                    raise _duplicate(name)
                _no_text(name, body)
                correction = _numeric_attributes(name, attrs, attributes_expected)
            elif name == "IPOC":
                if ipoc_text is not None:
                    raise _duplicate(name)
                ipoc, ipoc_text = _ipoc(name, attrs, body)
            elif name in text_types:
                if attrs:
                    raise RsiRejected(RejectReason.UNEXPECTED_ATTRIBUTE, f"<{name}> takes no attributes")
                values[name] = _typed_text(name, text_types[name], body)
            elif reject_unknown_elements:
                raise RsiRejected(RejectReason.UNKNOWN_ELEMENT, f"unknown element <{name}> in <Sen>")
            else:
                user[name] = UserElement(_attribute_pairs(name, attrs), body)
        close_match = _ROOT_CLOSE.fullmatch(text, pos)
        if close_match is None:
            _diagnose(text, pos)
        if close_match.group(1) != root:
            raise RsiRejected(RejectReason.MALFORMED, f"<{root}> closed by </{close_match.group(1)}>")
    elif _TRAILING_WS.fullmatch(text, pos) is None:
        _diagnose(text, pos)
    if correction is None:
        raise RsiRejected(RejectReason.MISSING_ELEMENT, f"<Sen> lacks the correction element <{correction_tag}>")
    if ipoc_text is None:
        raise RsiRejected(RejectReason.MISSING_IPOC, "<Sen> carries no <IPOC>")
    if expected_ipoc_text is not None and ipoc_text != expected_ipoc_text:
        raise RsiRejected(RejectReason.IPOC_MISMATCH, f"IPOC {ipoc_text} echoed, expected {expected_ipoc_text}")
    return SensorReply(sentype, correction, ipoc, ipoc_text, values, user)


# --------------------------------------------------------------------------------------
# <Rob> building (robot side, for the emulated controller)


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


class RobBuilder:
    """Builds `<Rob>` datagrams from a format string prepared once per layout."""

    def __init__(self, layout: RobLayout) -> None:
        if layout.type_attribute not in ("Type", "TYPE"):
            raise ValueError(f"type_attribute must be 'Type' or 'TYPE', got {layout.type_attribute!r}")
        if layout.attribute_order not in ("natural", "alphabetical"):
            raise ValueError(f"attribute_order must be 'natural' or 'alphabetical', got {layout.attribute_order!r}")
        if layout.decimals is not None and not 0 <= layout.decimals <= 12:
            raise ValueError(f"decimals must be None or 0..12, got {layout.decimals!r}")
        _check_name("Type value", layout.type_name)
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
            if element in _ROB_NUMERIC_ELEMENTS:
                names = _ROB_NUMERIC_ELEMENTS[element]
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
                parts.append(f"<{_check_name('user element', element)}{attrs}/>")
                # The slot's permutation gives, in written order, the joint index (0-based).
                self._slots.append(("applied", element, tuple(AXIS_ATTRIBUTES.index(names[i]) for i in order)))
            elif element in user_by_name:
                spec = user_by_name[element]
                _check_name("user element", element)
                names = tuple(a.tag for a in spec.attributes)
                order = self._order(names, layout.attribute_order)
                attrs = "".join(
                    f' {_check_name("attribute", names[i])}="'
                    f'{_FORMAT_BY_TYPE.get(spec.attributes[i].data_type, number)}"'
                    for i in order
                )
                if spec.text_type is None:
                    parts.append(f"<{element}{attrs}/>")
                else:
                    text_fmt = _FORMAT_BY_TYPE.get(spec.text_type, number)
                    parts.append(f"<{element}{attrs}>{text_fmt}</{element}>")
                self._slots.append(("user", element, order))
            else:
                raise ValueError(
                    f"element {element!r} is neither built in "
                    f"({', '.join([*_ROB_NUMERIC_ELEMENTS, 'Delay'])}) nor a user element"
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
                        _checked_channel_value(
                            f"{element}.{attribute.tag}",
                            attribute.data_type,
                            given.get(f"{element}.{attribute.tag}", _zero(attribute.data_type)),
                        )
                    )
                if spec.text_type is not None:
                    args.append(
                        _checked_channel_value(element, spec.text_type, given.get(element, _zero(spec.text_type)))
                    )
        args.append(ipoc)
        return (self._template % tuple(args)).encode("ascii")


def _zero(data_type: RsiDataType) -> object:
    return "" if data_type is RsiDataType.STRING else 0


def build_rob(layout: RobLayout, ipoc: int, **values: object) -> bytes:
    """Convenience form of RobBuilder(layout).build(ipoc, **values) (builds the template each call)."""
    return RobBuilder(layout).build(ipoc, **values)  # type: ignore[arg-type]
