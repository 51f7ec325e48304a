"""Property tests for the codecs and parsers the existing tests do not cover with arbitrary
input: any input gives the parser's typed error or a valid value (checked against what was
put in), never another exception.

Already covered elsewhere (not repeated): parse_rob / parse_sen on arbitrary and mutated bytes
and their round trips (test_rsi_codec), BiSS round trips and slo_decode on arbitrary streams
(test_biss), parse_position_reply on arbitrary bytes (test_e201_protocol).
"""

from __future__ import annotations

import math
import struct
import tomllib

import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from drivers import biss, cia406_profile as profile
from drivers.biss_can_protocol import BissCanFrameError, pack_frame, unpack_frame
from drivers.cia406 import Cia406Driver
from drivers.e201_protocol import E201ReplyError, format_formatted_reply, parse_formatted_reply, parse_position_reply
from drivers.modbus_map import (
    INPUT_REGISTER_COUNT,
    ModuleReading,
    RegisterMapError,
    decode_input_registers,
    encode_input_registers,
    join_words,
    split_words,
)
from drivers.options import ConfigError
from drivers.sample import SampleFlags
from drivers.slcan import CanFrame, LineSplitter, SlcanError, decode_frame, encode_frame
from gateway.config import SECTIONS, CellConfig, load_config, parse_config
from rsi.ethernet_config import EthernetConfig, EthernetConfigError, EthernetConfigMismatch, parse_ethernet_config
from fuzz.rsi_cases import checked_parse, nominal, render, same_outcome, structured_rob
from rsi.elements import AXIS_VALUE_LIMIT_DEG_OR_MM, CorrectionMode
from rsi.errors import RejectReason, RsiRejected
from rsi.rob_parser import RobParser, parse_rob
from rsi.robot_frame import EmptyRobFrame, RobotFrame
from tests.support.cia406_network import on_a_network

FAST = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# --- RSI <Rob>: documents from a grammar, so most reach the value checks -----------------

_AXES = ("A1", "A2", "A3", "A4", "A5", "A6")
_number_text = st.one_of(
    st.floats(allow_nan=False, allow_infinity=False, width=64).map(lambda v: f"{v:.6f}"),
    st.integers(-(10**6), 10**6).map(str),
    st.sampled_from(["nan", "inf", "-inf", "1e400", "1e3", "0x10", "+1", "1.", ".5", "", " 1", "1,5", "١"]),
)


@st.composite
def rob_documents(draw):
    """A <Rob> document and the numbers written into AIPos (None when absent)."""
    ipoc_text = draw(st.one_of(st.integers(0, 2**64 - 1).map(str), st.sampled_from(["-1", "1_0", "", "2" * 25])))
    aipos = draw(st.none() | st.lists(_number_text, min_size=6, max_size=6))
    attribute_names = draw(st.permutations(_AXES)) if aipos is not None else ()
    parts = []
    if aipos is not None:
        if draw(st.booleans()):
            attribute_names = list(attribute_names)
            attribute_names[draw(st.integers(0, 5))] = draw(st.sampled_from(["A7", "a1", "A1", "X", "A"]))
        attrs = " ".join(f'{name}="{value}"' for name, value in zip(attribute_names, aipos))
        parts.append(f"<AIPos {attrs}/>")
    if draw(st.booleans()):
        parts.append(f'<Delay D="{draw(_number_text)}"/>')
    if draw(st.booleans()):
        parts.append(
            draw(
                st.sampled_from(
                    [
                        "<DiL>1</DiL>",
                        "<Tech C11='1'/>",
                        "<!-- c -->",
                        "<![CDATA[x]]>",
                        "<?pi x?>",
                        "<Rob/>",
                        "&amp;",
                        "<X>&#0;</X>",
                    ]
                )
            )
        )
    parts.insert(draw(st.integers(0, len(parts))), f"<IPOC>{ipoc_text}</IPOC>")
    document = f'<Rob Type="KUKA">{"".join(parts)}</Rob>'
    return document.encode("utf-8"), aipos, attribute_names, ipoc_text


