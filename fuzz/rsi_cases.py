"""RSI `<Rob>` cases shared by the atheris harness (fuzz/fuzz_rsi.py) and the hypothesis
properties (tests/drivers/test_codec_properties.py), so CI checks the same invariant the fuzzer does:

    a parser either returns a frame whose every number is within its bound, or raises
    RsiRejected -- never another exception, never an out-of-range value.

`structured_rob(pick)` builds a `<Rob>` from a source of small integers (atheris' data
provider or hypothesis' draw): elements in any order, attributes in any order (sometimes one
missing, repeated or renamed), the applied-correction element with any subset of axes, and
values near and past each bound (axes 1e5, Cartesian 1e6, Delay 2**31-1, IPOC 2**64-1).
No atheris import here: the tests use it without the fuzz-only dependency.
"""

from __future__ import annotations

from math import isfinite, isnan
from typing import Callable, Sequence

from rsi.elements import (
    AXIS_ATTRIBUTES,
    AXIS_VALUE_LIMIT_DEG_OR_MM,
    CARTESIAN_ATTRIBUTES,
    CARTESIAN_VALUE_LIMIT_MM_DEG,
    DEFAULT_APPLIED_CORRECTION_ELEMENT,
    EXTERNAL_ATTRIBUTES,
    RSI_LONG_MAX,
    UINT64_MAX,
)
from rsi.errors import RsiRejected
from rsi.robot_frame import EmptyRobFrame, RobotFrame

#: pick(n) returns an integer in 0..n-1.
Pick = Callable[[int], int]

APPLIED = DEFAULT_APPLIED_CORRECTION_ELEMENT

# Values around every bound, plus ordinary and malformed ones.
NEAR_BOUNDS = (
    "0",
    "-0.0",
    "12.5",
    "-90.0",
    "0.000001",
    "1e-300",
    "99999.999999",
    "100000",
    "100000.0",
    "1e5",
    "100000.000001",
    "-100000",
    "-100001",
    "1e5000",
    "999999.9",
    "1000000",
    "1e6",
    "1000000.5",
    "-1e6",
    "-1000001",
    "2147483647",
    "2147483648",
    "4294967296",
    "-1",
    "18446744073709551615",
    "18446744073709551616",
    "99999999999999999999",
    "1e20",
    "1e300",
    "-1e300",
    "1e400",
    "inf",
    "nan",
    "1_0",
    " 1",
    "",
    "+7",
    "007",
)
# Values every slot accepts (axes and Cartesian alike), the bound itself included.
VALID_EDGES = (
    "0",
    "-0.0",
    "12.5",
    "-90.0",
    "0.000001",
    "1e-300",
    "99999.999999",
    "100000",
    "100000.0",
    "1e5",
    "-100000",
    "+7",
    "007",
)
IPOC_TEXTS = ("0", "1", "4208155", "18446744073709551615", "18446744073709551616", "01", "-1", "1e3")
VALID_IPOC_TEXTS = IPOC_TEXTS[:4]
DELAY_EDGES = ("2147483646", "2147483647", "2147483648", "4294967296", "99999999999999999999", "-1", "1.0")

_ELEMENTS = {
    "RIst": CARTESIAN_ATTRIBUTES,
    "RSol": CARTESIAN_ATTRIBUTES,
    "AIPos": AXIS_ATTRIBUTES,
    "ASPos": AXIS_ATTRIBUTES,
    "EIPos": EXTERNAL_ATTRIBUTES,
}
_LIMITS = {
    "rist_mm_deg": CARTESIAN_VALUE_LIMIT_MM_DEG,
    "rsol_mm_deg": CARTESIAN_VALUE_LIMIT_MM_DEG,
    "aipos_deg": AXIS_VALUE_LIMIT_DEG_OR_MM,
    "aspos_deg": AXIS_VALUE_LIMIT_DEG_OR_MM,
    "eipos_deg_or_mm": AXIS_VALUE_LIMIT_DEG_OR_MM,
}

# One element of a case: (name, [(attribute, value text)], text content or None).
Element = tuple[str, list[tuple[str, str]], "str | None"]


def _permutation(pick: Pick, items: Sequence[str]) -> list[str]:
    remaining = list(items)
    return [remaining.pop(pick(len(remaining))) for _ in range(len(items))]


