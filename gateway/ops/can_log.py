"""`hilgw can-log`: record the cell's CAN channel to a file with python-can's own loggers.

For commissioning: what is on the bus the CAN gratings use, before (or while) the gateway runs.
The channel is opened exactly as the drivers open it (`drivers.can_bus.open_bus`, with the
interface, channel and bit rate of the cell's [[encoders]]); every frame goes to python-can's
`can.Logger`, which picks the format by the file suffix (.blf, .asc, .log = candump -l, .csv,
.trc, .db, ...; `name.asc.gz` compresses). Nothing here formats a frame.

What the capture does to the bus: it transmits nothing. No SYNC is produced, no NMT command,
SDO or heartbeat is sent (no CANopen stack is started), so a CiA 406 encoder whose TPDOs
answer SYNC stays silent unless the gateway (or another SYNC producer) runs too. An slcan
adapter must still be opened with a command; it is opened listen-only (`L`), so its controller
does not even acknowledge frames, unless `--acknowledge` opens it normally (`O`: needed when the
capture is the only other node on the bus, or the sender retransmits for want of an ACK).
SocketCAN's listen-only mode is a property of the interface (`ip link set can0 type can ...
listen-only on`), which this command does not change.

Stopping: Ctrl-C, SIGTERM or `--seconds` stop the receive thread and close the logger, which
writes what it buffers (BLF: its last container and the header). A process killed outright
(SIGKILL, power loss) loses what the logger still buffers: for text formats the file buffer
(a few KiB), for BLF up to one container (python-can's `max_container_size`, 128 KiB of frames
before compression) and a BLF header that was never finalised.
"""

from __future__ import annotations

import argparse
import collections
import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import Any, Sequence, TextIO

import can
from can.io import MESSAGE_WRITERS
from can.typechecking import CanFilter
from can.util import channel2int

from drivers.can_bus import ReceiveErrorPause, open_bus, shutdown_quietly
from drivers.options import ConfigError
from drivers.registry import BACKENDS, driver_class
from gateway.config import CellConfig, load_config

#: Receive errors with no frame in between for this long end the capture: the link is gone.
LINK_LOST_S = 2.0
#: Largest CAN identifier (29 bits).
MAX_CAN_ID = 0x1FFF_FFFF
#: Largest channel number kept in the file. Writers number channels from the bus's name (can0 -> 1
#: in BLF/ASC, a 16-bit field); a name ending in a port or a long number (socket://host:5201, a
#: virtual channel) is no adapter channel and would overflow it, so those frames get the writer's default.
MAX_CHANNEL_NUMBER = 63
#: Identifiers listed in the summary (the busiest ones).
SUMMARY_IDS = 16


@dataclass(frozen=True)
class CanChannel:
    """One CAN channel of the cell, as the drivers open it, and the encoders on it."""

    interface: str
    channel: str
    bitrate: int
    joints: tuple[int, ...]

    def describe(self) -> str:
        joints = " ".join(f"J{j}" for j in self.joints)
        return f"{self.interface}:{self.channel} at {self.bitrate} bit/s ({joints})"


def can_encoder_types() -> list[str]:
    """Driver types that sit on a python-can bus: those with interface/channel/bitrate options."""
    wanted = {"interface", "channel", "bitrate"}
    return sorted(name for name in BACKENDS if wanted <= set(driver_class(name).OPTIONS))  # type: ignore[attr-defined]


def cell_can_channels(config: CellConfig) -> list[CanChannel]:
    """The distinct CAN channels of the cell's [[encoders]], in file order."""
    can_types = can_encoder_types()
    found: dict[tuple[str, str], tuple[int, list[int], int]] = {}  # (interface, channel) -> bitrate, joints, index
    for index, encoder in enumerate(config.encoders):
        if encoder.type not in can_types:
            continue
        options = encoder.options
        key = (options["interface"], options["channel"])
        if key not in found:
            found[key] = (options["bitrate"], [], index)
        bitrate, joints, first = found[key]
        if options["bitrate"] != bitrate:
            raise ConfigError(
                f"encoders[{index}].bitrate",
                options["bitrate"],
                f"the bit rate of encoders[{first}] ({bitrate}), which is on the same channel {key[0]}:{key[1]}",
            )
        joints.append(encoder.joint)
    return [CanChannel(i, c, bitrate, tuple(joints)) for (i, c), (bitrate, joints, _) in found.items()]


def choose_channel(config: CellConfig, name: str | None) -> CanChannel:
    """The cell's CAN channel, or the one `name` (its channel, e.g. can0) picks among several."""
    channels = cell_can_channels(config)
    if not channels:
        raise ConfigError(
            "encoders",
            [e.type for e in config.encoders],
            "an [[encoders]] entry on CAN (type " + " or ".join(repr(t) for t in can_encoder_types()) + ")",
        )
    listed = "; ".join(c.describe() for c in channels)
    if name is not None:
        chosen = [c for c in channels if name in (c.channel, f"{c.interface}:{c.channel}")]
        if not chosen:
            raise ValueError(f"--channel {name!r}: the cell's CAN channels are {listed}")
        return chosen[0]
    if len(channels) > 1:
        raise ValueError(f"the cell has several CAN channels, pick one with --channel: {listed}")
    return channels[0]


