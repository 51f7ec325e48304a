"""atheris harness: the RSI <Rob> parser (generic and learned fast path) and the <Sen> parser.

Only RsiRejected may leave the parsers; when both <Rob> paths accept a datagram they must give
the same frame, and every accepted number must be finite.
"""

from __future__ import annotations

import math
import sys

import atheris

with atheris.instrument_imports():
    from gateway.rsi import EmptyRobFrame, RobParser, RsiRejected, parse_rob, parse_sen

_LEARNED = RobParser()


def _finite(values) -> bool:
    return values is None or all(math.isfinite(v) for v in values)


def test_one_input(data: bytes) -> None:
    try:
        generic = parse_rob(data)
    except RsiRejected:
        generic = None
    try:
        learned = _LEARNED.parse(data)
    except RsiRejected:
        learned = None
    if (generic is None) != (learned is None):
        raise AssertionError(f"generic and learned parsers disagree on {data!r}: {generic!r} vs {learned!r}")
    if generic is not None and not isinstance(generic, EmptyRobFrame):
        if generic != learned:
            raise AssertionError(f"generic and learned frames differ for {data!r}")
        for values in (generic.rist_mm_deg, generic.rsol_mm_deg, generic.aipos_deg, generic.aspos_deg,
                       generic.eipos_deg_or_mm):
            if not _finite(values):
                raise AssertionError(f"non-finite value accepted in {data!r}")
        if not 0 <= generic.ipoc < 2**64:
            raise AssertionError(f"IPOC out of range accepted in {data!r}")
    try:
        reply = parse_sen(data, "ImFree")
    except RsiRejected:
        return
    if not _finite(reply.correction):
        raise AssertionError(f"non-finite correction accepted in {data!r}")


def main(argv: list[str]) -> None:
    atheris.Setup(argv, test_one_input)
    atheris.Fuzz()


if __name__ == "__main__":
    main(sys.argv)
