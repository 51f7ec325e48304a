"""The strict RSI codec: parsing <Rob>, building <Sen>, and the robot-side pair."""

from __future__ import annotations

import locale

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from control.robot_description import KR210_HOME_DEG
from control.joints import joint_index
from rsi.elements import (
    AXIS_ATTRIBUTES,
    AXIS_VALUE_LIMIT_DEG_OR_MM,
    UINT64_MAX,
    RsiDataType,
    TextElementSpec,
    axis_index,
    axis_joint,
)
from rsi.errors import RejectReason, RsiRejected
from rsi.rob_layout import RobLayout, UserElementSpec
from rsi.rob_parser import RobParser, parse_rob
from rsi.robot_frame import EmptyRobFrame, RobotFrame
from rsi.robot_side import RobBuilder, build_rob, parse_sen
from rsi.sen_reply import SenBuilder, SenLayout, build_sen
from rsi.xml_scan import parse_strict_float

EXAMPLE_ROB = (
    b'<Rob Type="KUKA"><RIst X="1765.0" Y="0.0" Z="1784.0" A="0.0" B="90.0" C="0.0"/>'
    b'<AIPos A1="0.0" A2="-90.0" A3="90.0" A4="0.0" A5="0.0" A6="0.0"/>'
    b'<ASPos A1="0.0" A2="-90.0" A3="90.0" A4="0.0" A5="0.0" A6="0.0"/>'
    b'<Delay D="0"/><IPOC>4208155</IPOC></Rob>'
)
EXAMPLE_SEN = (
    b'<Sen Type="ImFree"><AKorr A1="0.000100" A2="-0.000350" A3="0.000020" A4="0.000000" '
    b'A5="0.000000" A6="0.000000"/><IPOC>4208155</IPOC></Sen>'
)
AXES6 = ' A1="1" A2="2" A3="3" A4="4" A5="5" A6="6"'


def rob(body: str, root: str = '<Rob Type="KUKA">') -> bytes:
    return f"{root}{body}</Rob>".encode()


def aipos(attrs: str = AXES6) -> str:
    return f"<AIPos{attrs}/>"


def reject_reason(datagram: bytes, **kwargs) -> RejectReason:
    with pytest.raises(RsiRejected) as info:
        RobParser(**kwargs).parse(datagram)
    return info.value.reason


# ---- accepting ------------------------------------------------------------------------


def test_example_packet_values() -> None:
    frame = parse_rob(EXAMPLE_ROB)
    assert isinstance(frame, RobotFrame)
    assert frame.type_name == "KUKA"
    assert frame.ipoc == 4208155 and frame.ipoc_text == "4208155"
    assert frame.rist_mm_deg == (1765.0, 0.0, 1784.0, 0.0, 90.0, 0.0)
    assert frame.aipos_deg == KR210_HOME_DEG
    assert frame.aspos_deg == KR210_HOME_DEG
    assert frame.rsol_mm_deg is None and frame.eipos_deg_or_mm is None
    assert frame.delay_count == 0
    assert dict(frame.user_elements) == {}


def test_learned_fast_path_gives_the_same_frame() -> None:
    parser = RobParser()
    first = parser.parse(EXAMPLE_ROB)
    assert parser.learned_layouts == 1
    second = parser.parse(EXAMPLE_ROB.replace(b"4208155", b"4208156").replace(b'A2="-90.0"', b'A2="-89.5"'))
    assert second.ipoc == 4208156
    assert second.aipos_deg == (0.0, -89.5, 90.0, 0.0, 0.0, 0.0)
    assert second.aspos_deg == (0.0, -89.5, 90.0, 0.0, 0.0, 0.0)
    assert second.rist_mm_deg == first.rist_mm_deg
    assert parser.learned_layouts == 1


@pytest.mark.parametrize("learn", [False, True])
def test_learned_layout_still_rejects_bad_values(learn: bool) -> None:
    parser = RobParser(learn=learn)
    parser.parse(EXAMPLE_ROB)
    cases = {
        b'A1="nan"': RejectReason.BAD_NUMBER,
        b'A1="1e999"': RejectReason.NON_FINITE,
        b'A1="' + b"9" * 400 + b'"': RejectReason.NON_FINITE,
    }
    for replacement, reason in cases.items():
        bad = EXAMPLE_ROB.replace(b'A1="0.0"', replacement, 1)
        with pytest.raises(RsiRejected) as info:
            parser.parse(bad)
        assert info.value.reason is reason
    with pytest.raises(RsiRejected) as info:
        parser.parse(EXAMPLE_ROB.replace(b"4208155", b"18446744073709551616"))
    assert info.value.reason is RejectReason.BAD_IPOC


