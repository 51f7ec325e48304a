"""`hilgw emulate e201`: an emulated E201 adapter with a readhead, on a pty or a TCP port."""

from __future__ import annotations

import argparse
import signal
import sys
import threading

from sim_devices.e201 import E201Device, E201Emulator, E201Faults
from sim_devices.fault_script import parse_fault_script, run_fault_script
from sim_devices.cli_options import add_readhead_arguments, readhead_from_args

EPILOG = """\
fault actions: crc_error_rate=P no_reply_rate=P garbage_rate=P slow_reply_ms=MS echo=1 crlf=1
               silent=1 error=1 (nE) warning=1 (nW) frozen=1 clear unplug replug
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = "Emulate an RLS E201 USB BiSS interface with a RESOLUTE-style readhead."
    parser.epilog = EPILOG
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--listen", metavar="HOST:PORT", help="serve on TCP (drivers use socket://HOST:PORT)")
    where.add_argument("--pty", action="store_true", help="serve on a new pty (the default)")
    parser.add_argument("--pty-link", metavar="PATH", help="with --pty: keep a symlink to the pty at PATH")
    add_readhead_arguments(parser)
    faults = parser.add_argument_group("faults")
    faults.add_argument("--crc-error-rate", type=float, default=0.0, help="share of frames with a flipped bit")
    faults.add_argument("--no-reply-rate", type=float, default=0.0, help="share of polls left unanswered")
    faults.add_argument("--garbage-rate", type=float, default=0.0, help="share of replies that are junk")
    faults.add_argument("--slow-reply-ms", type=float, default=0.0, help="delay before every reply")
    faults.add_argument("--echo", action="store_true", help="echo commands back")
    faults.add_argument("--crlf", action="store_true", help="end replies with CR LF")
    faults.add_argument("--error", action="store_true", help="readhead reports nE (position invalid)")
    faults.add_argument("--warning", action="store_true", help="readhead reports nW (clean the scale)")
    faults.add_argument("--fault-script", default="", metavar="'T ACTION; ...'", help="timed faults (see below)")
    parser.add_argument("--seconds", type=float, default=0.0, help="stop after this long (0 = on Ctrl-C)")


def parse_listen(text: str) -> tuple[str, int]:
    """`HOST:PORT` -> (host, port); ValueError naming the input otherwise. The old spelling
    tcp://HOST:PORT is still taken, with a warning on stderr."""
    if text.startswith("tcp://"):
        print(f"hilgw emulate e201: --listen {text}: tcp:// is deprecated, give HOST:PORT", file=sys.stderr)
        text = text[len("tcp://") :]
    host, colon, port = text.rpartition(":")
    if not colon or not host or "/" in text:
        raise ValueError(f"--listen {text!r}: expected HOST:PORT, e.g. 127.0.0.1:5201")
    if not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"--listen {text!r}: port must be 0..65535")
    return host, int(port)


def run(args: argparse.Namespace) -> int:
    try:
        steps = parse_fault_script(args.fault_script)
        tcp = parse_listen(args.listen) if args.listen else None
        readhead = readhead_from_args(args)
    except ValueError as exc:
        print(f"hilgw emulate e201: {exc}", file=sys.stderr)
        return 2
    readhead.status.error = args.error
    readhead.status.warning = args.warning
    faults = E201Faults(
        crc_error_rate=args.crc_error_rate,
        no_reply_rate=args.no_reply_rate,
        garbage_rate=args.garbage_rate,
        slow_reply_ms=args.slow_reply_ms,
        echo=args.echo,
        crlf=args.crlf,
    )
    emulator = E201Emulator(E201Device(readhead, faults, seed=args.seed), pty_link=args.pty_link, tcp=tcp)
    stop = threading.Event()
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda *_: stop.set())
    try:
        emulator.start()
    except OSError as exc:
        print(f"hilgw emulate e201: cannot listen: {exc}", file=sys.stderr)
        return 1
    kind = "pty" if tcp is None else "tcp"
    print(f"e201 emulator ({kind}) at {emulator.address}", flush=True)
    if steps:
        run_fault_script(emulator, steps, stop, log=lambda text: print(text, flush=True))
    stop.wait(args.seconds if args.seconds > 0 else None)
    emulator.close()
    print(f"e201 emulator stopped after {emulator.device.replies} replies", flush=True)
    return 0