def logger_suffixes() -> list[str]:
    """File suffixes python-can has a logger for (plus `.gz` after a text one)."""
    return sorted(MESSAGE_WRITERS)


def check_output(path: Path, *, overwrite: bool = False) -> None:
    """Refuse a suffix python-can cannot write, or an existing capture (unless `overwrite`)."""
    suffixes = [s.lower() for s in path.suffixes]
    suffix = suffixes[-2] if suffixes[-1:] == [".gz"] and len(suffixes) >= 2 else path.suffix.lower()
    if suffix not in MESSAGE_WRITERS:
        raise ValueError(
            f"--out {str(path)!r}: python-can has no logger for {''.join(path.suffixes) or 'a file without suffix'!r}; "
            "use one of " + ", ".join(logger_suffixes()) + " (text formats also as .gz, e.g. capture.asc.gz)"
        )
    if path.exists() and not overwrite:
        raise ValueError(f"--out {str(path)!r} exists: choose another name or pass --overwrite")


def parse_filter(text: str) -> CanFilter:
    """`ID` or `ID:MASK` (hex 0x.. or decimal) as a python-can filter. An id or mask above 0x7FF is
    a 29-bit (extended) filter; a bare ID matches exactly that id."""
    id_text, colon, mask_text = text.partition(":")
    try:
        can_id = int(id_text, 0)
        mask = int(mask_text, 0) if colon else None
    except ValueError:
        raise ValueError(f"--filter {text!r}: expected ID or ID:MASK, e.g. 0x181 or 0x180:0x780") from None
    for name, value in (("ID", can_id), ("MASK", mask)):
        if value is not None and not 0 <= value <= MAX_CAN_ID:
            raise ValueError(f"--filter {text!r}: {name} {value:#x} outside 0..{MAX_CAN_ID:#x}")
    extended = can_id > 0x7FF or (mask is not None and mask > 0x7FF)
    if mask is None:
        mask = MAX_CAN_ID if extended else 0x7FF
    return {"can_id": can_id, "can_mask": mask, "extended": extended}


class CaptureListener(ReceiveErrorPause):
    """Hands every frame to python-can's writer and counts; a failing write ends the capture."""

    def __init__(self, writer: can.Listener, stop: threading.Event) -> None:
        self.writer = writer
        self.stop_event = stop
        self.frames = 0
        self.error_frames = 0
        self.receive_errors = 0
        self.last_receive_error = ""
        self.write_error: Exception | None = None
        self.last_frame_s = time.monotonic()
        self.first_error_since_frame_s: float | None = None
        self.per_id: collections.Counter[tuple[int, bool]] = collections.Counter()

    def on_message_received(self, msg: can.Message) -> None:
        self.last_frame_s = time.monotonic()
        self.first_error_since_frame_s = None
        if msg.is_error_frame:
            self.error_frames += 1
        else:
            self.frames += 1
            self.per_id[(msg.arbitration_id, msg.is_extended_id)] += 1
        if self.write_error is not None:
            return
        number = channel2int(msg.channel)
        if number is not None and number > MAX_CHANNEL_NUMBER:
            msg.channel = None  # not an adapter channel (a port, a virtual name): the writer's own default
        try:
            self.writer.on_message_received(msg)
        except Exception as exc:  # noqa: BLE001 - any writer failure ends the capture, reported by run()
            self.write_error = exc
            self.stop_event.set()

    def on_error(self, exc: Exception) -> None:
        self.receive_errors += 1
        self.last_receive_error = f"{type(exc).__name__}: {exc}"
        if self.first_error_since_frame_s is None:
            self.first_error_since_frame_s = time.monotonic()
        super().on_error(exc)  # pause: a dead bus fails at once

    def link_lost(self) -> bool:
        since = self.first_error_since_frame_s
        return since is not None and time.monotonic() - since > LINK_LOST_S

    def stop(self) -> None:
        self.writer.stop()


@dataclass
class CaptureResult:
    frames: int
    error_frames: int
    receive_errors: int
    seconds: float
    per_id: dict[tuple[int, bool], int]
    problem: str = ""  # why the capture ended early (link lost, write failed), else empty


def open_capture_bus(channel: CanChannel, filters: Sequence[CanFilter], *, acknowledge: bool = False) -> can.BusABC:
    """The channel opened as the drivers open it; slcan listen-only unless `acknowledge`."""
    extra: dict[str, Any] = {"can_filters": list(filters) or None}
    if channel.interface == "slcan":
        extra["listen_only"] = not acknowledge
    return open_bus(channel.interface, channel.channel, channel.bitrate, **extra)