def test_type_spelling_attribute_order_and_number_formats() -> None:
    body = '<AIPos A6="6.4" A5="5.32000" A4="-0.0" A3="0.00" A2="+1" A1="1e-05"/><IPOC>7</IPOC>'
    frame = parse_rob(rob(body, '<Rob TYPE="Sim">'))
    assert frame.type_name == "Sim"
    assert frame.aipos_deg == (1e-05, 1.0, 0.0, -0.0, 5.32, 6.4)


def test_whitespace_quotes_and_long_form_elements() -> None:
    datagram = (
        b'\r\n<Rob  Type = \'KUKA\' >\n  <AIPos A1=\'1\' A2="2" A3="3"\tA4="4" A5="5" A6="6" >'
        b"</AIPos>\n  <Delay D='3' />\n  <IPOC>0</IPOC >\n</Rob >\n"
    )
    frame = parse_rob(datagram)
    assert frame.aipos_deg == (1.0, 2.0, 3.0, 4.0, 5.0, 6.0)
    assert frame.delay_count == 3 and frame.ipoc == 0


def test_user_elements_kept_by_name_or_rejected_by_option() -> None:
    body = '<Tech C11="0.5" C12="x"/><ProgStatus R="1"/><DiL>125</DiL><IPOC>9</IPOC>'
    frame = parse_rob(rob(body))
    assert frame.user_elements["Tech"].attributes == {"C11": "0.5", "C12": "x"}
    assert frame.user_elements["ProgStatus"].attributes == {"R": "1"}
    assert frame.user_elements["DiL"].text == "125"
    assert frame.user_elements["DiL"].attributes == {}
    assert reject_reason(rob(body), reject_unknown_elements=True) is RejectReason.UNKNOWN_ELEMENT


@pytest.mark.parametrize(
    "datagram",
    [b'<Rob TYPE="KUKA"></Rob>', b'<Rob Type="KUKA"/>', b"<Rob/>", b"<Rob>\n</Rob>"],
)
def test_empty_first_frame_is_a_distinct_result(datagram: bytes) -> None:
    result = parse_rob(datagram)
    assert isinstance(result, EmptyRobFrame)


def test_ipoc_extremes() -> None:
    assert parse_rob(rob(f"<IPOC>{UINT64_MAX}</IPOC>")).ipoc == UINT64_MAX
    assert parse_rob(rob("<IPOC>0</IPOC>")).ipoc == 0


# ---- rejecting: every reason ----------------------------------------------------------


