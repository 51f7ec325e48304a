"""Physical bounds of every number in <Rob>: the generic scanner and the learned fast path
refuse an out-of-range value with a typed reason, and whatever passes fits the status block."""

from __future__ import annotations

import pytest

from rsi.elements import AXIS_VALUE_LIMIT_DEG_OR_MM, RSI_LONG_MAX, UINT64_MAX
from rsi.errors import RejectReason, RsiRejected
from rsi.rob_parser import RobParser
from gateway.ipc.status_block import COUNTER_NAMES, N_BUCKETS, StatusBlock

BASE = (
    '<Rob Type="KUKA"><RIst X="{x}" Y="0.0" Z="1784.0" A="0.0" B="90.0" C="0.0"/>'
    '<RSol X="1765.0" Y="0.0" Z="1784.0" A="0.0" B="90.0" C="{c}"/>'
    '<AIPos A1="{a1}" A2="-90.0" A3="90.0" A4="0.0" A5="0.0" A6="0.0"/>'
    '<ASPos A1="0.0" A2="-90.0" A3="90.0" A4="0.0" A5="0.0" A6="{a6}"/>'
    '<EIPos E1="{e1}" E2="0" E3="0" E4="0" E5="0" E6="0"/>'
    '<Delay D="{delay}"/><IPOC>{ipoc}</IPOC></Rob>'
)
NOMINAL = dict(x="1765.0", c="0.0", a1="0.0", a6="0.0", e1="0.0", delay="0", ipoc="4208155")


def datagram(**values: str) -> bytes:
    return BASE.format(**{**NOMINAL, **values}).encode()


def warm_parser() -> RobParser:
    parser = RobParser()
    parser.parse(datagram())
    assert parser.learned_layouts == 1
    return parser


AT_BOUNDS = [
    dict(delay=str(RSI_LONG_MAX)),
    dict(ipoc=str(UINT64_MAX)),
    dict(ipoc="0"),
    dict(a1=repr(AXIS_VALUE_LIMIT_DEG_OR_MM), a6=repr(-AXIS_VALUE_LIMIT_DEG_OR_MM)),
    dict(e1="-1e5"),
    dict(x="1e6", c="-1000000"),
]


@pytest.mark.parametrize("values", AT_BOUNDS)
def test_values_at_the_bound_are_accepted_on_both_paths(values: dict[str, str]) -> None:
    cold = RobParser(learn=False).parse(datagram(**values))
    warm = warm_parser()
    layout = warm._layouts[0]
    # The fast path itself accepts it (no fallback) and agrees with the generic scanner.
    assert layout.frame(datagram(**values).decode()) == cold
    assert warm.parse(datagram(**values)) == cold


PAST_BOUNDS = [
    (dict(delay=str(RSI_LONG_MAX + 1)), RejectReason.OUT_OF_RANGE, "Delay"),  # crashed struct 'i' before
    (dict(delay="99999999999999999999"), RejectReason.OUT_OF_RANGE, "Delay"),
    (dict(delay="-1"), RejectReason.BAD_NUMBER, "Delay"),
    (dict(ipoc=str(UINT64_MAX + 1)), RejectReason.BAD_IPOC, "IPOC"),
    (dict(a1="100000.000001"), RejectReason.OUT_OF_RANGE, "AIPos"),
    (dict(a1="1e300"), RejectReason.OUT_OF_RANGE, "AIPos"),
    (dict(a6="-1e20"), RejectReason.OUT_OF_RANGE, "ASPos"),
    (dict(e1="1e6"), RejectReason.OUT_OF_RANGE, "EIPos"),
    (dict(x="1000000.5"), RejectReason.OUT_OF_RANGE, "RIst"),
    (dict(c="-1e7"), RejectReason.OUT_OF_RANGE, "RSol"),
    (dict(a1="1e400"), RejectReason.NON_FINITE, "AIPos"),
]


@pytest.mark.parametrize("values, reason, element", PAST_BOUNDS)
def test_values_past_the_bound_are_typed_rejections_on_both_paths(
    values: dict[str, str], reason: RejectReason, element: str
) -> None:
    bad = datagram(**values)
    warm = warm_parser()
    # The learned layout must not build a frame from it: it falls back to the generic scanner.
    assert warm._layouts[0].frame(bad.decode()) is None
    for parser in (RobParser(learn=False), warm):
        with pytest.raises(RsiRejected) as info:
            parser.parse(bad)
        assert info.value.reason is reason
        assert element in info.value.detail


def test_largest_accepted_values_fit_the_status_block() -> None:
    """Whatever the codec lets through, the loop can publish: Delay packs as 'i', IPOC as 'Q'."""
    frame = RobParser().parse(datagram(delay=str(RSI_LONG_MAX), ipoc=str(UINT64_MAX)))
    block = StatusBlock.create()
    try:
        joints = [(0.0, AXIS_VALUE_LIMIT_DEG_OR_MM, -1, 0)] * 6
        block.write(
            1,
            frame.ipoc,
            1,
            True,
            False,
            0xFFFF,
            frame.delay_count,
            [2**64 - 1] * len(COUNTER_NAMES),
            joints,
            [0] * N_BUCKETS,
        )
        status = block.read()
        assert status.last_ipoc == UINT64_MAX and status.robot_delay == RSI_LONG_MAX
    finally:
        block.close()
