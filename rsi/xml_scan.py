"""The XML subset RSI datagrams are written in, and the checks the parsers and builders of rsi/ share.

RSI sends one root element whose children carry attributes and/or plain text, nothing
deeper, no DTD, entity, character reference, comment, CDATA or processing instruction,
printable ASCII only. The precompiled patterns here match exactly that subset (possessive,
so hostile input cannot make them backtrack); the functions are the checks every scanner
applies (the size and character gate, the diagnosis of a failed match, attributes, strict
numbers, IPOC) and the checks every builder applies to what it writes (names, channel
values). Numbers must match a strict ASCII decimal pattern (``float()`` alone would accept
"nan", "inf", "1_0", " 1" and non-ASCII digits) and be finite. Anything outside the subset
raises :class:`rsi.errors.RsiRejected`.

These are building blocks for rsi/'s own parsers and builders, not an API for the rest of
the product.

Using the patterns: a module that calls their methods binds them by assignment
(``_CHILD = xml_scan.CHILD``), not with ``from rsi.xml_scan import CHILD``. CPython 3.11
compiles ``name.method(...)`` on a from-imported name without its method-call fast path (it
takes such a name for a module), which would cost every match on the reply path a
bound-method object.
"""

from __future__ import annotations

import re
from math import isfinite
from operator import itemgetter
from typing import Callable, NoReturn, Sequence, TypeVar

from rsi.elements import UINT64_MAX, RsiDataType
from rsi.errors import RejectReason, RsiRejected

__all__ = [
    "ATTRIBUTE",
    "CHILD",
    "DEFAULT_MAX_DATAGRAM_BYTES",
    "DEFAULT_MAX_ELEMENTS",
    "DQ_CHARS",
    "FORMAT_BY_TYPE",
    "LONG_RE",
    "NAME_RE",
    "ROOT_CLOSE",
    "ROOT_OPEN",
    "TEXT_CHARS",
    "TRAILING_WS",
    "UNSIGNED_RE",
    "attribute_pairs",
    "check_name",
    "check_number",
    "checked_channel_value",
    "checked_text",
    "diagnose",
    "duplicate_element",
    "numeric_attributes",
    "parse_ipoc",
    "parse_strict_float",
    "refuse_text",
    "too_many_elements",
    "tuple_getter",
]

DEFAULT_MAX_DATAGRAM_BYTES = 4096
# RSI carries at most 64 user channels per direction plus a handful of built-in elements;
# the cap bounds the generic scanner's work on hostile input (about 0.6 ms at 4 KiB without it).
DEFAULT_MAX_ELEMENTS = 96

# Grammar. Everything is printable ASCII; whitespace is the XML set only.
_WS = r"[ \t\r\n]"
_NAME = r"[A-Za-z_][A-Za-z0-9_.\-]*+"
# Printable ASCII without the quote in use, '&' and '<'.
DQ_CHARS = r"[ !#-%'-;=-~]"
_SQ_CHARS = r"[ -%(-;=-~]"
# Text content: printable ASCII and XML whitespace without '&' and '<'.
TEXT_CHARS = r"[\t\n\r !-%'-;=-~]"
# Possessive quantifiers: the grammar never needs to give characters back, and it keeps
# the backtracking engine from retrying alternatives on hostile input.
_ATTR_LIST = rf"(?:{_WS}++{_NAME}{_WS}*+={_WS}*+(?:\"{DQ_CHARS}*+\"|'{_SQ_CHARS}*+'))*+"
_NUMBER = r"[+-]?[0-9]+(?:\.[0-9]+)?(?:[eE][+-]?[0-9]+)?"

ROOT_OPEN = re.compile(rf"{_WS}*<({_NAME})({_ATTR_LIST}){_WS}*(/?)>", re.ASCII)
CHILD = re.compile(
    rf"{_WS}*+<({_NAME})({_ATTR_LIST}){_WS}*+(?:/>|>({TEXT_CHARS}*+)</({_NAME}){_WS}*+>)",
    re.ASCII,
)
ROOT_CLOSE = re.compile(rf"{_WS}*</({_NAME}){_WS}*>{_WS}*", re.ASCII)
TRAILING_WS = re.compile(rf"{_WS}*", re.ASCII)
ATTRIBUTE = re.compile(rf"({_NAME}){_WS}*+={_WS}*+(?:\"({DQ_CHARS}*+)\"|'({_SQ_CHARS}*+)')", re.ASCII)
# Values joined by "<", which no attribute value can contain.
_NUMBER_LIST = re.compile(rf"{_NUMBER}(?:<{_NUMBER})*", re.ASCII)
_NUMBER_RE = re.compile(_NUMBER, re.ASCII)
UNSIGNED_RE = re.compile(r"0|[1-9][0-9]{0,19}", re.ASCII)
LONG_RE = re.compile(r"[+-]?(?:0|[1-9][0-9]{0,18})", re.ASCII)
NAME_RE = re.compile(_NAME, re.ASCII)
_TEXT_RE = re.compile(rf"{TEXT_CHARS}*", re.ASCII)
_CONTROL_RE = re.compile(r"[\x00-\x08\x0b\x0c\x0e-\x1f\x7f]")
_OPEN_TAG = re.compile(rf"{_WS}*<({_NAME})({_ATTR_LIST}){_WS}*>({TEXT_CHARS}*)<", re.ASCII)


