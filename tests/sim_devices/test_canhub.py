"""slcan codec, the hub's Lawicel command handling, and python-can's slcan across processes."""

from __future__ import annotations

import socket
import subprocess
import sys
import time

import can
import pytest

from drivers.slcan import CanFrame, LineSplitter, SlcanError, decode_frame, encode_frame
from sim_devices.canhub import CanHub, SlcanChannel, parse_host_port, socketcan_available
from tests.support.procs import child


# --- codec ------------------------------------------------------------------------------------
def test_encode_matches_lawicel_example() -> None:
    assert encode_frame(CanFrame(0x123, bytes([0x99, 0x88, 0x77, 0x66]))) == b"t123499887766\r"


@pytest.mark.parametrize(
    "frame, line",
    [
        (CanFrame(0x7FF, b""), b"t7FF0\r"),
        (CanFrame(0x1ABCDEF0 & 0x1FFFFFFF, b"\x01\x02", extended=True), b"T1ABCDEF020102\r"),
        (CanFrame(0x080, remote=True, dlc=0), b"r0800\r"),
        (CanFrame(0x12345, remote=True, dlc=8, extended=True), b"R000123458\r"),
        (CanFrame(0x181, bytes(range(8))), b"t18180001020304050607\r"),
    ],
)
def test_frames_round_trip(frame: CanFrame, line: bytes) -> None:
    assert encode_frame(frame) == line
    assert decode_frame(line[:-1]) == (frame, None)


def test_timestamp_suffix_wraps_at_60000_ms() -> None:
    line = encode_frame(CanFrame(0x100, b"\xaa"), timestamp_ms=60_000 + 0x1234)
    assert line == b"t1001AA1234\r"
    assert decode_frame(line[:-1]) == (CanFrame(0x100, b"\xaa"), 0x1234)


@pytest.mark.parametrize("bad", [b"t12", b"t1239", b"t123GZZZ", b"x1230", b"t1232001", b"T1234", b"t12320G11"])
def test_malformed_lines_raise(bad: bytes) -> None:
    with pytest.raises(SlcanError):
        decode_frame(bad)


def test_frame_range_checks_name_the_problem() -> None:
    with pytest.raises(SlcanError, match="0x800 out of range"):
        CanFrame(0x800)
    with pytest.raises(SlcanError, match="at most 8"):
        CanFrame(1, bytes(9))


def test_splitter_handles_partial_lines_and_lf() -> None:
    splitter = LineSplitter()
    assert splitter.feed(b"t12") == []
    assert splitter.feed(b"30\r\nO\r\r") == [b"t1230", b"O", b""]


# --- Lawicel command handling -------------------------------------------------------------------
def test_python_can_init_sequence_is_accepted() -> None:
    channel = SlcanChannel()
    replies = [channel.handle(line)[0] for line in (b"C", b"S6", b"", b"O", b"O")]
    assert replies == [b"\r"] * 5
    assert channel.is_open and channel.bitrate == 500_000 and channel.errors == 0


def test_commands_answer_as_a_lawicel_device() -> None:
    channel = SlcanChannel(serial="AB12")
    assert channel.handle(b"t1230") == (b"\x07", None)  # closed: cannot transmit
    assert channel.handle(b"F") == (b"\x07", None)  # status only while open
    assert channel.handle(b"S9") == (b"\x07", None)  # S0..S8 only
    assert channel.handle(b"S8") == (b"\r", None) and channel.bitrate == 1_000_000
    assert channel.handle(b"Z1") == (b"\r", None) and channel.timestamps
    assert channel.handle(b"V") == (b"V0110\r", None)
    assert channel.handle(b"N") == (b"NAB12\r", None)
    assert channel.handle(b"L") == (b"\r", None) and channel.listen_only
    assert channel.handle(b"t1230") == (b"\x07", None)  # listen-only: cannot transmit
    assert channel.handle(b"C")[0] == b"\r" and channel.handle(b"O")[0] == b"\r"
    assert channel.handle(b"S4") == (b"\x07", None)  # bit rate only while closed
    assert channel.handle(b"Z0") == (b"\x07", None)
    assert channel.handle(b"t1232ABCD") == (b"z\r", CanFrame(0x123, b"\xab\xcd"))
    assert channel.handle(b"T000001231FF") == (b"Z\r", CanFrame(0x123, b"\xff", extended=True))
    assert channel.handle(b"F") == (b"F00\r", None)
    assert channel.handle(b"t12") == (b"\x07", None)
    assert channel.handle(b"Q") == (b"\x07", None)
    assert channel.errors == 8