REJECTIONS = [
    (EXAMPLE_ROB + b" " * 4000, RejectReason.OVERSIZE),
    (b"", RejectReason.EMPTY),
    (rob(aipos(' A1="\u0661" A2="2" A3="3" A4="4" A5="5" A6="6"') + "<IPOC>1</IPOC>"), RejectReason.NON_ASCII),
    (rob("<IPOC>\u0661\u0662</IPOC>"), RejectReason.NON_ASCII),
    (rob("<IPOC>1</IPOC>\x00"), RejectReason.CONTROL_CHARACTER),
    (b'<!DOCTYPE Rob [<!ENTITY x "1">]><Rob Type="K"><IPOC>&x;</IPOC></Rob>', RejectReason.DTD),
    (rob("<IPOC>1</IPOC>").replace(b"KUKA", b"&amp;"), RejectReason.ENTITY),
    (rob("<IPOC>&#49;</IPOC>"), RejectReason.ENTITY),
    (b'<?xml version="1.0"?>' + EXAMPLE_ROB, RejectReason.PROCESSING_INSTRUCTION),
    (rob("<?pi x?><IPOC>1</IPOC>"), RejectReason.PROCESSING_INSTRUCTION),
    (rob("<!-- hi --><IPOC>1</IPOC>"), RejectReason.COMMENT),
    (rob("<IPOC><![CDATA[1]]></IPOC>"), RejectReason.CDATA),
    (b'<Rob Type="KUKA"><IPOC>1</IPOC>', RejectReason.MALFORMED),
    (rob("<IPOC>1</IPOCX>"), RejectReason.MALFORMED),
    (EXAMPLE_ROB + EXAMPLE_ROB, RejectReason.MALFORMED),
    (EXAMPLE_ROB + b"x", RejectReason.MALFORMED),
    (rob('<AIPos A1="1/>'), RejectReason.MALFORMED),
    (EXAMPLE_SEN, RejectReason.WRONG_ROOT),
    (rob('<Tech><C11 v="1"/></Tech><IPOC>1</IPOC>'), RejectReason.NESTING_TOO_DEEP),
    (rob("".join(f"<U{i}/>" for i in range(97)) + "<IPOC>1</IPOC>"), RejectReason.TOO_MANY_ELEMENTS),
    (rob(aipos() + aipos() + "<IPOC>1</IPOC>"), RejectReason.DUPLICATE_ELEMENT),
    (rob("<IPOC>1</IPOC><IPOC>1</IPOC>"), RejectReason.DUPLICATE_ELEMENT),
    (rob("<X/><X/><IPOC>1</IPOC>"), RejectReason.DUPLICATE_ELEMENT),
    (rob('<Delay D="1"/><Delay D="1"/><IPOC>1</IPOC>'), RejectReason.DUPLICATE_ELEMENT),
    (rob(aipos(AXES6 + ' A1="1"') + "<IPOC>1</IPOC>"), RejectReason.DUPLICATE_ATTRIBUTE),
    (rob("<IPOC>1</IPOC>", '<Rob Type="A" TYPE="B">'), RejectReason.DUPLICATE_ATTRIBUTE),
    (rob('<X a="1" a="2"/><IPOC>1</IPOC>'), RejectReason.DUPLICATE_ATTRIBUTE),
    (rob(aipos(' A1="1" A2="2" A3="3" A4="4" A5="5"') + "<IPOC>1</IPOC>"), RejectReason.MISSING_ATTRIBUTE),
    (rob("<IPOC>1</IPOC>", "<Rob>"), RejectReason.MISSING_ATTRIBUTE),
    (rob("<Delay/><IPOC>1</IPOC>"), RejectReason.MISSING_ATTRIBUTE),
    (rob(aipos(AXES6 + ' A7="7"') + "<IPOC>1</IPOC>"), RejectReason.UNEXPECTED_ATTRIBUTE),
    (rob("<IPOC>1</IPOC>", '<Rob Type="K" Version="2">'), RejectReason.UNEXPECTED_ATTRIBUTE),
    (rob('<IPOC n="1">1</IPOC>'), RejectReason.UNEXPECTED_ATTRIBUTE),
    (rob(f"<AIPos{AXES6}>5</AIPos><IPOC>1</IPOC>"), RejectReason.UNEXPECTED_TEXT),
    (rob(aipos() + "<IPOC>1</IPOC>").replace(b'A3="3"', b'A3="1,5"'), RejectReason.BAD_NUMBER),
    (rob('<Delay D="-1"/><IPOC>1</IPOC>'), RejectReason.BAD_NUMBER),
    (rob(aipos() + "<IPOC>1</IPOC>").replace(b'A3="3"', b'A3="1e400"'), RejectReason.NON_FINITE),
    (rob(aipos()), RejectReason.MISSING_IPOC),
    (rob('<Delay D="0"/>'), RejectReason.MISSING_IPOC),
    (rob("<IPOC/>"), RejectReason.BAD_IPOC),
]


@pytest.mark.parametrize("datagram, reason", REJECTIONS)
def test_each_rejection_reason(datagram: bytes, reason: RejectReason) -> None:
    assert reject_reason(datagram) is reason
    # The detail names something; the message carries the reason token.
    with pytest.raises(RsiRejected) as info:
        parse_rob(datagram)
    assert info.value.detail and str(info.value).startswith(reason.value)


def test_element_cap_is_configurable() -> None:
    many = rob("".join(f"<U{i}/>" for i in range(10)) + "<IPOC>1</IPOC>")
    assert len(parse_rob(many).user_elements) == 10
    assert reject_reason(many, max_elements=10) is RejectReason.TOO_MANY_ELEMENTS
    with pytest.raises(RsiRejected) as info:
        parse_sen(EXAMPLE_SEN, "ImFree", max_elements=1)
    assert info.value.reason is RejectReason.TOO_MANY_ELEMENTS


def test_size_cap_is_configurable() -> None:
    assert reject_reason(EXAMPLE_ROB, max_bytes=100) is RejectReason.OVERSIZE
    assert parse_rob(EXAMPLE_ROB, max_bytes=len(EXAMPLE_ROB)).ipoc == 4208155


