"""Write the seed corpus (fuzz/corpus/<target>/) from the codecs themselves.

    python -m fuzz.make_corpus

Seeds are real protocol bytes: <Rob>/<Sen> as the controller and gateway send them (and a few
hostile ones), E201 replies as the adapter sends them, SLO streams as a readhead drives them.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

from control.robot_description import KR210_HOME_DEG
from drivers import biss
from drivers.e201_protocol import FormattedReading, format_formatted_reply, format_position_reply
from rsi.elements import AXIS_ATTRIBUTES, RsiDataType, TextElementSpec
from rsi.rob_layout import RobLayout, UserElementSpec
from rsi.robot_side import RobBuilder
from rsi.sen_reply import SenBuilder, SenLayout

CORPUS = Path(__file__).resolve().parent / "corpus"


def rsi_seeds() -> list[bytes]:
    rob = RobBuilder(RobLayout(elements=("RIst", "AIPos", "ASPos", "Delay")))
    sen = SenBuilder(SenLayout(sentype="ImFree", stop_tag="Stop", settled_tag="Settled"))
    return [
        rob.build(
            4208155,
            rist_mm_deg=[1765, 0, 1784, 0, 90, 0],
            aipos_deg=KR210_HOME_DEG,
            aspos_deg=KR210_HOME_DEG,
            delay_count=0,
        ),
        rob.build(
            2**64 - 1,
            rist_mm_deg=[1e3, -2.5, 3e-3, 0, 0, 0],
            aipos_deg=KR210_HOME_DEG,
            aspos_deg=KR210_HOME_DEG,
            delay_count=7,
        ),
        b'<Rob TYPE="Sim">\n<AIPos A6="6" A5="5" A4="4" A3="3" A2="2" A1="1"/>\n'
        b'<Tech C11="0.5" C12="-1"/><DiL>125</DiL><Delay D="12"/><IPOC>99</IPOC></Rob>\n',
        b'<Rob Type="KUKA"><IPOC>0</IPOC></Rob>',
        b"<Rob Type='KUKA'></Rob>",
        b"<?xml version='1.0'?><!DOCTYPE r [<!ENTITY x 'y'>]><Rob><IPOC>1</IPOC></Rob>",
        sen.build([0.0001, -0.00035, 0.00002, 0.0, 0.0, 0.0], "4208155", stop=False, settled=True),
        *bound_seeds(),
    ]


def bound_seeds() -> list[bytes]:
    """Datagrams at and just past each bound, the applied-correction echo and odd attribute
    orders; and structured-mode inputs (first byte odd, see fuzz/fuzz_rsi.py)."""
    corr_act = UserElementSpec("CorrAct", tuple(TextElementSpec(a, RsiDataType.DOUBLE) for a in AXIS_ATTRIBUTES))
    echo = RobBuilder(
        RobLayout(
            elements=("RIst", "AIPos", "ASPos", "CorrAct", "Delay"),
            user_elements=(corr_act,),
            attribute_order="alphabetical",
            decimals=None,
            applied_correction_element="CorrAct",
        )
    )
    at_bounds = echo.build(
        2**64 - 1,
        rist_mm_deg=[1e6, -1e6, 0, 0, 90, 0],
        aipos_deg=[1e5, -1e5, 0, 0, 0, 0],
        aspos_deg=KR210_HOME_DEG,
        delay_count=2**31 - 1,
        applied_correction_deg=[0.0125, -5.0, 0, 0, 0, 0],
    )
    past = [
        at_bounds.replace(b'D="2147483647"', b'D="2147483648"'),
        at_bounds.replace(b'A1="100000.0"', b'A1="100000.000001"', 1),
        at_bounds.replace(b'X="1000000.0"', b'X="1e300"'),
    ]
    subset = (
        b'<Rob Type="KUKA"><AIPos A6="0" A5="0" A4="0" A3="90" A2="-90" A1="0"/>'
        b'<CorrAct A3="0.001" A1="-0.002"/><Delay D="0"/><IPOC>1000</IPOC></Rob>'
    )
    structured = [b"\x01" + bytes(range(64)), b"\x03" + bytes([2] * 64), b"\x05" + bytes(range(255, 191, -1))]
    return [at_bounds, *past, subset, *structured]


def e201_seeds() -> list[bytes]:
    seeds = []
    for bits, position, error, warning in (
        (26, 0x1234567, False, False),
        (32, 0xFFFFFFFF, True, False),
        (36, 1 << 24, False, True),
        (1, 1, False, False),
    ):
        word = biss.encode(position, bits, error=error, warning=warning)
        seeds.append(bytes([bits - 1]) + format_position_reply(word, bits))
    seeds.append(bytes([25]) + format_formatted_reply(FormattedReading(0, 0x1234, False, True, False)))
    seeds.append(bytes([25]) + b"ZZZZ\r\n4M12SA>")
    return seeds


def slo_seeds() -> list[bytes]:
    seeds = []
    for bits, position, ack in ((26, 0x2ABCDEF, 1), (32, 0, 3), (36, (1 << 36) - 1, 10), (1, 1, 1)):
        seeds.append(bytes([bits - 1]) + biss.slo_encode(position, bits, ack_bits=ack))
    return seeds


def main() -> int:
    for target, seeds in (("rsi", rsi_seeds()), ("e201", e201_seeds()), ("slo", slo_seeds())):
        directory = CORPUS / target
        directory.mkdir(parents=True, exist_ok=True)
        for seed in seeds:
            (directory / hashlib.sha1(seed).hexdigest()).write_bytes(seed)
        print(f"{target}: {len(seeds)} seeds in {directory}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