def _snippet(text: str, pos: int) -> str:
    return repr(text[max(0, pos - 10) : pos + 30])


def checked_text(datagram: bytes | bytearray | memoryview, max_bytes: int) -> str:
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


def diagnose(text: str, pos: int) -> NoReturn:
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


def attribute_pairs(element: str, attr_text: str) -> dict[str, str]:
    """All attributes of one element as raw text, refusing duplicates."""
    pairs = ATTRIBUTE.findall(attr_text)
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


def check_number(element: str, name: str, value: str) -> float:
    if _NUMBER_RE.fullmatch(value) is None:
        raise RsiRejected(
            RejectReason.BAD_NUMBER,
            f"<{element}> {name}={value!r} is not a strict ASCII decimal number",
        )
    number = float(value)
    if not isfinite(number):
        raise RsiRejected(RejectReason.NON_FINITE, f"<{element}> {name}={value!r} is not finite")
    return number


def numeric_attributes(element: str, attr_text: str, names: tuple[str, ...]) -> tuple[float, ...]:
    """The values of exactly the attributes `names` (any order), as finite floats."""
    attributes = attribute_pairs(element, attr_text)
    # One regex over all values at once; on failure find the culprit for the message.
    if _NUMBER_LIST.fullmatch("<".join(attributes.values())) is None:
        for name, value in attributes.items():
            check_number(element, name, value)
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
            check_number(element, name, value)
    return values


def parse_ipoc(element: str, attr_text: str, body: str | None) -> tuple[int, str]:
    """The IPOC of an `<IPOC>` element as (value, text as sent): plain unsigned decimal, 0..2**64-1."""
    if attr_text:
        raise RsiRejected(RejectReason.UNEXPECTED_ATTRIBUTE, f"<{element}> takes no attributes")
    if not body or UNSIGNED_RE.fullmatch(body) is None:
        raise RsiRejected(
            RejectReason.BAD_IPOC,
            f"IPOC {body!r} is not a plain unsigned decimal integer (no sign, spaces or leading zeros)",
        )
    value = int(body)
    if value > UINT64_MAX:
        raise RsiRejected(RejectReason.BAD_IPOC, f"IPOC {body} exceeds 2**64-1")
    return value, body


def refuse_text(element: str, body: str | None) -> None:
    """Refuse text content in an element that carries attributes only."""
    if body:
        raise RsiRejected(RejectReason.UNEXPECTED_TEXT, f"<{element}> must not carry text, got {body[:20]!r}")


def duplicate_element(element: str) -> RsiRejected:
    """The rejection for an element that appears twice (the caller raises it)."""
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


def too_many_elements(root: str, max_elements: int) -> RsiRejected:
    """The rejection for a root with more than `max_elements` children (the caller raises it)."""
    return RsiRejected(RejectReason.TOO_MANY_ELEMENTS, f"<{root}> has more than {max_elements} child elements")


_T = TypeVar("_T")


def tuple_getter(indices: Sequence[int]) -> Callable[[Sequence[_T]], tuple[_T, ...]]:
    """Like operator.itemgetter(*indices) but always returning a tuple."""
    if not indices:
        return lambda _sequence: ()
    if len(indices) == 1:
        index = indices[0]
        return lambda sequence: (sequence[index],)
    return itemgetter(*indices)


def check_name(what: str, name: str) -> str:
    """`name` if it is a valid element or attribute name to write; ValueError naming `what` otherwise."""
    if not isinstance(name, str) or NAME_RE.fullmatch(name) is None:
        raise ValueError(f"{what} {name!r} is not a valid RSI element/attribute name")
    return name


#: The `%` format a builder writes a channel value of each TYPE with (DOUBLE: the layout's decimals).
FORMAT_BY_TYPE = {RsiDataType.BOOL: "%d", RsiDataType.LONG: "%d", RsiDataType.STRING: "%s"}


def checked_channel_value(tag: str, data_type: RsiDataType, value: object) -> object:
    """`value` ready for the `%` format of its TYPE (FORMAT_BY_TYPE); ValueError naming `tag` if it does not fit."""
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