@pytest.mark.parametrize(
    "number",
    [
        "nan",
        "NaN",
        "inf",
        "-inf",
        "Infinity",
        "1_0",
        " 1.0",
        "1.0 ",
        "1.",
        ".5",
        "0x10",
        "1e",
        "--1",
        "",
        "\u0661",
        "1d0",
        "+-1",
    ],
)
def test_non_strict_numbers(number: str) -> None:
    body = aipos(AXES6.replace('A4="4"', f'A4="{number}"')) + "<IPOC>1</IPOC>"
    assert reject_reason(rob(body)) in (RejectReason.BAD_NUMBER, RejectReason.NON_ASCII)
    with pytest.raises(RsiRejected):
        parse_strict_float(number)


@pytest.mark.parametrize(
    "ipoc", ["-1", "+1", "1.0", " 1", "1 ", "01", "1e3", "18446744073709551616", "abc", "99999999999999999999999"]
)
def test_bad_ipoc(ipoc: str) -> None:
    assert reject_reason(rob(f"<IPOC>{ipoc}</IPOC>")) is RejectReason.BAD_IPOC


def test_parse_strict_float_accepts_strict_forms() -> None:
    assert parse_strict_float("-12.5e-3") == -0.0125
    assert parse_strict_float("7") == 7.0


def test_learning_is_bounded() -> None:
    parser = RobParser(max_layouts=2)
    for index in range(10):
        parser.parse(rob(f"<U{index}/><IPOC>1</IPOC>"))
    assert parser.learned_layouts == 2


def test_accepts_bytearray_and_memoryview() -> None:
    buffer = bytearray(4096)
    buffer[: len(EXAMPLE_ROB)] = EXAMPLE_ROB
    view = memoryview(buffer)[: len(EXAMPLE_ROB)]
    assert parse_rob(view) == parse_rob(bytes(view)) == parse_rob(bytearray(EXAMPLE_ROB))


def test_rejects_non_bytes_input() -> None:
    with pytest.raises(RsiRejected) as info:
        parse_rob("<Rob/>")  # type: ignore[arg-type]
    assert info.value.reason is RejectReason.MALFORMED


# ---- building <Sen> ---------------------------------------------------------------------


def test_build_sen_matches_the_reference_example() -> None:
    datagram = build_sen("ImFree", (0.0001, -0.00035, 0.00002, 0.0, 0.0, 0.0), "4208155")
    assert datagram == EXAMPLE_SEN


def test_sen_builder_layout_options() -> None:
    builder = SenBuilder(
        SenLayout(
            "Gw",
            "AKorr",
            decimals=4,
            stop_tag="Stop",
            settled_tag="Settled",
            text_elements=(
                TextElementSpec("DiO", RsiDataType.LONG),
                TextElementSpec("Gain", RsiDataType.DOUBLE),
                TextElementSpec("Msg", RsiDataType.STRING),
            ),
        )
    )
    datagram = builder.build((1, 2, 3, -0.5, 0.25, 1e-5), "12", stop=True, settled=False, text_values=(125, 0.5, "ok"))
    assert datagram == (
        b'<Sen Type="Gw"><AKorr A1="1.0000" A2="2.0000" A3="3.0000" A4="-0.5000" A5="0.2500" '
        b'A6="0.0000"/><Stop>1</Stop><Settled>0</Settled><DiO>125</DiO><Gain>0.5000</Gain>'
        b"<Msg>ok</Msg><IPOC>12</IPOC></Sen>"
    )
    ak = SenBuilder(SenLayout("Gw", "AK")).build([0.0] * 6, "1")
    assert ak.startswith(b'<Sen Type="Gw"><AK A1="0.000000"')


@pytest.mark.parametrize(
    "correction, ipoc, message",
    [
        ([0.0] * 5, "1", "expects 6"),
        ([0.0] * 5 + [float("nan")], "1", "A6=nan"),
        ([float("inf")] + [0.0] * 5, "1", "A1=inf"),
        ([0.0] * 6, "-1", "plain ASCII digits"),
        ([0.0] * 6, "\u0661", "plain ASCII digits"),
        ([0.0] * 6, 17, "plain ASCII digits"),
    ],
)
def test_sen_builder_refuses_bad_input(correction, ipoc, message) -> None:
    with pytest.raises(ValueError, match=message):
        SenBuilder(SenLayout("ImFree")).build(correction, ipoc)