def _raw_client(hub: CanHub) -> socket.socket:
    sock = socket.create_connection(("127.0.0.1", hub.port), timeout=2.0)
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return sock


def _expect(sock: socket.socket, wanted: bytes) -> None:
    got = b""
    while len(got) < len(wanted):
        chunk = sock.recv(4096)
        assert chunk, f"connection closed after {got!r}"
        got += chunk
    assert got == wanted


def test_hub_forwards_to_every_other_open_client_byte_exact() -> None:
    with CanHub() as hub:
        a, b, c, closed = (_raw_client(hub) for _ in range(4))
        for sock in (a, b):
            sock.sendall(b"C\rS6\r\rO\rO\r")
            _expect(sock, b"\r" * 5)
        c.sendall(b"Z1\rL\r")
        _expect(c, b"\r\r")
        closed.sendall(b"V\r")
        _expect(closed, b"V0110\r")
        a.sendall(b"t123499887766\r")
        _expect(a, b"z\r")
        _expect(b, b"t123499887766\r")
        line = b""
        while not line.endswith(b"\r"):
            line += c.recv(64)
        assert line.startswith(b"t123499887766") and len(line) == len(b"t123499887766") + 5
        closed.settimeout(0.2)
        with pytest.raises(socket.timeout):
            closed.recv(64)  # a closed channel receives nothing
        b.sendall(b"T1FFFFFFF0\r")
        _expect(b, b"Z\r")
        _expect(a, b"T1FFFFFFF0\r")
        assert hub.frames_forwarded == 2
        for sock in (a, b, c, closed):
            sock.close()


def test_python_can_slcan_through_hub_in_process() -> None:
    with CanHub() as hub:
        tx = can.Bus(interface="slcan", channel=hub.address, sleep_after_open=0, bitrate=500_000)
        rx = can.Bus(interface="slcan", channel=hub.address, sleep_after_open=0, bitrate=500_000)
        try:
            time.sleep(0.05)  # both opened before the first frame
            tx.send(can.Message(arbitration_id=0x5A1, data=b"\x01\x02\x03", is_extended_id=False))
            tx.send(can.Message(arbitration_id=0x1234567, data=b"", is_extended_id=True))
            first, second = rx.recv(2.0), rx.recv(2.0)
            assert (first.arbitration_id, bytes(first.data), first.is_extended_id) == (0x5A1, b"\x01\x02\x03", False)
            assert (second.arbitration_id, second.dlc, second.is_extended_id) == (0x1234567, 0, True)
            assert rx.get_version(1.0) == (1, 10)
        finally:
            tx.shutdown()
            rx.shutdown()


_SENDER = """
import can, sys
bus = can.Bus(interface="slcan", channel=sys.argv[1], sleep_after_open=0, bitrate=500000)
reply = bus.recv(10.0)
for i in range(50):
    bus.send(can.Message(arbitration_id=0x200 + reply.data[0], data=bytes([i, 0xA5]), is_extended_id=False))
# Closing a TCP socket with unread input (the hub's z acks) resets the connection, and a reset
# discards what the hub had not read yet: wait until the receiver says it has everything.
while (m := bus.recv(10.0)) is not None and m.arbitration_id != 0x101:
    pass
bus.shutdown()
"""


