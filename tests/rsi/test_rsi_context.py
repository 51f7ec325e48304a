"""Reading the robot's RSI context (.rsix of RSI 5, .rsi.xml of RSI 3/4): AXISCORR, AXISCORRMON, ETHERNET."""

from __future__ import annotations

import pytest

from rsi.context import RsiContextError, load_rsi_context, parse_rsi_context
from rsi.ethernet_config import load_ethernet_config
from tests.support.paths import REPO_ROOT

DATA = REPO_ROOT / "tests" / "data"


def rsi4(objects: str) -> bytes:
    return f"<RSIObjects>{objects}</RSIObjects>".encode()


def axiscorr(lower: float = -5.0, upper: float = 5.0, kind: str = "AXISCORR", drop: str = "") -> str:
    parameters = "".join(
        f'<Parameter Name="{side}Lim{axis}" ParamID="1" ParamValue="{value}"/>'
        for side, value in (("Lower", lower), ("Upper", upper))
        for axis in ("A1", "A2", "A3", "A4", "A5", "A6")
        if f"{side}Lim{axis}" != drop
    )
    return f'<RSIObject ObjType="{kind}" ObjID="AC"><Parameters>{parameters}</Parameters></RSIObject>'


def test_the_rsix_shape_of_rsivisual() -> None:
    context = load_rsi_context(DATA / "ros2_kroshu_shape_context.rsix")
    assert context.axiscorr_deg == {axis: (-2.0, 2.0) for axis in ("A1", "A2", "A3", "A4", "A5", "A6")}
    assert context.axiscorrmon_deg == dict.fromkeys(("A1", "A2", "A3", "A4", "A5", "A6"), 3.0)
    assert (context.ethernet_timeout, context.ethernet_config_file) == (100, "ros2_kroshu_shape_ethernet.xml")


def test_the_rsi_xml_shape_of_rsi_4() -> None:
    context = load_rsi_context(DATA / "ros2_fzi_shape_context.rsi.xml")
    assert context.axiscorr_deg["A3"] == (-4.0, 3.0) and context.axiscorr_deg["A1"] == (-5.0, 5.0)
    assert context.ethernet_timeout == 40 and context.axiscorrmon_deg["A6"] == 6.0


def test_the_shipped_ethernet_config_shapes_parse() -> None:
    fzi = load_ethernet_config(DATA / "ros2_fzi_shape_ethernet.xml")
    kroshu = load_ethernet_config(DATA / "ros2_kroshu_shape_ethernet.xml")
    assert (fzi.sentype, fzi.port, list(fzi.correction_elements())) == ("KukaRsiDriver", 49152, ["AK"])
    assert fzi.receive_text_elements() == () and fzi.sends_delay
    assert (kroshu.sentype, kroshu.port) == ("KROSHU", 59152)
    assert [e.tag for e in kroshu.receive_text_elements()] == ["Stop"]


def test_a_context_without_the_objects_gives_nothing() -> None:
    context = parse_rsi_context(rsi4('<RSIObject ObjType="OV_PRO" ObjID="OV"/>'))
    assert (context.axiscorr_deg, context.axiscorrmon_deg, context.ethernet_timeout) == (None, None, None)


@pytest.mark.parametrize(
    ("data", "fragment"),
    [
        (rsi4(axiscorr(drop="UpperLimA4")), "UpperLimA4 is missing"),
        (rsi4(axiscorr(lower=3.0, upper=1.0)), "LowerLimA1=3 is above UpperLimA1=1"),
        (rsi4(axiscorr().replace('ParamValue="-5.0"', 'ParamValue="nan"', 1)), "not a finite angle"),
        (rsi4(axiscorr().replace('ParamValue="-5.0"', 'ParamValue="-5,0"', 1)), "is not a number"),
        (rsi4(axiscorr() + axiscorr()), "2 AXISCORR objects"),
        (
            rsi4(
                '<RSIObject ObjType="ETHERNET" ObjID="E"><Parameters><Parameter Name="Timeout" ParamValue="-1"/>'
                "</Parameters></RSIObject>"
            ),
            "Timeout='-1'",
        ),
        (b'<!DOCTYPE x [<!ENTITY a "b">]><RSIObjects/>', "DTD"),
        (b"<Other/>", "expected <RsiContext> or <RSIObjects>"),
        (b"<RSIObjects>", "not well-formed"),
    ],
)
def test_refusals_name_object_and_parameter(data: bytes, fragment: str) -> None:
    with pytest.raises(RsiContextError) as caught:
        parse_rsi_context(data, "ctx.rsi.xml")
    assert fragment in str(caught.value) and "ctx.rsi.xml" in str(caught.value)
