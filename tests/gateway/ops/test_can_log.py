"""`hilgw can-log`: the cell's CAN channel recorded with python-can's loggers, read back with its readers."""

from __future__ import annotations

import importlib.util
import signal
import threading
import time
import uuid
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import can
import pytest

from cli.main import main as hilgw
from drivers.options import ConfigError
from gateway.config import load_config
from gateway.ops.can_log import capture, choose_channel, open_capture_bus, parse_filter
from sim_devices.canhub import CanHub, socketcan_available
from tests.support.procs import child
from tests.support.waiting import wait_for

E201 = """
[[encoders]]
type = "e201"
joint = 6
url = "socket://127.0.0.1:5201"
position_bits = 26
radius_mm = 450.0
"""


def _can_encoder(joint: int, channel: str, *, kind: str = "biss-can", interface: str = "virtual") -> str:
    specific = "can_id = 0x1A0\nposition_bits = 26" if kind == "biss-can" else "node_id = 5"
    return f"""
[[encoders]]
type = "{kind}"
joint = {joint}
interface = "{interface}"
channel = "{channel}"
bitrate = 500000
{specific}
radius_mm = 400.0
"""


def _cell(tmp_path: Path, *encoders: str) -> Path:
    path = tmp_path / "cell.toml"
    path.write_text('[rsi]\nlisten = "127.0.0.1"\nrobot_ip = "127.0.0.1"\n' + "".join(encoders))
    return path


def _frames() -> list[can.Message]:
    standard = [
        can.Message(arbitration_id=0x181 + i % 3, data=bytes([i, i ^ 0xFF, 7]), is_extended_id=False) for i in range(40)
    ]
    extended = [can.Message(arbitration_id=0x1234567, data=b"\x01\x02", is_extended_id=True)]
    return standard + extended + [can.Message(arbitration_id=0x080, data=b"", is_extended_id=False)]


def _key(msg: can.Message) -> tuple[int, bool, bytes]:
    return (msg.arbitration_id, msg.is_extended_id, bytes(msg.data))


@pytest.mark.parametrize("suffix", [".asc", ".blf", ".log", ".csv", ".trc", ".asc.gz"])
def test_every_frame_is_recorded_and_reads_back(tmp_path: Path, suffix: str) -> None:
    channel_name = f"canlog-{uuid.uuid4().hex}-70000"  # a name ending in digits no BLF channel field holds
    cell = load_config(_cell(tmp_path, _can_encoder(2, channel_name)))
    bus = open_capture_bus(choose_channel(cell, None), [])
    sender = can.Bus(interface="virtual", channel=channel_name)
    out = tmp_path / f"capture{suffix}"
    try:
        sent = _frames()
        for msg in sent:
            sender.send(msg)
        result = capture(bus, can.Logger(out), seconds=0.3, progress=None)
        assert sender.recv(0) is None  # the capture transmitted nothing
    finally:
        bus.shutdown()
        sender.shutdown()
    with can.LogReader(out) as reader:
        recorded = [_key(m) for m in reader]
    assert recorded == [_key(m) for m in sent]
    assert (result.frames, result.error_frames, result.receive_errors, result.problem) == (len(sent), 0, 0, "")
    assert result.per_id[(0x181, False)] == 14 and result.per_id[(0x1234567, True)] == 1


