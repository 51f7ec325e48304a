"""Why the RSI codec refuses a datagram: :class:`RejectReason` and the one exception, :class:`RsiRejected`.

Every parser in rsi/ raises RsiRejected and nothing else for bad input, so a caller needs
one ``except`` and gets a stable reason token for its counters and traces.
"""

from __future__ import annotations

import enum

__all__ = ["RejectReason", "RsiRejected"]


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