@pytest.mark.parametrize(
    "layout, message",
    [
        (SenLayout('Im"Free'), "SENTYPE"),
        (SenLayout("ImFree", "Korr"), "no default attribute names"),
        (SenLayout("ImFree", "RKorr"), "RKorr is a Cartesian correction"),
        (SenLayout("ImFree", "EKorr"), "EKorr is an external-axis correction"),
        (SenLayout("ImFree", "EK"), "EK is an external-axis correction"),
        (SenLayout("ImFree", "AKorr", ("A1", "X")), "AKorr.X is not a joint axis"),
        (SenLayout("ImFree", "AKorr", ("A1", "A7")), "AKorr.A7 is not a joint axis"),
        (SenLayout("ImFree", "AKorr", ("A1", "A2", "A1")), "unique"),
        (SenLayout("ImFree", decimals=20), "decimals"),
        (SenLayout("ImFree", stop_tag="IPOC"), "unique"),
        (SenLayout("ImFree", stop_tag="X", settled_tag="X"), "unique"),
    ],
)
def test_sen_layout_validation(layout: SenLayout, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        SenBuilder(layout)


def test_build_axes_fills_each_attribute_from_its_own_joint() -> None:
    """The RECEIVE list may name the axes in any order: A1's value must never go out as A3."""
    by_axis = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6)
    shuffled = SenBuilder(SenLayout("ImFree", "AKorr", ("A3", "A2", "A1", "A6", "A5", "A4")))
    assert shuffled.corrected_joints == (3, 2, 1, 6, 5, 4)
    datagram = shuffled.build_axes(by_axis, "7")
    assert datagram.startswith(
        b'<Sen Type="ImFree"><AKorr A3="0.300000" A2="0.200000" A1="0.100000" A6="0.600000" '
        b'A5="0.500000" A4="0.400000"/>'
    )
    reply = parse_sen(datagram, "ImFree", "AKorr", ("A1", "A2", "A3", "A4", "A5", "A6"))
    assert reply.correction == by_axis  # read back by name: every axis got its own value
    subset = SenBuilder(SenLayout("ImFree", "AK", ("A1", "A2", "A3"), stop_tag="Stop"))
    assert subset.corrected_joints == (1, 2, 3)
    assert subset.build_axes(by_axis, "8", stop=True) == (
        b'<Sen Type="ImFree"><AK A1="0.100000" A2="0.200000" A3="0.300000"/><Stop>1</Stop><IPOC>8</IPOC></Sen>'
    )
    # Only the carried joints are checked: a nan on a joint the robot does not receive is
    # not sent; one on a carried joint is refused, naming the attribute.
    assert subset.build_axes((0.0, 0.0, 0.0, float("nan"), 0.0, 0.0), "9")
    with pytest.raises(ValueError, match="A2=nan"):
        subset.build_axes((0.0, float("nan"), 0.0, 0.0, 0.0, 0.0), "9")
    with pytest.raises(ValueError, match="expected 6"):
        subset.build_axes((0.0, 0.0, 0.0), "9")
    # build() stays positional, in attribute order.
    assert shuffled.build((3, 2, 1, 6, 5, 4), "7") == shuffled.build_axes((1, 2, 3, 4, 5, 6), "7")


def test_axis_numbering_counts_joints_from_one() -> None:
    """rsi's own joint numbering (it imports nothing of control/) agrees with control.joints."""
    assert [axis_joint(axis) for axis in AXIS_ATTRIBUTES] == [1, 2, 3, 4, 5, 6]
    assert [AXIS_ATTRIBUTES[axis_index(joint)] for joint in (1, 2, 3, 4, 5, 6)] == list(AXIS_ATTRIBUTES)
    assert [axis_index(joint) for joint in (1, 2, 3, 4, 5, 6)] == [joint_index(joint) for joint in (1, 2, 3, 4, 5, 6)]
    for bad_joint in (0, 7, -1, True, 1.0, "1"):
        with pytest.raises(ValueError, match="is not a joint number 1..6"):
            axis_index(bad_joint)  # type: ignore[arg-type]
    for bad_axis in ("A0", "A7", "a1", "X", "E1"):
        with pytest.raises(ValueError, match="is not one of A1 A2 A3 A4 A5 A6"):
            axis_joint(bad_axis)


def test_sen_numbers_ignore_the_locale() -> None:
    comma_locale = None
    for name in ("de_DE.UTF-8", "de_DE.utf8", "fr_FR.UTF-8", "de_DE"):
        try:
            locale.setlocale(locale.LC_NUMERIC, name)
            comma_locale = name
            break
        except locale.Error:
            continue
    if comma_locale is None:
        pytest.skip("no locale with a decimal comma installed")
    try:
        assert locale.localeconv()["decimal_point"] == ","
        datagram = build_sen("ImFree", (1.5, 0, 0, 0, 0, 0), "1")
        assert b'A1="1.500000"' in datagram
    finally:
        locale.setlocale(locale.LC_NUMERIC, "C")


