"""E201 serial path: poll rate and round trip over a pty and over TCP (socket://).

For each link, side by side in one run:
- floor: a bare pyserial loop writing `4` and reading the reply, as fast as it can;
- driver: the real E201Driver polling at its configured 1 kHz, sampled through its sink
  (waits on the port's descriptor, reads and writes it directly);
- driver_pyserial_io: the same wait, with pyserial's read() and write() on the descriptor
  (write() selects again after every write), as wrapping URL handlers (spy://) take it;
- driver_pyserial_reads: the same driver on pyserial's read_until path (a byte per read call,
  termios re-applied per timeout change), which the driver falls back to for URL handlers
  without a pollable descriptor; it was the only path before, so it is the CPU baseline.
Each driver row gives the CPU time of the polling thread. The emulator runs in its own
process, as a USB adapter is outside the PC's Python.

    python -m bench.bench_e201 [--seconds 5]
"""

from __future__ import annotations

import argparse
import tempfile
import threading
import time
from pathlib import Path

import serial

from bench.common import percentiles_us, spawn_emulator, stop_process, write_result
from drivers import open_encoder
from drivers.e201 import E201Driver


class _PyserialReadsE201(E201Driver):
    """The baseline: the driver with its pollable-descriptor path switched off."""

    def _open(self) -> None:
        super()._open()
        self._fd = None
        self._raw_io = False


class _PyserialIoE201(E201Driver):
    """Waits on the descriptor, but reads and writes through pyserial."""

    def _open(self) -> None:
        super()._open()
        self._raw_io = False


def floor_loop(url: str, seconds: float) -> dict:
    port = serial.serial_for_url(url, timeout=0.1)
    rtts = []
    deadline = time.monotonic() + seconds
    try:
        while time.monotonic() < deadline:
            start = time.monotonic_ns()
            port.write(b"4\r")
            reply = port.read_until(b"\r", 64)
            if reply.endswith(b"\r"):
                rtts.append(time.monotonic_ns() - start)
    finally:
        port.close()
    return {"polls_per_s": round(len(rtts) / seconds, 1), "round_trip": percentiles_us(rtts)}


def driver_run(url: str, seconds: float, poll_hz: float, variant: type[E201Driver] | None = None) -> dict:
    rtts: list[int] = []
    times: list[int] = []
    holder: dict = {}

    def sink(sample) -> None:
        if sample.ok:
            rtts.append(holder["driver"].last_round_trip_ns)
            times.append(sample.time_ns)

    if variant is not None:
        driver = variant(url=url, position_bits=26, poll_hz=poll_hz, joint=1, sink=sink)
    else:
        driver = open_encoder(
            {"type": "e201", "joint": 1, "url": url, "position_bits": 26, "radius_mm": 400.0, "poll_hz": poll_hz},
            sink=sink,
        )
    holder["driver"] = driver
    ages: list[int] = []
    stop = threading.Event()

    def reader() -> None:  # what a consumer sees: age of latest() at random moments
        while not stop.wait(0.0007):
            sample = driver.latest()
            if sample.ok:
                ages.append(time.monotonic_ns() - sample.time_ns)

    with driver:
        time.sleep(0.3)  # settle
        rtts.clear(), times.clear()
        consumer = threading.Thread(target=reader, daemon=True)
        consumer.start()
        cpu_clock = time.pthread_getcpuclockid(driver._thread.ident)  # the polling thread's own CPU time
        cpu_start_s, wall_start_s = time.clock_gettime(cpu_clock), time.monotonic()
        time.sleep(seconds)
        cpu_s, wall_s = time.clock_gettime(cpu_clock) - cpu_start_s, time.monotonic() - wall_start_s
        stop.set()
        consumer.join()
    span_s = (times[-1] - times[0]) / 1e9 if len(times) > 1 else seconds
    return {
        "poll_hz_configured": poll_hz,
        "good_samples_per_s": round((len(times) - 1) / span_s, 1),
        "round_trip": percentiles_us(rtts),
        "sample_age_at_latest": percentiles_us(ages),
        "polling_thread_cpu_percent": round(100.0 * cpu_s / wall_s, 1),
        "polling_thread_cpu_us_per_sample": round(1e6 * cpu_s / max(1, len(times)), 1),
        "counters": driver.counters.snapshot(),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--poll-hz", type=float, default=1000.0)
    args = parser.parse_args()
    result = {"seconds_per_run": args.seconds}
    with tempfile.TemporaryDirectory() as tmp:
        for link, emulate_args in (
            ("pty", ["--pty", "--pty-link", str(Path(tmp) / "tty")]),
            ("tcp", ["--listen", "127.0.0.1:0"]),
        ):
            process, url = spawn_emulator(["e201", *emulate_args])
            try:
                result[link] = {
                    "floor_bare_pyserial": floor_loop(url, args.seconds),
                    "driver": driver_run(url, args.seconds, args.poll_hz),
                    "driver_pyserial_io": driver_run(url, args.seconds, args.poll_hz, _PyserialIoE201),
                    "driver_pyserial_reads": driver_run(url, args.seconds, args.poll_hz, _PyserialReadsE201),
                }
            finally:
                stop_process(process)
    path = write_result("e201", result)
    print(
        f"{'link':<5}{'what':<24}{'rate/s':>10}{'rtt p50 us':>12}{'rtt p99 us':>12}{'age p50 us':>12}"
        f"{'age p99 us':>12}{'cpu %':>8}{'cpu us/sample':>15}"
    )
    for link in ("pty", "tcp"):
        floor = result[link]["floor_bare_pyserial"]
        print(
            f"{link:<5}{'floor':<24}{floor['polls_per_s']:>10}{floor['round_trip']['p50_us']:>12}"
            f"{floor['round_trip']['p99_us']:>12}"
        )
        for what in ("driver", "driver_pyserial_io", "driver_pyserial_reads"):
            drv = result[link][what]
            print(
                f"{link:<5}{what:<24}{drv['good_samples_per_s']:>10}{drv['round_trip']['p50_us']:>12}"
                f"{drv['round_trip']['p99_us']:>12}{drv['sample_age_at_latest']['p50_us']:>12}"
                f"{drv['sample_age_at_latest']['p99_us']:>12}{drv['polling_thread_cpu_percent']:>8}"
                f"{drv['polling_thread_cpu_us_per_sample']:>15}"
            )
    print(f"written to {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