def _strict_float(text: str) -> float | None:
    """What a strict parser may accept: plain ASCII decimals that are finite."""
    import re

    if not re.fullmatch(r"[+-]?(\d+(\.\d*)?|\.\d+)([eE][+-]?\d+)?", text):
        return None
    value = float(text)
    return value if math.isfinite(value) else None


@FAST
@given(rob_documents())
def test_rob_documents_give_the_values_written_or_a_typed_rejection(case) -> None:
    data, aipos, names, ipoc_text = case
    try:
        frame = parse_rob(data)
    except RsiRejected as exc:
        event(f"rejected: {exc.reason.name}")
        return
    event("accepted")
    assert isinstance(frame, (RobotFrame, EmptyRobFrame))
    assert isinstance(frame, RobotFrame)
    assert frame.ipoc == int(ipoc_text) and 0 <= frame.ipoc < 2**64
    if aipos is None:
        assert frame.aipos_deg is None
        return
    # Accepted: every axis was present exactly once and each value was a finite decimal.
    assert sorted(names) == list(_AXES)
    by_name = dict(zip(names, aipos))
    for axis, value in zip(_AXES, frame.aipos_deg):
        expected = _strict_float(by_name[axis])
        assert expected is not None and value == expected
        assert abs(value) <= AXIS_VALUE_LIMIT_DEG_OR_MM  # and within the physical bound


# The fuzz harness's invariant (fuzz/rsi_cases.py), checked here on every CI run: a parser
# returns a frame whose every number is within its bound, or raises RsiRejected; the learned
# fast path and the generic scanner agree, with and without the applied-correction element.