# ---- robot side: <Rob> building and <Sen> checking ------------------------------------------


def test_build_rob_parse_rob_round_trip_exact_with_repr() -> None:
    layout = RobLayout(
        elements=("RIst", "RSol", "AIPos", "ASPos", "EIPos", "Delay", "Digout"),
        user_elements=(UserElementSpec("Digout", (TextElementSpec("o1", RsiDataType.BOOL),)),),
        type_attribute="TYPE",
        attribute_order="alphabetical",
        decimals=None,
    )
    values = dict(
        rist_mm_deg=(1765.123456789, -0.1, 1784.0, 179.9, 89.99999, -45.0),
        rsol_mm_deg=(1.0, 2.0, 3.0, 4.0, 5.0, 6.0),
        aipos_deg=(0.1, -90.000001, 90.5, 1e-7, -2.5, 350.0),
        aspos_deg=(0.2, -90.0, 90.0, 0.0, 0.0, 0.0),
        eipos_deg_or_mm=(1000.5, 0, 0, 0, 0, 0),
    )
    datagram = build_rob(layout, 987654321, delay_count=4, user_values={"Digout.o1": True}, **values)
    assert datagram.startswith(b'<Rob TYPE="KUKA"><RIst A="179.9" B="89.99999" C="-45.0" X=')
    frame = parse_rob(datagram)
    assert frame.ipoc == 987654321 and frame.delay_count == 4
    assert frame.rist_mm_deg == values["rist_mm_deg"]
    assert frame.aipos_deg == values["aipos_deg"]
    assert frame.eipos_deg_or_mm == (1000.5, 0.0, 0.0, 0.0, 0.0, 0.0)
    assert frame.user_elements["Digout"].attributes == {"o1": "1"}


def test_rob_builder_refuses_bad_input() -> None:
    builder = RobBuilder(RobLayout())
    with pytest.raises(ValueError, match="RIst"):
        builder.build(1, aipos_deg=[0] * 6, aspos_deg=[0] * 6)
    with pytest.raises(ValueError, match="finite"):
        builder.build(1, rist_mm_deg=[float("nan")] * 6, aipos_deg=[0] * 6, aspos_deg=[0] * 6)
    with pytest.raises(ValueError, match="IPOC"):
        builder.build(-1, rist_mm_deg=[0] * 6, aipos_deg=[0] * 6, aspos_deg=[0] * 6)
    with pytest.raises(ValueError, match="neither built in"):
        RobBuilder(RobLayout(elements=("Foo",)))


TEXT_TYPES = {"Stop": RsiDataType.BOOL, "Settled": RsiDataType.BOOL, "DiO": RsiDataType.LONG}


def test_build_sen_parse_sen_round_trip_with_text_elements() -> None:
    builder = SenBuilder(
        SenLayout(
            "ImFree", stop_tag="Stop", settled_tag="Settled", text_elements=(TextElementSpec("DiO", RsiDataType.LONG),)
        )
    )
    datagram = builder.build((0.5, -0.25, 0, 0, 0, 1.125), "42", stop=False, settled=True, text_values=(-7,))
    reply = parse_sen(datagram, "ImFree", "AKorr", text_elements=TEXT_TYPES, expected_ipoc_text="42")
    assert reply.correction == (0.5, -0.25, 0.0, 0.0, 0.0, 1.125)
    assert reply.ipoc == 42 and reply.ipoc_text == "42" and reply.sentype == "ImFree"
    assert reply.text_values == {"Stop": False, "Settled": True, "DiO": -7}


