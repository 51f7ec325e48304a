"""atheris harness: the RSI <Rob> parser (generic and learned fast path, with and without the
applied-correction element) and the <Sen> parser.

Invariant (fuzz/rsi_cases.py, also checked by tests/drivers/test_codec_properties.py): a parser either
returns a frame whose every number is within its bound (axes 1e5 deg/mm, Cartesian 1e6,
Delay 0..2**31-1, IPOC 0..2**64-1, finite) or raises RsiRejected, never another exception;
the generic scanner and the learned fast path give the same outcome.

An input whose first byte is odd is read as choices for fuzz.rsi_cases.structured_rob (element
and attribute orders, the CorrAct element, values near and past each bound); the parsers first
learn the same layout with ordinary values, so the variant runs through the fast path. Any
other input (every seed starting with '<') is parsed as raw bytes.
"""

from __future__ import annotations

import math
import sys

import atheris

with atheris.instrument_imports():
    from fuzz.rsi_cases import checked_parse, nominal, render, same_outcome, structured_rob
    from rsi.errors import RsiRejected
    from rsi.rob_parser import RobParser, parse_rob
    from rsi.robot_frame import RobotFrame
    from rsi.robot_side import parse_sen

# Warm parsers that keep learning from raw inputs (bounded to 4 layouts each).
_LEARNED = RobParser()
_LEARNED_APPLIED = RobParser(applied_correction_element="CorrAct")
_COLD_APPLIED = RobParser(learn=False, applied_correction_element="CorrAct")


def _agree(data: bytes, first, second) -> None:
    if not same_outcome(first, second):
        raise AssertionError(f"generic and learned parsers disagree on {data!r}: {first!r} vs {second!r}")


def _structured(data: bytes) -> None:
    provider = atheris.FuzzedDataProvider(data)
    case = structured_rob(lambda n: provider.ConsumeIntInRange(0, n - 1))
    datagram = render(case)
    for element in (None, "CorrAct"):
        warm = RobParser(applied_correction_element=element)
        if isinstance(checked_parse(warm.parse, render(nominal(case))), RobotFrame):
            assert warm.learned_layouts == 1, "an accepted nominal layout was not learned"
        cold = RobParser(learn=False, applied_correction_element=element)
        _agree(datagram, checked_parse(cold.parse, datagram), checked_parse(warm.parse, datagram))


def test_one_input(data: bytes) -> None:
    if data and data[0] & 1:
        _structured(data[1:])
        return
    generic = checked_parse(parse_rob, data)
    _agree(data, generic, checked_parse(_LEARNED.parse, data))
    _agree(data, checked_parse(_COLD_APPLIED.parse, data), checked_parse(_LEARNED_APPLIED.parse, data))
    try:
        reply = parse_sen(data, "ImFree")
    except RsiRejected:
        return
    if not all(math.isfinite(v) for v in reply.correction):
        raise AssertionError(f"non-finite correction accepted in {data!r}")


def main(argv: list[str]) -> None:
    atheris.Setup(argv, test_one_input)
    atheris.Fuzz()


if __name__ == "__main__":
    main(sys.argv)