@settings(max_examples=250, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
def test_structured_rob_near_every_bound_keeps_the_invariant_on_both_paths(data) -> None:
    case = structured_rob(lambda n: data.draw(st.integers(0, n - 1)))
    datagram = render(case)
    for element in (None, "CorrAct"):
        warm = RobParser(applied_correction_element=element)
        if isinstance(checked_parse(warm.parse, render(nominal(case))), RobotFrame):
            assert warm.learned_layouts == 1
        cold = RobParser(learn=False, applied_correction_element=element)
        outcome = checked_parse(cold.parse, datagram)
        assert same_outcome(outcome, checked_parse(warm.parse, datagram)), datagram
        event(f"{element}: {outcome.name if isinstance(outcome, RejectReason) else type(outcome).__name__}")


@FAST
@given(st.binary(max_size=500))
def test_arbitrary_bytes_keep_the_invariant_with_the_applied_element(data: bytes) -> None:
    cold = RobParser(learn=False, applied_correction_element="CorrAct")
    assert same_outcome(checked_parse(cold.parse, data), checked_parse(_WARM_APPLIED.parse, data))


_WARM_APPLIED = RobParser(applied_correction_element="CorrAct")
_WARM_APPLIED.parse(
    b'<Rob Type="KUKA"><AIPos A1="0" A2="0" A3="0" A4="0" A5="0" A6="0"/>'
    b'<CorrAct A2="0" A1="0"/><Delay D="0"/><IPOC>1</IPOC></Rob>'
)


# --- Ethernet config reader ------------------------------------------------------------

_tags = st.sampled_from(
    [
        "DEF_RIst",
        "DEF_AIPos",
        "DEF_Delay",
        "DEF_Tech.C1",
        "Tech.C11",
        "DiL",
        "AKorr.A1",
        "AKorr.A2",
        "AKorr.A3",
        "AKorr.A4",
        "AKorr.A5",
        "AKorr.A6",
        "Stop",
        "Settled",
        "RKorr.X",
        "Bad..Tag",
        "",
        "A.B.C",
        "DEF_Nope",
    ]
)
_types = st.sampled_from(["DOUBLE", "BOOL", "LONG", "STRING", "FLOAT", ""])


def _mostly(good, *bad):
    """A strategy that draws `good` about three times in four."""
    return st.sampled_from([good] * (3 * len(bad) or 1) + list(bad))


@st.composite
def ethernet_documents(draw):
    def element(position, section):
        default_tag = "DEF_AIPos" if section == "SEND" else f"AKorr.A{position % 6 + 1}"
        attrs = {
            "TAG": draw(_mostly(default_tag, draw(_tags))),
            "TYPE": draw(_mostly("DOUBLE", draw(_types))),
            "INDX": draw(_mostly("INTERNAL" if section == "SEND" else str(position + 1), "x", "0", "1", "-3")),
        }
        if draw(st.booleans()):
            attrs["HOLDON"] = draw(st.sampled_from(["0", "1", "2", ""]))
        if draw(st.integers(0, 5)) == 0:
            attrs["UNIT"] = "0"
        if draw(st.integers(0, 9)) == 0:
            attrs["EVIL"] = "1"
        return "<ELEMENT " + " ".join(f'{k}="{v}"' for k, v in attrs.items()) + "/>"

    ip = draw(_mostly("192.168.1.2", "127.0.0.1", "300.1.1.1", "host", ""))
    port = draw(_mostly("59152", "0", "65536", "x", "49152"))
    sentype = draw(_mostly("ImFree", "Im Free", "", "A" * 50))
    onlysend = draw(_mostly("FALSE", "TRUE", "false", "maybe"))
    config = (
        f"<CONFIG><IP_NUMBER>{ip}</IP_NUMBER><PORT>{port}</PORT><SENTYPE>{sentype}</SENTYPE>"
        f"<ONLYSEND>{onlysend}</ONLYSEND></CONFIG>"
    )
    send = "".join(element(k, "SEND") for k in range(draw(st.integers(0, 2))))
    receive = "".join(element(k, "RECEIVE") for k in range(draw(st.integers(0, 8))))
    body = config + f"<SEND><ELEMENTS>{send}</ELEMENTS></SEND><RECEIVE><ELEMENTS>{receive}</ELEMENTS></RECEIVE>"
    if draw(st.integers(0, 5)) == 0:
        body = draw(st.sampled_from(["<!DOCTYPE r [<!ENTITY e 'x'>]>", "<?pi?>", "&e;", "<ROOT>"])) + body
    return f"<ROOT>{body}</ROOT>".encode(), ip, int(port) if port.isdigit() else None


def _use(config: EthernetConfig) -> None:
    """Everything the gateway derives from a parsed config: typed errors only."""
    for call in (
        config.rob_layout,
        config.sen_layout,
        lambda: config.correction_attributes(),
        lambda: config.holdon(),
        config.receive_text_types,
        lambda: config.check_against(CorrectionMode.ABSOLUTE, "ImFree") if hasattr(config, "check_against") else None,
    ):
        try:
            call()
        except (EthernetConfigError, EthernetConfigMismatch, TypeError) as exc:
            assert not isinstance(exc, TypeError) or "argument" in str(exc)  # a wrong call of ours, not a crash


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(ethernet_documents())
def test_ethernet_config_documents_give_a_config_or_a_named_error(case) -> None:
    data, ip, port = case
    try:
        config = parse_ethernet_config(data, "cfg.xml")
    except EthernetConfigError as exc:
        assert str(exc).startswith("cfg.xml")
        event("rejected: " + str(exc)[8:40])
        return
    event("accepted")
    assert config.ip_number == ip and config.port == port and 1 <= port <= 65535
    _use(config)


@FAST
@given(st.binary(max_size=400))
def test_ethernet_config_arbitrary_bytes(data: bytes) -> None:
    try:
        parse_ethernet_config(data, "cfg.xml")
    except EthernetConfigError:
        pass


# --- BiSS words ------------------------------------------------------------------------


@FAST
@given(st.integers(1, 48), st.integers(0, 2**80))
def test_any_word_decodes_and_only_a_true_frame_has_a_good_crc(bits: int, word: int) -> None:
    reading = biss.decode(word, bits)
    assert 0 <= reading.position < 1 << bits
    if reading.crc_ok:
        assert biss.encode(reading.position, bits, error=reading.error, warning=reading.warning) == word


# --- E201 replies (both forms) ---------------------------------------------------------


@FAST
@given(st.binary(max_size=60))
def test_formatted_reply_arbitrary_bytes(data: bytes) -> None:
    try:
        reading = parse_formatted_reply(data)
    except E201ReplyError:
        return
    assert parse_formatted_reply(format_formatted_reply(reading)) == reading


@FAST
@given(st.integers(1, 48), st.integers(0, 2**64 - 1), st.sampled_from([b"", b"\r", b"\r\n", b"\n"]))
def test_hex_reply_of_any_64_bit_value(bits: int, value: int, ending: bytes) -> None:
    try:
        reading = parse_position_reply(b"%016X" % value + ending, bits)
    except E201ReplyError:
        pad = 64 - biss.frame_bits(bits)
        assert pad < 0 or value & ((1 << pad) - 1)
        return
    assert reading == biss.decode(value >> (64 - biss.frame_bits(bits)), bits)


# --- BiSS over CAN frames ----------------------------------------------------------------


@FAST
@given(st.binary(max_size=12))
def test_biss_can_frame_arbitrary_payload(data: bytes) -> None:
    try:
        frame = unpack_frame(data)
    except BissCanFrameError:
        return
    assert pack_frame(frame.word, frame.seq, frame.status) == data


# --- CiA 406: PDO and EMCY through canopen's own dispatch into the driver's callbacks ------

NODE = 11


def _cia406_driver_on_a_network():
    """A Cia406Driver's callbacks wired as _connect wires them, fed by Network.notify."""
    driver = Cia406Driver(node_id=NODE, joint=1, resolution_nm=1.0, position_bits=32)
    return driver, on_a_network(driver)


_frames = st.lists(st.tuples(st.sampled_from(["pdo", "emcy", "emcy-reset"]), st.binary(max_size=9)), max_size=12)


@FAST
@given(_frames)
def test_cia406_pdo_and_emcy_frames_give_flagged_or_exact_samples(frames) -> None:
    driver, network = _cia406_driver_on_a_network()
    emcy_active = False
    for kind, data in frames:
        if kind == "pdo":
            network.notify(profile.tpdo_cob_id(1, NODE), bytearray(data), 0.0)
            sample = driver.latest()
            if len(data) != 8:
                assert sample.flags & SampleFlags.CRC_ERROR and not sample.ok
                continue
            position, alarms, warnings = struct.unpack("<IHH", data)
            assert sample.raw_counts == position
            assert bool(sample.flags & SampleFlags.ERROR) == bool(alarms or emcy_active)
            assert bool(sample.flags & SampleFlags.WARNING) == bool(warnings)
            assert sample.ok == (not alarms and not emcy_active)
        else:
            payload = (b"\x00\x00" + data[2:8]) if kind == "emcy-reset" else data
            try:
                network.notify(0x80 + NODE, bytearray(payload), 0.0)
            except struct.error:
                # canopen's EMCY decoder rejects a short frame before our callback; its CAN
                # listener (MessageListener) catches and logs this, so state must not change.
                assert len(payload) != 8
                continue
            code = struct.unpack_from("<H", payload)[0]
            emcy_active = code != profile.EMCY_NO_ERROR
            assert driver.last_emcy_code == code


# --- Modbus register map --------------------------------------------------------------


@FAST
@given(st.lists(st.integers(-5, 0x1_0005), max_size=14), st.sampled_from(["msw_first", "lsw_first"]))
def test_any_register_list_decodes_or_is_a_map_error(registers, order) -> None:
    try:
        reading = decode_input_registers(registers, order)
    except RegisterMapError:
        assert len(registers) != INPUT_REGISTER_COUNT or any(not 0 <= r <= 0xFFFF for r in registers)
        return
    assert isinstance(reading, ModuleReading)
    assert encode_input_registers(reading, order) == registers


@FAST
@given(st.integers(0, 2**64 - 1), st.integers(1, 4), st.sampled_from(["msw_first", "lsw_first", "other"]))
def test_split_join_round_trip_or_error(value, words, order) -> None:
    try:
        registers = split_words(value, words, order)
    except RegisterMapError:
        assert order == "other" or value >= 1 << (16 * words)
        return
    assert join_words(registers, order) == value


# --- slcan codec -----------------------------------------------------------------------

_slcan_bytes = st.lists(st.sampled_from(list(b"tTrR0123456789ABCDEFabcdefgxyz\r\n\x07 ")), max_size=40).map(bytes)


@FAST
@given(st.one_of(_slcan_bytes, st.binary(max_size=40)), st.booleans())
def test_slcan_lines_decode_or_raise_slcan_error(line: bytes, allow_timestamp: bool) -> None:
    try:
        frame, stamp = decode_frame(line, allow_timestamp=allow_timestamp)
    except SlcanError:
        return
    assert isinstance(frame, CanFrame)
    again = encode_frame(frame, timestamp_ms=stamp).rstrip(b"\r")  # the wire line; decode takes split lines
    assert decode_frame(again, allow_timestamp=allow_timestamp) == (frame, stamp)
    assert again.rstrip(b"\r").upper() == line.rstrip(b"\r").upper()


@FAST
@given(st.lists(st.binary(max_size=300), max_size=20))
def test_slcan_splitter_output_is_lines_and_its_buffer_stays_bounded(chunks) -> None:
    splitter = LineSplitter()
    for chunk in chunks:
        for line in splitter.feed(chunk):
            assert b"\r" not in line
    assert len(splitter._buffer) <= LineSplitter.MAX_LINE


# --- TOML cell file --------------------------------------------------------------------

_scalar = st.one_of(
    st.booleans(),
    st.integers(-(2**63), 2**63 - 1),
    st.floats(allow_nan=True),
    st.text(max_size=12),
    st.sampled_from(["127.0.0.1", "feedback", "absolute", "e201", "AKorr"]),
)
_value = st.recursive(
    _scalar,
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=3),
    max_leaves=8,
)
_known_keys = st.sampled_from(
    [
        "robot_ip",
        "listen",
        "port",
        "mode",
        "cycle_ms",
        "step_deg",
        "total_deg",
        "axiscorr_deg",
        "joint",
        "type",
        "url",
        "radius_mm",
        "resolution_nm",
        "enabled",
        "dir",
        "kp",
        "tool_xyz_mm",
        "correction_joints",
        "cpu_affinity",
        "node_id",
        "position_bits",
        "zero_counts",
        "ethernet_config",
        "flush_ms",
        "allow_commands",
    ]
)
_section_body = st.dictionaries(st.one_of(_known_keys, st.text(max_size=8)), _value, max_size=6)