SEN_REJECTIONS = [
    (EXAMPLE_SEN.replace(b"ImFree", b"Other"), RejectReason.WRONG_SENTYPE),
    (EXAMPLE_SEN.replace(b"Type=", b"TYPE="), RejectReason.MISSING_ATTRIBUTE),
    (b'<Sen Type="ImFree"><IPOC>4208155</IPOC></Sen>', RejectReason.MISSING_ELEMENT),
    (EXAMPLE_SEN.replace(b"AKorr", b"AK"), RejectReason.UNKNOWN_ELEMENT),
    (EXAMPLE_SEN.replace(b"<IPOC>4208155</IPOC>", b""), RejectReason.MISSING_IPOC),
    (EXAMPLE_SEN.replace(b"4208155", b"4208154"), RejectReason.IPOC_MISMATCH),
    (EXAMPLE_SEN.replace(b'A2="-0.000350"', b'A2="nan"'), RejectReason.BAD_NUMBER),
    (EXAMPLE_SEN.replace(b'A2="-0.000350"', b'A2="-0,000350"'), RejectReason.BAD_NUMBER),
    (EXAMPLE_SEN.replace(b' A6="0.000000"', b""), RejectReason.MISSING_ATTRIBUTE),
    (EXAMPLE_SEN.replace(b"<IPOC>", b"<Stop>2</Stop><IPOC>"), RejectReason.BAD_NUMBER),
    (EXAMPLE_SEN.replace(b"<IPOC>", b"<Stop>1</Stop><Stop>1</Stop><IPOC>"), RejectReason.DUPLICATE_ELEMENT),
    (EXAMPLE_ROB, RejectReason.WRONG_ROOT),
    (b"<?xml version='1.0'?>" + EXAMPLE_SEN, RejectReason.PROCESSING_INSTRUCTION),
]


@pytest.mark.parametrize("datagram, reason", SEN_REJECTIONS)
def test_parse_sen_rejections(datagram: bytes, reason: RejectReason) -> None:
    with pytest.raises(RsiRejected) as info:
        parse_sen(datagram, "ImFree", "AKorr", text_elements=TEXT_TYPES, expected_ipoc_text="4208155")
    assert info.value.reason is reason


# ---- properties -----------------------------------------------------------------------


def _only_typed_outcomes(parse, datagram: bytes) -> None:
    try:
        result = parse(datagram)
    except RsiRejected as rejected:
        assert isinstance(rejected.reason, RejectReason)
        return
    assert isinstance(result, (RobotFrame, EmptyRobFrame)) or hasattr(result, "correction")


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=600))
def test_arbitrary_bytes_give_only_typed_outcomes(data: bytes) -> None:
    _only_typed_outcomes(parse_rob, data)
    _only_typed_outcomes(lambda d: parse_sen(d, "ImFree"), data)


_mutation = st.tuples(
    st.sampled_from(["replace", "insert", "delete"]),
    st.integers(0, 10_000),
    st.sampled_from(list(b"<>/=\"' &!?-0123456789.,_eE+AIPOC\x00\t\n\xd9\xa1")),
)


def _mutate(data: bytes, mutations) -> bytes:
    buffer = bytearray(data)
    for kind, position, byte in mutations:
        if not buffer:
            break
        index = position % len(buffer)
        if kind == "replace":
            buffer[index] = byte
        elif kind == "insert":
            buffer.insert(index, byte)
        else:
            del buffer[index]
    return bytes(buffer)


USER_ROB = (
    b'<Rob TYPE="Sim">\n<AIPos A6="6" A5="5" A4="4" A3="3" A2="2" A1="1"/>\n'
    b'<Tech C11="0.5" C12="-1"/><DiL>125</DiL><Delay D="12"/><IPOC>99</IPOC></Rob>\n'
)
_warm_parsers = {EXAMPLE_ROB: RobParser(), USER_ROB: RobParser()}
for _base, _parser in _warm_parsers.items():
    _parser.parse(_base)
    assert _parser.learned_layouts == 1


@settings(max_examples=400, deadline=None)
@given(st.sampled_from([EXAMPLE_ROB, USER_ROB]), st.lists(_mutation, min_size=1, max_size=4))
def test_mutated_packets_fast_path_agrees_with_generic(base, mutations) -> None:
    datagram = _mutate(base, mutations)
    cold = RobParser(learn=False)
    outcomes = []
    for parser in (cold, _warm_parsers[base]):
        try:
            outcomes.append(parser.parse(datagram))
        except RsiRejected as rejected:
            outcomes.append(rejected.reason)
    assert outcomes[0] == outcomes[1]


@settings(max_examples=300, deadline=None)
@given(st.lists(_mutation, min_size=1, max_size=4))
def test_mutated_replies_give_only_typed_outcomes(mutations) -> None:
    datagram = _mutate(EXAMPLE_SEN, mutations)
    _only_typed_outcomes(lambda d: parse_sen(d, "ImFree", "AKorr", text_elements=TEXT_TYPES), datagram)


finite = st.floats(min_value=-1000.0, max_value=1000.0, allow_nan=False)


