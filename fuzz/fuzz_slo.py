"""atheris harness: the BiSS-C SLO bit-stream decoder.

The first byte picks the position width (1..48 bits); each further byte is one sampled SLO
level (0/1; any other value must give INVALID_BIT). slo_decode must never raise; an OK result
must be a frame that re-encodes to the decoded word.
"""

from __future__ import annotations

import sys

import atheris

with atheris.instrument_imports():
    from drivers import biss


def test_one_input(data: bytes) -> None:
    if not data:
        return
    bits = data[0] % 48 + 1
    stream = data[1:]
    result = biss.slo_decode(stream, bits)
    if any(b > 1 for b in stream):
        if result.status is not biss.SloStatus.INVALID_BIT:
            raise AssertionError(f"non-binary sample accepted: {result.status}")
        return
    if result.ok:
        reading = result.reading
        word = biss.encode(reading.position, bits, error=reading.error, warning=reading.warning)
        if word != result.word:
            raise AssertionError(f"OK frame {result.word:#x} does not re-encode ({word:#x})")


def main(argv: list[str]) -> None:
    atheris.Setup(argv, test_one_input)
    atheris.Fuzz()


if __name__ == "__main__":
    main(sys.argv)