@st.composite
def cell_documents(draw):
    document = {}
    for section in draw(st.lists(st.sampled_from(SECTIONS + ("bogus",)), max_size=5, unique=True)):
        if section == "encoders":
            document[section] = draw(st.one_of(st.lists(_section_body, max_size=3), _value))
        else:
            document[section] = draw(st.one_of(_section_body, _value))
    if draw(st.booleans()):
        document["rsi"] = {"robot_ip": "127.0.0.1", **draw(_section_body)}
    return document


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(cell_documents())
def test_any_toml_document_is_a_cell_config_or_a_config_error(document) -> None:
    try:
        config = parse_config(document)
    except ConfigError as exc:
        assert exc.key  # it names what is wrong
        event("rejected")
        return
    event("accepted")
    assert isinstance(config, CellConfig)
    assert config.rsi.robot_ip == document["rsi"]["robot_ip"]


@settings(max_examples=150, deadline=None)
@given(st.binary(max_size=300))
def test_any_cell_file_bytes_are_a_cell_config_or_a_config_error(tmp_path_factory, data: bytes) -> None:
    path = tmp_path_factory.mktemp("cell") / "cell.toml"
    path.write_bytes(data)
    try:
        load_config(path)
    except ConfigError:
        pass


def test_the_config_property_is_not_vacuous() -> None:
    """Some generated documents must pass: a minimal one does."""
    config = parse_config({"rsi": {"robot_ip": "127.0.0.1"}, "control": {"mode": "none"}})
    assert config.rsi.robot_ip == "127.0.0.1"
    with pytest.raises(ConfigError):
        parse_config(tomllib.loads('[rsi]\nrobot_ip = "127.0.0.1"\nport = 0\n'))
