"""Modbus path: register map, byte-exact RTU and TCP transcripts, emulator faults, RTU on a pty pair."""

from __future__ import annotations

import os
import select
import socket
import struct
import threading
import time

import pytest

from drivers import modbus_map as regmap
from drivers.modbus import ModbusDriver, parse_modbus_url
from drivers.options import ConfigError
from drivers.registry import open_encoder
from drivers.sample import SampleFlags
from sim_devices.modbus import ModbusEmulator, ModbusFaults
from sim_devices.ptypair import PtyPair
from sim_devices.readhead import Readhead, ReadheadParams
from tests.support.procs import child
from tests.support.waiting import wait_for


def crc16_modbus(data: bytes) -> bytes:
    """Modbus RTU CRC (poly 0xA001 reflected, init 0xFFFF), low byte first. Written for the test."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = (crc >> 1) ^ 0xA001 if crc & 1 else crc >> 1
    return struct.pack("<H", crc)


def rtu(hex_body: str) -> bytes:
    body = bytes.fromhex(hex_body)
    return body + crc16_modbus(body)


def test_crc_helper_matches_the_verified_lika_example() -> None:
    assert rtu("010400010002") == bytes.fromhex("01 04 00 01 00 02 20 0B")
    assert rtu("0104040000 2FF0".replace(" ", "")) == bytes.fromhex("01 04 04 00 00 2F F0 E7 F0")


# --- register map -----------------------------------------------------------------------------
def test_register_map_round_trip_and_word_order() -> None:
    reading = regmap.ModuleReading(0x9_8765_4321, regmap.STATUS_WARNING, 0xBEEF, 0x0001_0002, 7)
    msw = regmap.encode_input_registers(reading)
    assert msw == [0x0000, 0x0009, 0x8765, 0x4321, 0x0002, 0xBEEF, 0x0001, 0x0002, 0x0000, 0x0007]
    lsw = regmap.encode_input_registers(reading, "lsw_first")
    assert lsw[:4] == [0x4321, 0x8765, 0x0009, 0x0000] and lsw[6:] == [0x0002, 0x0001, 0x0007, 0x0000]
    assert regmap.decode_input_registers(msw) == reading == regmap.decode_input_registers(lsw, "lsw_first")
    assert reading.warning and not reading.error and not reading.crc_error and not reading.readhead_timeout
    with pytest.raises(regmap.RegisterMapError, match="expected 10 input registers, got 9"):
        regmap.decode_input_registers(msw[:9])
    with pytest.raises(regmap.RegisterMapError, match="word_order 'big'"):
        regmap.join_words([1, 2], "big")


def test_url_forms() -> None:
    assert parse_modbus_url("tcp://10.0.0.5:502") == ("tcp", "10.0.0.5", 502)
    assert parse_modbus_url("/dev/ttyUSB0") == ("rtu", "/dev/ttyUSB0", 0)
    with pytest.raises(ConfigError, match="tcp://HOST:PORT"):
        parse_modbus_url("tcp://host")
    with pytest.raises(ConfigError, match="encoder.url = 'udp://x:1'"):
        open_encoder({"type": "modbus", "joint": 1, "url": "udp://x:1", "position_bits": 26, "radius_mm": 1.0})


def test_position_bits_is_capped_at_48() -> None:
    base = {"type": "modbus", "joint": 1, "url": "tcp://127.0.0.1:502", "radius_mm": 400.0}
    with pytest.raises(ConfigError, match=r"encoder\.position_bits = 49: expected a value in 1\.\.48"):
        open_encoder({**base, "position_bits": 49})
    with pytest.raises(ConfigError, match=r"^position_bits = 64: expected a value in 1\.\.48"):
        ModbusDriver(url="tcp://127.0.0.1:502", position_bits=64)  # built directly, not from a config
    assert open_encoder({**base, "position_bits": 48}).position_mask == (1 << 48) - 1  # type: ignore[attr-defined]


class _InputRegisters:
    """A client whose every function-04 answer is the next reading of a list."""

    def __init__(self, readings: list[regmap.ModuleReading]) -> None:
        self._replies = [regmap.encode_input_registers(r) for r in readings]

    def read_input_registers(self, address: int, *, count: int, device_id: int):
        registers = self._replies.pop(0)
        return type("Response", (), {"registers": registers, "isError": lambda self: False})()


def test_position_register_beyond_position_bits_is_a_flagged_sample_not_a_position() -> None:
    seen = []
    driver = ModbusDriver(
        url="tcp://127.0.0.1:502", position_bits=48, resolution_nm=50.0, stale_after_ms=60_000.0, sink=seen.append
    )
    top = (1 << 48) - 1
    driver._client = _InputRegisters(
        [  # type: ignore[assignment]
            regmap.ModuleReading(top, sequence=1),
            regmap.ModuleReading(1 << 48, sequence=2),  # one bit more than the readhead has
            regmap.ModuleReading((1 << 64) - 1, sequence=3),  # all registers 0xFFFF: a garbled reading
            regmap.ModuleReading(1 << 47, sequence=4),
        ]
    )
    problems = []
    for _ in range(4):
        driver._poll_once()
        problems.append(driver.last_problem)
    assert [(s.raw_counts, s.flags) for s in seen] == [
        (top, SampleFlags.NONE),
        (top, SampleFlags.CRC_ERROR),
        (top, SampleFlags.CRC_ERROR),
        (1 << 47, SampleFlags.NONE),
    ]
    assert problems[1] == "position 0x1000000000000 exceeds 48 bits" and "0xffffffffffffffff" in problems[2]
    assert (driver.counters.frames, driver.counters.malformed) == (2, 2)
    record = bytearray(seen[0].RECORD_SIZE)
    for sample in seen:  # each fits the shared-memory record the driver host publishes
        sample.pack_into(record)


# --- byte-exact transcripts ---------------------------------------------------------------------
READ_HR = rtu("010300000002")  # device 1, function 03, HR 0, 2 registers
READ_IR = rtu("01040000000A")  # device 1, function 04, IR 0, 10 registers


def _ir_reply(position: int, status: int, sequence: int) -> bytes:
    registers = regmap.encode_input_registers(regmap.ModuleReading(position, status, sequence, sequence, 0))
    return rtu("010414" + "".join(f"{r:04X}" for r in registers))


class _RtuPeer:
    """The far end of a pty pair, answering from a script: [(expected request, reply or b'')]."""

    def __init__(self, pty: PtyPair) -> None:
        self.fd = os.open(pty.a_path, os.O_RDWR | os.O_NOCTTY)
        self.requests: list[bytes] = []

    def serve(self, script: list[tuple[bytes, bytes]]) -> None:
        for expected, reply in script:
            request = self._read_frame(len(expected))
            self.requests.append(request)
            if request != expected:
                return
            if reply:
                os.write(self.fd, reply)

    def _read_frame(self, length: int) -> bytes:
        data = b""
        while len(data) < length:
            readable, _, _ = select.select([self.fd], [], [], 5.0)
            if not readable:
                break
            data += os.read(self.fd, length - len(data))
        return data

    def close(self) -> None:
        os.close(self.fd)


def test_rtu_transcript_is_byte_exact() -> None:
    with PtyPair() as pty:
        peer = _RtuPeer(pty)
        script = [
            (READ_HR, rtu("0103040032001A")),  # 50 nm, 26 bits
            (READ_IR, _ir_reply(0x0ABCDEF, 0, 1)),
            (READ_IR, _ir_reply(0x0ABCDF0, regmap.STATUS_WARNING, 2)),
            (READ_IR, rtu("018404")),  # exception 4: server device failure
            (READ_IR, _ir_reply(0x0ABCDF1, 0, 2)),  # sequence unchanged: no new acquisition
            (READ_IR, _ir_reply(0x0ABCDF2, regmap.STATUS_CRC_ERROR, 3)),
            (READ_IR, _ir_reply(0x0ABCDF3, regmap.STATUS_READHEAD_TIMEOUT, 4)),
            (READ_IR, _ir_reply(0x0ABCDF4, regmap.STATUS_ERROR, 5)),
            (READ_IR, _ir_reply(1 << 26, 0, 6)),  # more bits than the readhead has
            (READ_IR, _ir_reply(0x0ABCDF5, 0, 7)[:-1] + b"\x00"),  # corrupted CRC: dropped = no answer
            (READ_IR, _ir_reply(0x0ABCDF6, 0, 8)),
        ]
        seen: list[tuple[int, SampleFlags]] = []
        driver = ModbusDriver(
            url=pty.b_path,
            baudrate=115200,
            position_bits=26,
            poll_ms=20.0,
            timeout_ms=100.0,
            resolution_nm=50.0,
            stale_after_ms=60_000.0,
            sink=lambda s: seen.append((s.raw_counts, s.flags)),
        )
        server = threading.Thread(target=peer.serve, args=(script,), daemon=True)
        server.start()
        with driver:
            server.join(10.0)
            wait_for(lambda: driver.counters.frames >= 3, what="the last reading")
        peer.close()
        assert peer.requests == [expected for expected, _ in script]
        assert seen == [
            (0x0ABCDEF, SampleFlags.NONE),
            (0x0ABCDF0, SampleFlags.WARNING),
            (0x0ABCDF0, SampleFlags.CRC_ERROR),  # exception: last position kept, unusable
            (0x0ABCDF0, SampleFlags.CRC_ERROR),  # module CRC error
            (0x0ABCDF0, SampleFlags.TIMEOUT),  # readhead timeout
            (0x0ABCDF4, SampleFlags.ERROR),
            (0x0ABCDF4, SampleFlags.CRC_ERROR),  # out of range
            (0x0ABCDF4, SampleFlags.TIMEOUT),  # the frame with the bad CRC never counted as an answer
            (0x0ABCDF6, SampleFlags.NONE),
        ]
        c = driver.counters
        assert (c.frames, c.malformed, c.crc_errors, c.timeouts, c.error_bits, c.warning_bits) == (4, 2, 1, 2, 1, 1)
        assert driver.exceptions == 1 and driver.unchanged_polls == 1


def test_tcp_transcript_is_byte_exact() -> None:
    listener = socket.create_server(("127.0.0.1", 0))
    port = listener.getsockname()[1]
    received: list[bytes] = []

    def serve() -> None:
        conn, _ = listener.accept()
        with conn:
            for reply_pdu in (
                bytes.fromhex("03040032001a"),
                bytes.fromhex("0414") + struct.pack(">10H", 0, 0, 0x0012, 0x3456, 0, 9, 0, 9, 0, 0),
            ):
                request = b""
                while len(request) < 12:
                    request += conn.recv(12 - len(request))
                received.append(request)
                transaction = request[:2]
                conn.sendall(transaction + b"\x00\x00" + struct.pack(">H", len(reply_pdu) + 1) + b"\x01" + reply_pdu)
            conn.recv(64)

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    driver = ModbusDriver(
        url=f"tcp://127.0.0.1:{port}", position_bits=26, poll_ms=1000.0, resolution_nm=50.0, stale_after_ms=60_000.0
    )
    with driver:
        wait_for(lambda: driver.counters.frames == 1, what="the reading")
    listener.close()
    transactions = [r[:2] for r in received]
    assert [r[2:] for r in received] == [
        bytes.fromhex("000000060103 00000002".replace(" ", "")),
        bytes.fromhex("000000060104 0000000A".replace(" ", "")),
    ]
    assert len(set(transactions)) == 2  # one MBAP transaction id per request
    assert driver.latest().raw_counts == 0x123456 and driver.latest().flags == SampleFlags.NONE


# --- emulator and driver ------------------------------------------------------------------------
def _readhead(bits: int = 36) -> Readhead:
    readhead = Readhead(ReadheadParams(position_bits=bits))
    readhead.set_angle_deg(12.0)
    return readhead


def _driver(url: str, **options) -> ModbusDriver:
    config = {
        "type": "modbus",
        "joint": 6,
        "url": url,
        "position_bits": 36,
        "radius_mm": 400.0,
        "poll_ms": 2.0,
        "timeout_ms": 30.0,
        "stale_after_ms": 40.0,
        "reopen_after_timeouts": 5,
        "reconnect_max_s": 0.2,
        **options,
    }
    return open_encoder(config)  # type: ignore[return-value]


@pytest.fixture
def tcp_pair():
    emulator = ModbusEmulator(_readhead(), tcp=("127.0.0.1", 0), update_hz=1000.0).start()
    driver = _driver(emulator.url)
    driver.start()
    wait_for(lambda: driver.latest().ok, what="a first reading")
    yield emulator, driver
    driver.stop()
    emulator.close()


def _recovers(emulator: ModbusEmulator, driver: ModbusDriver) -> None:
    emulator.faults = ModbusFaults()
    emulator.readhead.status.error = emulator.readhead.status.warning = False
    frames = driver.counters.frames
    wait_for(lambda: driver.counters.frames > frames + 5 and driver.latest().ok, what="recovery")
    assert driver.latest().raw_counts == emulator.readhead.counts_at(12.0)


def test_tcp_streams_exact_counts(tcp_pair) -> None:
    emulator, driver = tcp_pair
    wait_for(lambda: driver.counters.frames >= 20, what="20 readings")
    assert driver.latest().raw_counts == emulator.readhead.counts_at(12.0) == (1 << 24) + 1675516
    assert driver.module_frames >= driver.counters.frames - 1 and driver.module_crc_errors == 0


@pytest.mark.parametrize(
    "fault, counter, flag",
    [
        ({"exception_rate": 1.0}, "malformed", SampleFlags.CRC_ERROR),
        ({"exception_rate": 1.0, "exception_code": 6}, "malformed", SampleFlags.CRC_ERROR),
        ({"silent": True}, "timeouts", SampleFlags.TIMEOUT),
        ({"slow_reply_ms": 80.0}, "timeouts", SampleFlags.TIMEOUT),
        ({"readhead_timeout": True}, "timeouts", SampleFlags.TIMEOUT),
        ({"crc_error_rate": 1.0}, "crc_errors", SampleFlags.CRC_ERROR),
    ],
)
def test_each_fault_is_flagged_counted_and_recovers(tcp_pair, fault, counter, flag) -> None:
    emulator, driver = tcp_pair
    emulator.faults = ModbusFaults(**fault)
    wait_for(lambda: getattr(driver.counters, counter) >= 3, what=counter)
    wait_for(lambda: driver.latest().flags & flag, what=str(flag))
    if "exception_code" in fault:
        assert "server device busy" in driver.last_problem
    elif "exception_rate" in fault:
        assert "exception response 4 (server device failure)" in driver.last_problem
    _recovers(emulator, driver)


def test_silence_reopens_the_link(tcp_pair) -> None:
    emulator, driver = tcp_pair
    emulator.faults.silent = True
    wait_for(lambda: driver.counters.timeouts >= 6, what="the re-open after 5 silent polls")
    emulator.faults.silent = False
    wait_for(lambda: driver.counters.reconnects >= 1, what="the reconnect")
    _recovers(emulator, driver)


def test_frozen_module_goes_stale(tcp_pair) -> None:
    emulator, driver = tcp_pair
    emulator.faults.frozen = True
    wait_for(lambda: driver.latest().flags & SampleFlags.STALE, what="STALE")
    assert driver.unchanged_polls >= 3
    _recovers(emulator, driver)


def test_readhead_error_and_warning_bits(tcp_pair) -> None:
    emulator, driver = tcp_pair
    emulator.readhead.status.warning = True
    wait_for(lambda: driver.latest().flags == SampleFlags.WARNING, what="WARNING")
    emulator.readhead.status.warning = False
    emulator.readhead.status.error = True
    wait_for(lambda: driver.latest().flags == SampleFlags.ERROR, what="ERROR")
    assert driver.counters.error_bits >= 1 and driver.counters.warning_bits >= 1
    _recovers(emulator, driver)


def test_emulator_restart_is_a_reconnect() -> None:
    emulator = ModbusEmulator(_readhead(), tcp=("127.0.0.1", 0)).start()
    host, port = emulator.tcp_address
    driver = _driver(emulator.url)
    with driver:
        wait_for(lambda: driver.latest().ok, what="a first reading")
        emulator.close()
        wait_for(lambda: driver.latest().flags & SampleFlags.TIMEOUT, what="the loss")
        with ModbusEmulator(_readhead(), tcp=(host, port)):
            wait_for(lambda: driver.counters.reconnects >= 1 and driver.latest().ok, what="the reconnect")


def test_holding_register_mismatch_names_the_register() -> None:
    with ModbusEmulator(_readhead(bits=26), tcp=("127.0.0.1", 0)) as emulator:
        driver = _driver(emulator.url, reconnect_max_s=5.0)
        with driver:
            wait_for(lambda: driver.last_problem, what="the mismatch")
            assert "HR 1 position bits = 26, configured position_bits = 36" in driver.last_problem
            assert not driver.latest().ok


@pytest.mark.parametrize("word_order", ["msw_first", "lsw_first"])
def test_rtu_over_a_pty_pair(word_order) -> None:
    with PtyPair() as pty, ModbusEmulator(_readhead(), serial_port=pty.a_path, baudrate=115200, word_order=word_order):
        driver = _driver(pty.b_path, baudrate=115200, poll_ms=5.0, word_order=word_order)
        with driver:
            wait_for(lambda: driver.counters.frames >= 10, what="10 RTU readings")
            assert driver.latest().raw_counts == _readhead().counts_at(12.0) and driver.latest().ok
            assert driver.counters.malformed == 0


@pytest.mark.slow
def test_across_processes_tcp() -> None:
    with child("sim_devices.modbus", "--listen", "127.0.0.1:0", "--position-bits", "32", "--angle-deg", "-20") as (
        _proc,
        url,
    ):
        driver = _driver(url, position_bits=32, stale_after_ms=200.0)
        with driver:
            wait_for(lambda: driver.counters.frames >= 10, timeout_s=20.0, what="10 readings")
            assert driver.latest().raw_counts == Readhead(ReadheadParams(position_bits=32)).counts_at(-20.0)


@pytest.mark.slow
def test_across_processes_rtu_on_a_pty_pair() -> None:
    with child("sim_devices.modbus", "--pty", "--baudrate", "115200", "--position-bits", "36") as (_proc, path):
        driver = _driver(path, baudrate=115200, poll_ms=5.0)
        with driver:
            wait_for(lambda: driver.counters.frames >= 10, timeout_s=20.0, what="10 RTU readings")
            assert driver.latest().raw_counts == Readhead(ReadheadParams(position_bits=36)).counts_at(0.0)


def test_rtu_silence_and_exceptions_on_a_pty_pair_recover() -> None:
    with PtyPair() as pty, ModbusEmulator(_readhead(), serial_port=pty.a_path, baudrate=115200) as emulator:
        driver = _driver(pty.b_path, baudrate=115200, poll_ms=5.0)
        with driver:
            wait_for(lambda: driver.latest().ok, what="a first RTU reading")
            emulator.faults.exception_rate = 1.0
            wait_for(
                lambda: driver.exceptions >= 3 and driver.latest().flags & SampleFlags.CRC_ERROR,
                what="exception responses",
            )
            emulator.faults = ModbusFaults(silent=True)
            wait_for(lambda: driver.counters.timeouts >= 6, what="re-open after silent polls")
            _recovers(emulator, driver)
            assert driver.counters.reconnects >= 1


def test_readings_dated_by_the_module_sequence_are_withheld_until_the_time_base_is_confirmed() -> None:
    """With update_period_ms the first readings after connecting carry STALE (their age is not
    known yet); then they are usable and dated on the module's clock (never after arrival)."""
    published: list = []
    emulator = ModbusEmulator(_readhead(), tcp=("127.0.0.1", 0), update_hz=1000.0).start()
    driver = open_encoder(
        {
            "type": "modbus",
            "joint": 6,
            "url": emulator.url,
            "position_bits": 36,
            "radius_mm": 400.0,
            "poll_ms": 2.0,
            "stale_after_ms": 40.0,
            "update_period_ms": 1.0,
        },
        sink=lambda s: published.append((time.monotonic_ns(), s)),
    )
    try:
        driver.start()
        wait_for(lambda: driver.latest().ok, what="a confirmed reading")
    finally:
        driver.stop()
        emulator.close()
    readings = [(t, s) for t, s in published if s.raw_counts]
    assert readings[0][1].flags & SampleFlags.STALE and not readings[0][1].ok
    assert all(s.time_ns <= t for t, s in readings)
    assert any(s.ok for _, s in readings) and readings[-1][1].raw_counts == emulator.readhead.counts_at(12.0)
