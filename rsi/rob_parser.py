"""The `<Rob>` parser the gateway holds: :class:`RobParser` learns each layout the robot sends (no sockets).

A datagram of a new layout goes through the strict generic scanner
(:func:`rsi.robot_frame.scan_rob`); once accepted, its skeleton is remembered and later
datagrams of that layout are checked against it in one ``str.split`` plus a few compiled
matches, without building a DOM and without running the scanner. The fast path accepts a
datagram only when the scanner would accept it and give the same frame (see
:class:`_LearnedLayout`); anything else falls back to the scanner, so both paths raise the
same :class:`rsi.errors.RsiRejected` for the same input and no other exception escapes.
:func:`parse_rob` is the convenience form with a shared parser per option set.
"""

from __future__ import annotations

import re
from math import nan as _NAN
from typing import Callable, Mapping, Sequence

from rsi import xml_scan
from rsi.elements import (
    AXIS_ATTRIBUTES,
    AXIS_VALUE_LIMIT_DEG_OR_MM,
    ROB_NUMERIC_ELEMENTS,
    ROB_VALUE_LIMITS,
    RSI_LONG_MAX,
    UINT64_MAX,
    UserElement,
)
from rsi.robot_frame import NO_USER, EmptyRobFrame, RobotFrame, scan_rob
from rsi.xml_scan import (
    DEFAULT_MAX_DATAGRAM_BYTES,
    DEFAULT_MAX_ELEMENTS,
    DQ_CHARS,
    TEXT_CHARS,
    checked_text,
    tuple_getter,
)

__all__ = ["RobParser", "parse_rob"]

# Bound by assignment, not imported by name: see "Using the patterns" in rsi.xml_scan.
_ATTR = xml_scan.ATTRIBUTE
_CHILD = xml_scan.CHILD
_NAME_RE = xml_scan.NAME_RE
_ROOT_OPEN = xml_scan.ROOT_OPEN
_UNSIGNED_RE = xml_scan.UNSIGNED_RE


# A subset of the scanner's strict number pattern (rsi.xml_scan) that cannot overflow to inf
# (at most 200 integer digits, 2 exponent digits: below 1e300), possessive so matching never
# backtracks into numbers.
_FINITE_NUMBER = r"[+-]?+[0-9]{1,200}+(?:\.[0-9]++)?+(?:[eE][+-]?+[0-9]{1,2}+)?+"
# Lists of values joined by '"', the one character the fast path's values cannot contain.
_FINITE_LIST = re.compile(rf'{_FINITE_NUMBER}(?:"{_FINITE_NUMBER})*+', re.ASCII)
_DQ_LIST = re.compile(rf'{DQ_CHARS}*+(?:"{DQ_CHARS}*+)*+', re.ASCII)
_TEXT_LIST = re.compile(rf"{TEXT_CHARS}*+", re.ASCII)  # TEXT_CHARS includes '"'

# Cuts a markup piece (text between attribute values) at element text content.
_TEXT_SPLIT = re.compile(r'>([^<&"]*)<')

# Field positions in RobotFrame of the numeric elements (after type_name, ipoc, ipoc_text).
_NUMERIC_FIELD_INDEX = {"RIst": 0, "RSol": 1, "AIPos": 2, "ASPos": 3, "EIPos": 4}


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
            builtin = name in ROB_NUMERIC_ELEMENTS or name in ("Delay", "IPOC") or (name == applied_element)
            if not builtin:
                user_order.append(name)
            for attr in _ATTR.finditer(text, child.start(2), child.end(2)):
                kind = (
                    "number"
                    if name in ROB_NUMERIC_ELEMENTS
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
            getter = tuple_getter(literal)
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
        for element, names in ROB_NUMERIC_ELEMENTS.items():
            if (element, names[0]) in number_index:
                start = len(numbers)
                numbers.extend(number_index[(element, name)] for name in names)
                field_slice = slice(start, len(numbers))
                slices[_NUMERIC_FIELD_INDEX[element]] = field_slice
                limits.append((field_slice, ROB_VALUE_LIMITS[element]))
        fixed = [i for i in range(len(markup)) if i not in by_piece]
        quoted = pieces[1::2]
        self.piece_count = len(pieces)
        self.fixed = tuple_getter(fixed)
        self.fixed_values = self.fixed(markup)
        self.literal_quoted = tuple_getter(literal_quoted)
        self.literal_quoted_values = self.literal_quoted(quoted)
        self.variable = tuple(variable)
        self.numbers = tuple_getter(numbers)
        self.slices = tuple(slices)
        self.limits = tuple(limits)
        self.tightest_limit = min((limit for _, limit in limits), default=float("inf"))
        self.delay_index = delay_index
        # The applied correction: a getter over its value texts (document order) and, per
        # axis A1..A6, the position in them (-1 = axis absent, nan in the frame).
        applied_order = list(applied_index)
        self.applied: Callable[[Sequence[str]], tuple[str, ...]] | None = (
            tuple_getter(list(applied_index.values())) if frame.applied_correction_deg else None
        )
        self.applied_plan = tuple(
            applied_order.index(name) if name in applied_index else -1 for name in AXIS_ATTRIBUTES
        )
        self.user_attr = tuple_getter(user_attr)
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
        user: Mapping[str, UserElement] = NO_USER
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
            or applied_correction_element in (*ROB_NUMERIC_ELEMENTS, "Delay", "IPOC")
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
        text = checked_text(datagram, self.max_bytes)
        for layout in self._layouts:
            learned = layout.frame(text)
            if learned is not None:
                return learned
        frame = scan_rob(text, self.reject_unknown_elements, self.max_elements, self.applied_correction_element)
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