def capture(
    bus: can.BusABC,
    writer: can.Listener,
    *,
    seconds: float = 0.0,
    stop: threading.Event | None = None,
    progress: TextIO | None = None,
) -> CaptureResult:
    """Record `bus` with `writer` (a `can.Logger`) until `seconds` pass or `stop` is set (0: only
    `stop`); progress once a second on `progress` (None: none). The writer is stopped however this ends."""
    stop = stop or threading.Event()
    listener = CaptureListener(writer, stop)
    start_s = time.monotonic()
    deadline_s = start_s + seconds if seconds > 0 else float("inf")
    notifier = can.Notifier(bus, [listener], timeout=0.1)
    problem = ""
    try:
        last_frames, last_s = 0, start_s
        while not stop.is_set():
            now_s = time.monotonic()
            if now_s >= deadline_s:
                break
            stop.wait(min(1.0, deadline_s - now_s))
            now_s = time.monotonic()
            if listener.link_lost():
                problem = f"link lost: {listener.last_receive_error}"
                break
            if progress is not None and now_s - last_s >= 0.999:
                rate = (listener.frames - last_frames) / (now_s - last_s)
                print(
                    f"{now_s - start_s:7.1f} s  frames {listener.frames}  {rate:.0f} frames/s  "
                    f"error frames {listener.error_frames}  receive errors {listener.receive_errors}",
                    file=progress,
                    flush=True,
                )
                last_frames, last_s = listener.frames, now_s
    finally:
        notifier.stop()  # joins the receive thread, then stops the listener: the writer flushes and closes
    if listener.write_error is not None:
        problem = f"cannot write: {listener.write_error}"
    return CaptureResult(
        listener.frames,
        listener.error_frames,
        listener.receive_errors,
        time.monotonic() - start_s,
        dict(listener.per_id),
        problem,
    )


def summary(result: CaptureResult, out: Path, channel: CanChannel) -> str:
    rate = result.frames / result.seconds if result.seconds > 0 else 0.0
    lines = [
        f"{out}: {result.frames} frames in {result.seconds:.1f} s ({rate:.0f} frames/s) from {channel.describe()}; "
        f"error frames {result.error_frames}, receive errors {result.receive_errors}"
    ]
    busiest = sorted(result.per_id.items(), key=lambda item: (-item[1], item[0]))[:SUMMARY_IDS]
    for (can_id, extended), count in sorted(busiest):
        shown = f"{can_id:08X}" if extended else f"{can_id:03X}"
        lines.append(f"  id {shown}: {count} frames ({count / result.seconds if result.seconds else 0:.1f}/s)")
    if len(result.per_id) > SUMMARY_IDS:
        lines.append(f"  ... and {len(result.per_id) - SUMMARY_IDS} more ids")
    if result.problem:
        lines.append(f"stopped early: {result.problem}")
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """`hilgw can-log` options."""
    parser.description = (
        "Record the cell's CAN channel (opened with the settings of its CAN [[encoders]]) into a file "
        "with python-can's loggers, chosen by suffix: " + ", ".join(logger_suffixes()) + ". "
        "Nothing is transmitted (no SYNC, no NMT); slcan adapters are opened listen-only."
    )
    parser.add_argument("--config", required=True, help="cell file")
    parser.add_argument("--out", required=True, help="capture file, e.g. capture.blf, capture.asc, capture.log")
    parser.add_argument("--channel", help="the CAN channel (e.g. can0) when the cell has several")
    parser.add_argument("--seconds", type=float, default=0.0, help="stop after this long (0 = on Ctrl-C)")
    parser.add_argument(
        "--filter",
        action="append",
        default=[],
        metavar="ID[:MASK]",
        help="record only matching ids (repeatable; hex or decimal; above 0x7FF = 29-bit)",
    )
    parser.add_argument("--overwrite", action="store_true", help="replace an existing --out file")
    parser.add_argument(
        "--acknowledge",
        action="store_true",
        help="slcan: open normally (O) so the adapter acknowledges frames, instead of listen-only (L)",
    )


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    try:
        config = load_config(args.config)
        channel = choose_channel(config, args.channel)
        filters = [parse_filter(text) for text in args.filter]
        check_output(out, overwrite=args.overwrite)
    except ConfigError as exc:
        print(f"config error: {exc}", file=sys.stderr)
        return 2
    except ValueError as exc:
        print(f"hilgw can-log: {exc}", file=sys.stderr)
        return 2
    try:
        bus = open_capture_bus(channel, filters, acknowledge=args.acknowledge)
    except OSError as exc:
        print(f"hilgw can-log: {exc}", file=sys.stderr)
        return 1
    try:
        writer = can.Logger(out)
    except (OSError, ValueError, RuntimeError) as exc:  # RuntimeError: .mf4 without asammdf
        shutdown_quietly(bus)
        print(f"hilgw can-log: cannot write {out}: {exc}", file=sys.stderr)
        return 1
    stop = threading.Event()
    previous = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    in_main_thread = threading.current_thread() is threading.main_thread()

    def stop_on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    if in_main_thread:
        for sig in previous:
            signal.signal(sig, stop_on_signal)
    print(f"recording {channel.describe()} into {out} (Ctrl-C stops; nothing is transmitted)", file=sys.stderr)
    try:
        result = capture(bus, writer, seconds=args.seconds, stop=stop, progress=sys.stderr)
    finally:
        shutdown_quietly(bus)
        if in_main_thread:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
    print(summary(result, out, channel), file=sys.stderr)
    return 1 if result.problem else 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="hilgw can-log")
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