def structured_rob(pick: Pick) -> tuple[str, list[Element]]:
    """(root Type attribute name, elements) of a `<Rob>`; render() turns it into bytes.

    A third of the cases draw every value and the structure freely; a third are valid
    documents with values at the edges of the bounds; a third are those with exactly one
    value replaced by one near or past a bound (so each bound is hit alone).
    """
    mode = pick(3)
    free = mode == 0
    values = NEAR_BOUNDS if free else VALID_EDGES

    def value() -> str:
        return values[pick(len(values))]

    elements: list[Element] = []
    for name, attributes in _ELEMENTS.items():
        if pick(3) == 0:
            continue
        names = _permutation(pick, attributes)
        damage = pick(8) if free else 0
        if damage == 1:
            names.pop(pick(len(names)))  # one missing
        elif damage == 2:
            names.append(names[pick(len(names))])  # one repeated
        elif damage == 3:
            names[pick(len(names))] = ("A7", "X", "E1", "a1")[pick(4)]  # one renamed
        elements.append((name, [(attribute, value()) for attribute in names], None))
    if pick(2):
        axes = _permutation(pick, AXIS_ATTRIBUTES)[: 1 + pick(6)]  # any subset, any order
        if free and pick(8) == 0:
            axes.append(("A7", "X")[pick(2)])
        elements.append((APPLIED, [(axis, value()) for axis in axes], None))
    if pick(3):
        elements.append(
            ("Delay", [("D", NEAR_BOUNDS[pick(len(NEAR_BOUNDS))] if free else ("0", "1", "2147483647")[pick(3)])], None)
        )
    if pick(4) == 0:
        elements.append(("DiL", [], "125"))
    if not free or pick(8):
        ipocs = IPOC_TEXTS if free else VALID_IPOC_TEXTS
        elements.append(("IPOC", [], ipocs[pick(len(ipocs))]))
    with_values = [element for element in elements if element[1]]
    if mode == 2 and with_values:
        # One element, then one of its values: the Delay is hit as often as an axis list.
        name, attributes, _ = with_values[pick(len(with_values))]
        edges = DELAY_EDGES if name == "Delay" else NEAR_BOUNDS
        index = pick(len(attributes))
        attributes[index] = (attributes[index][0], edges[pick(len(edges))])
    order = _permutation(pick, [str(i) for i in range(len(elements))])
    return ("Type", "TYPE")[pick(2)], [elements[int(i)] for i in order]


def render(case: tuple[str, list[Element]]) -> bytes:
    type_attribute, elements = case
    parts = [f'<Rob {type_attribute}="KUKA">']
    for name, attributes, text in elements:
        attrs = "".join(f' {attribute}="{value}"' for attribute, value in attributes)
        parts.append(f"<{name}{attrs}/>" if text is None else f"<{name}{attrs}>{text}</{name}>")
    parts.append("</Rob>")
    return "".join(parts).encode("ascii")


def nominal(case: tuple[str, list[Element]]) -> tuple[str, list[Element]]:
    """The same layout with every value an ordinary one, for a parser to learn first (so the
    variant goes through the learned fast path, not only the generic scanner)."""
    type_attribute, elements = case
    return type_attribute, [
        (
            name,
            [(attribute, "0") for attribute, _ in attributes],
            None if text is None else ("1" if name == "IPOC" else text),
        )
        for name, attributes, text in elements
    ]


def frame_violations(frame: RobotFrame) -> list[str]:
    """Every number of an accepted frame that is outside its bound (empty = the invariant holds)."""
    problems = []
    if not (type(frame.ipoc) is int and 0 <= frame.ipoc <= UINT64_MAX and frame.ipoc_text == str(frame.ipoc)):
        problems.append(f"IPOC {frame.ipoc!r} / {frame.ipoc_text!r}")
    delay = frame.delay_count
    if delay is not None and not (type(delay) is int and 0 <= delay <= RSI_LONG_MAX):
        problems.append(f"Delay {delay!r}")
    for field, limit in _LIMITS.items():
        values = getattr(frame, field)
        if values is not None and (len(values) != 6 or not all(isfinite(v) and abs(v) <= limit for v in values)):
            problems.append(f"{field} {values!r}")
    applied = frame.applied_correction_deg
    if applied is not None and (
        len(applied) != 6
        or all(isnan(v) for v in applied)
        or not all(isnan(v) or (isfinite(v) and abs(v) <= AXIS_VALUE_LIMIT_DEG_OR_MM) for v in applied)
    ):
        problems.append(f"applied_correction_deg {applied!r}")
    return problems


def checked_parse(parse: Callable[[bytes], object], data: bytes) -> object:
    """The frame (invariant checked) or the RsiRejected reason; any other exception escapes."""
    try:
        result = parse(data)
    except RsiRejected as rejected:
        return rejected.reason
    if type(result) is EmptyRobFrame:
        return result
    if type(result) is not RobotFrame:
        raise AssertionError(f"parser returned {type(result).__name__} for {data!r}")
    problems = frame_violations(result)
    if problems:
        raise AssertionError(f"accepted out-of-bounds value(s) {problems} in {data!r}")
    return result


def same_outcome(first: object, second: object) -> bool:
    """Equal frames or reasons; nan (an absent applied axis) compares equal to nan here."""
    return repr(first) == repr(second)