@settings(max_examples=200, deadline=None)
@given(st.lists(finite, min_size=6, max_size=6), st.integers(0, UINT64_MAX), st.integers(0, 8))
def test_build_sen_parse_sen_round_trip(values, ipoc, decimals) -> None:
    builder = SenBuilder(SenLayout("ImFree", decimals=decimals))
    reply = parse_sen(builder.build(values, str(ipoc)), "ImFree", expected_ipoc_text=str(ipoc))
    assert reply.ipoc == ipoc
    for sent, received in zip(values, reply.correction):
        assert abs(sent - received) <= 0.5 * 10.0**-decimals + 1e-9


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.floats(allow_nan=False, allow_infinity=False, width=64), min_size=6, max_size=6),
    st.integers(0, UINT64_MAX),
    st.sampled_from(["natural", "alphabetical"]),
)
def test_build_rob_parse_rob_round_trip(values, ipoc, order) -> None:
    """Exact round trip inside the axis bound; beyond it a typed OUT_OF_RANGE."""
    layout = RobLayout(elements=("AIPos", "Delay"), attribute_order=order, decimals=None)
    datagram = build_rob(layout, ipoc, aipos_deg=values, delay_count=1)
    if max(map(abs, values)) > AXIS_VALUE_LIMIT_DEG_OR_MM:
        with pytest.raises(RsiRejected) as info:
            RobParser().parse(datagram)
        assert info.value.reason is RejectReason.OUT_OF_RANGE
        return
    frame = RobParser().parse(datagram)
    assert frame.ipoc == ipoc and frame.aipos_deg == tuple(values)


_SUBSTITUTES = b"<>/=\"' &!?-+0123456789.,_eExAIPOC\x00\t\n\xd9"


@pytest.mark.parametrize("base", [EXAMPLE_ROB, USER_ROB])
def test_every_single_byte_substitution_and_deletion(base: bytes) -> None:
    """Exhaustive: each position replaced by each probe byte (and deleted) gives the same
    typed outcome from the generic scanner and the learned fast path."""
    cold = RobParser(learn=False)
    warm = _warm_parsers[base]
    variants = [base[:i] + base[i + 1 :] for i in range(len(base))]
    variants += [base[:i] + bytes([b]) + base[i + 1 :] for i in range(len(base)) for b in _SUBSTITUTES]
    for datagram in variants:
        outcomes = []
        for parser in (cold, warm):
            try:
                outcomes.append(parser.parse(datagram))
            except RsiRejected as rejected:
                outcomes.append(rejected.reason)
        assert outcomes[0] == outcomes[1], datagram


def test_every_single_byte_substitution_of_a_reply() -> None:
    for i in range(len(EXAMPLE_SEN)):
        for b in _SUBSTITUTES:
            datagram = EXAMPLE_SEN[:i] + bytes([b]) + EXAMPLE_SEN[i + 1 :]
            _only_typed_outcomes(lambda d: parse_sen(d, "ImFree", "AKorr", text_elements=TEXT_TYPES), datagram)


_NASTY_VALUES = [
    "",
    " ",
    "1<2",
    "1>2",
    "<",
    ">",
    "&amp;",
    "1&2",
    "\x00",
    "\t1",
    "1'2",
    "'",
    "nan",
    "1e999",
    "-0",
    "+7",
    "007",
    "1.5e-3",
    "18446744073709551616",
    "18446744073709551615",
    "\u0661",
    "a b",
    "1/2",
    "/>",
    "</IPOC>",
    "<x/>",
    '"',
    '1"2',
    "></Rob><Rob>",
    "=",
    "\r\n",
    # around the physical bounds (axes 1e5, Cartesian 1e6, Delay 2**31-1)
    "100000",
    "100000.0001",
    "-1e5",
    "1e6",
    "-1000001",
    "2147483647",
    "2147483648",
    "1e300",
    "1e20",
]


@pytest.mark.parametrize("base", [EXAMPLE_ROB, USER_ROB])
def test_every_value_slot_with_nasty_values(base: bytes) -> None:
    """Each attribute value and each element text replaced by hostile strings: the learned
    fast path and the generic scanner agree (same frame or same typed reason)."""
    import re as _re

    text = base.decode()
    spans = [m.span(1) for m in _re.finditer(r'"([^"]*)"', text)]
    spans += [m.span(1) for m in _re.finditer(r">([^<]*)<", text)]
    cold = RobParser(learn=False)
    warm = _warm_parsers[base]
    for start, end in spans:
        for value in _NASTY_VALUES:
            datagram = (text[:start] + value + text[end:]).encode()
            outcomes = []
            for parser in (cold, warm):
                try:
                    outcomes.append(parser.parse(datagram))
                except RsiRejected as rejected:
                    outcomes.append(rejected.reason)
            assert outcomes[0] == outcomes[1], datagram