def test_the_command_records_until_seconds_and_filters(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    channel_name = f"canlog-{uuid.uuid4().hex}"
    path = _cell(tmp_path, _can_encoder(3, channel_name, kind="cia406"))
    out = tmp_path / "capture.blf"
    sender = can.Bus(interface="virtual", channel=channel_name)
    sending = threading.Event()
    sent_ids: list[int] = []

    def send() -> None:
        sending.wait(5.0)
        for i in range(200):
            can_id = (0x185, 0x285, 0x705)[i % 3]
            sender.send(can.Message(arbitration_id=can_id, data=bytes([i]), is_extended_id=False))
            sent_ids.append(can_id)
            time.sleep(0.005)

    thread = threading.Thread(target=send)
    thread.start()
    threading.Timer(0.2, sending.set).start()  # after the command has opened its bus
    try:
        status = hilgw(
            [
                "can-log",
                "--config",
                str(path),
                "--out",
                str(out),
                "--seconds",
                "1.6",
                "--filter",
                "0x185",
                "--filter",
                "0x280:0x7F0",
            ]
        )
    finally:
        sending.set()
        thread.join()
        sender.shutdown()
    err = capsys.readouterr().err
    assert status == 0, err
    with can.LogReader(out) as reader:
        ids = [m.arbitration_id for m in reader]
    assert ids and set(ids) == {0x185, 0x285}  # 0x705 filtered out
    assert f"{out}: {len(ids)} frames in" in err
    assert "frames/s  error frames 0  receive errors 0" in err  # at least one progress line
    assert f"cia406 is on virtual:{channel_name}" not in err and f"virtual:{channel_name} at 500000 bit/s (J3)" in err


def test_unknown_suffix_is_refused_with_the_formats_python_can_writes(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = _cell(tmp_path, _can_encoder(1, f"canlog-{uuid.uuid4().hex}"))
    status = hilgw(["can-log", "--config", str(path), "--out", str(tmp_path / "capture.pcap")])
    err = capsys.readouterr().err
    assert status == 2
    assert "no logger for '.pcap'" in err and ".asc, .blf, .csv, .db, .log" in err
    assert not (tmp_path / "capture.pcap").exists()


def test_an_existing_capture_is_kept_unless_overwrite(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = _cell(tmp_path, _can_encoder(1, f"canlog-{uuid.uuid4().hex}"))
    out = tmp_path / "earlier.asc"
    out.write_text("keep me")
    assert hilgw(["can-log", "--config", str(path), "--out", str(out), "--seconds", "0.1"]) == 2
    assert "exists" in capsys.readouterr().err and out.read_text() == "keep me"
    assert hilgw(["can-log", "--config", str(path), "--out", str(out), "--seconds", "0.1", "--overwrite"]) == 0
    assert out.read_text() != "keep me"


def test_a_cell_without_can_encoder_names_the_types(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = _cell(tmp_path, E201)
    status = hilgw(["can-log", "--config", str(path), "--out", str(tmp_path / "capture.asc")])
    err = capsys.readouterr().err
    assert status == 2
    assert "config error: encoders = ['e201']" in err and "type 'biss-can' or 'cia406'" in err


def test_several_channels_need_channel_which_lists_them(tmp_path: Path) -> None:
    cell = load_config(_cell(tmp_path, _can_encoder(1, "left"), _can_encoder(2, "right", kind="cia406"), E201))
    with pytest.raises(ValueError, match=r"several CAN channels.*virtual:left at 500000 bit/s \(J1\); virtual:right"):
        choose_channel(cell, None)
    assert choose_channel(cell, "right").joints == (2,)
    assert choose_channel(cell, "virtual:left").channel == "left"
    with pytest.raises(ValueError, match="--channel 'can9'"):
        choose_channel(cell, "can9")


def test_one_channel_with_two_bit_rates_is_a_config_error(tmp_path: Path) -> None:
    other = _can_encoder(2, "same", kind="cia406").replace("bitrate = 500000", "bitrate = 250000")
    cell = load_config(_cell(tmp_path, _can_encoder(1, "same"), other))
    with pytest.raises(ConfigError, match=r"encoders\[1\].bitrate = 250000: expected the bit rate of encoders\[0\]"):
        choose_channel(cell, None)


def test_filters_parse_standard_and_extended_ids() -> None:
    assert parse_filter("0x181") == {"can_id": 0x181, "can_mask": 0x7FF, "extended": False}
    assert parse_filter("0x180:0x780") == {"can_id": 0x180, "can_mask": 0x780, "extended": False}
    assert parse_filter("0x1234567") == {"can_id": 0x1234567, "can_mask": 0x1FFF_FFFF, "extended": True}
    assert parse_filter("256:0x1FFFFFFF")["extended"] is True
    for bad in ("0xZZ", "0x181:", "0x20000000", "1:2:3"):
        with pytest.raises(ValueError, match="--filter"):
            parse_filter(bad)


@contextmanager
def _on_hub(hub: CanHub, tmp_path: Path, *, capture_bus: bool = True) -> Iterator[tuple[can.BusABC | None, can.BusABC]]:
    """(the capture's bus opened from a cell on the hub, or None; a sender), both open at the hub."""
    cell = load_config(_cell(tmp_path, _can_encoder(4, hub.address, interface="slcan")))
    bus = open_capture_bus(choose_channel(cell, None), []) if capture_bus else None
    sender = can.Bus(interface="slcan", channel=hub.address, sleep_after_open=0, bitrate=500_000)
    try:
        time.sleep(0.1)  # the hub has processed both opens before the first frame
        yield bus, sender
    finally:
        if bus is not None:
            bus.shutdown()
        sender.shutdown()


def test_records_through_the_emulated_can_hub_listen_only(tmp_path: Path) -> None:
    out = tmp_path / "hub.log"
    with CanHub() as hub:
        with _on_hub(hub, tmp_path) as (bus, sender):
            sent = _frames()
            for msg in sent:
                sender.send(msg)
            assert bus is not None
            result = capture(bus, can.Logger(out), seconds=0.5, progress=None)
            modes = sorted(client.channel.listen_only for client in hub._clients.values())  # noqa: SLF001
        assert hub.frames_forwarded == len(sent)  # only the sender's frames went on the bus
    assert modes == [False, True]  # the sender opened normally, the capture with `L`
    with can.LogReader(out) as reader:
        assert [_key(m) for m in reader] == [_key(m) for m in sent]
    assert result.frames == len(sent)


@pytest.mark.slow
def test_sigterm_closes_the_file_with_every_frame_in_it(tmp_path: Path) -> None:
    """A BLF writer keeps its frames in memory until a container fills: only a clean stop writes them."""
    with CanHub() as hub:
        path = _cell(tmp_path, _can_encoder(4, hub.address, interface="slcan"))
        out = tmp_path / "terminated.blf"
        with child("cli", "can-log", "--config", str(path), "--out", str(out), ready_word="recording") as (proc, _):
            wait_for(lambda: hub.client_count == 1, 10.0, "the capture connected")
            with _on_hub(hub, tmp_path, capture_bus=False) as (_, sender):
                sent = _frames()
                for msg in sent:
                    sender.send(msg)
                time.sleep(1.5)  # at least one progress line
            proc.send_signal(signal.SIGTERM)
            assert proc.wait(10.0) == 0
            output = proc.stdout.read()  # type: ignore[union-attr]
    with can.LogReader(out) as reader:
        assert [_key(m) for m in reader] == [_key(m) for m in sent]
    assert f"{out}: {len(sent)} frames in" in output and "frames/s  error frames 0" in output


@pytest.mark.slow
def test_a_lost_link_ends_the_capture_with_what_was_recorded(tmp_path: Path) -> None:
    out = tmp_path / "lost.asc"
    with CanHub() as hub, _on_hub(hub, tmp_path) as (bus, sender):
        sender.send(can.Message(arbitration_id=0x181, data=b"\x05", is_extended_id=False))
        threading.Timer(0.3, hub.disconnect_clients).start()
        assert bus is not None
        result = capture(bus, can.Logger(out), seconds=20.0, progress=None)
    assert result.problem.startswith("link lost: ") and result.receive_errors > 0, result.problem
    assert result.seconds < 10.0 and result.frames == 1
    with can.LogReader(out) as reader:
        assert [_key(m) for m in reader] == [(0x181, False, b"\x05")]


def test_a_suffix_whose_writer_needs_a_missing_package_fails_cleanly(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    if importlib.util.find_spec("asammdf") is not None:
        pytest.skip("asammdf is installed: .mf4 can be written here")
    path = _cell(tmp_path, _can_encoder(1, f"canlog-{uuid.uuid4().hex}"))
    status = hilgw(["can-log", "--config", str(path), "--out", str(tmp_path / "capture.mf4")])
    err = capsys.readouterr().err
    assert status == 1 and "cannot write" in err and "asammdf" in err


_VCAN_OK, _VCAN_REASON = socketcan_available("vcan0")


@pytest.mark.socketcan
@pytest.mark.skipif(not _VCAN_OK, reason=f"SocketCAN vcan0 not available: {_VCAN_REASON}")
def test_records_socketcan_vcan0(tmp_path: Path) -> None:
    cell = load_config(_cell(tmp_path, _can_encoder(2, "vcan0", interface="socketcan")))
    bus = open_capture_bus(choose_channel(cell, None), [parse_filter("0x181:0x7FC")])
    sender = can.Bus(interface="socketcan", channel="vcan0")
    out = tmp_path / "vcan0.log"
    try:
        sent = _frames()
        for msg in sent:
            sender.send(msg)
        result = capture(bus, can.Logger(out), seconds=0.3, progress=None)
    finally:
        bus.shutdown()
        sender.shutdown()
    wanted = [_key(m) for m in sent if not m.is_extended_id and m.arbitration_id & 0x7FC == 0x180]
    with can.LogReader(out) as reader:
        assert [_key(m) for m in reader] == wanted
    assert result.frames == len(wanted)