@pytest.mark.slow
def test_python_can_across_processes_through_hub_process() -> None:
    with child("sim_devices.canhub", "--listen", "127.0.0.1:0") as (_hub, address):
        rx = can.Bus(interface="slcan", channel=address, sleep_after_open=0, bitrate=500_000)
        sender = subprocess.Popen([sys.executable, "-c", _SENDER, address])
        try:
            got = []
            deadline = time.monotonic() + 20.0
            # the sender waits for our trigger so that no frame is sent before we listen
            while not got and time.monotonic() < deadline:
                rx.send(can.Message(arbitration_id=0x100, data=b"\x07", is_extended_id=False))
                message = rx.recv(0.3)
                if message is not None:
                    got.append(message)
            while len(got) < 50 and time.monotonic() < deadline:
                message = rx.recv(1.0)
                if message is not None:
                    got.append(message)
            rx.send(can.Message(arbitration_id=0x101, data=b"", is_extended_id=False))
            assert [(m.arbitration_id, bytes(m.data)) for m in got] == [(0x207, bytes([i, 0xA5])) for i in range(50)]
        finally:
            rx.shutdown()
            sender.wait(10.0)


def test_disconnect_clients_closes_connections() -> None:
    with CanHub() as hub:
        sock = _raw_client(hub)
        sock.sendall(b"O\r")
        _expect(sock, b"\r")
        hub.disconnect_clients()
        sock.settimeout(2.0)
        assert sock.recv(16) == b""
        sock.close()
        again = _raw_client(hub)
        again.sendall(b"O\r")
        _expect(again, b"\r")
        again.close()


def test_listen_argument_is_checked() -> None:
    assert parse_host_port("127.0.0.1:29536") == ("127.0.0.1", 29536)
    with pytest.raises(ValueError, match="HOST:PORT"):
        parse_host_port("29536")


_VCAN_OK, _VCAN_REASON = socketcan_available("vcan0")


@pytest.mark.socketcan
@pytest.mark.skipif(not _VCAN_OK, reason=f"SocketCAN vcan0 not available: {_VCAN_REASON}")
def test_hub_bridges_to_socketcan() -> None:
    with CanHub(bridge_channel="vcan0") as hub:
        native = can.Bus(interface="socketcan", channel="vcan0")
        client = can.Bus(interface="slcan", channel=hub.address, sleep_after_open=0, bitrate=500_000)
        try:
            time.sleep(0.05)
            client.send(can.Message(arbitration_id=0x321, data=b"\x11\x22", is_extended_id=False))
            message = native.recv(2.0)
            assert (message.arbitration_id, bytes(message.data)) == (0x321, b"\x11\x22")
            native.send(can.Message(arbitration_id=0x322, data=b"\x33", is_extended_id=False))
            message = client.recv(2.0)
            assert (message.arbitration_id, bytes(message.data)) == (0x322, b"\x33")
        finally:
            native.shutdown()
            client.shutdown()


def test_a_client_that_does_not_read_loses_frames_and_sees_overrun() -> None:
    import sim_devices.canhub as canhub_module

    hub = CanHub()  # not started: _forward is driven directly, in this thread only
    near, far = socket.socketpair()
    try:
        client = canhub_module._Client(near, SlcanChannel(is_open=True))
        hub._clients[near] = client
        client.outgoing += b"x" * canhub_module.CLIENT_BUFFER_LIMIT  # as if the peer stopped reading
        hub._forward(CanFrame(0x123, b"\x01"), source=None)
        assert client.dropped_frames == 1 and len(client.outgoing) == canhub_module.CLIENT_BUFFER_LIMIT
        assert client.channel.handle(b"F") == (b"F08\r", None)  # data overrun, cleared by reading
        assert client.channel.handle(b"F") == (b"F00\r", None)
    finally:
        hub._clients.clear()
        hub.close()
        near.close()
        far.close()
