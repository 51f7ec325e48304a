"""E201 serial path: poll rate and round trip over a pty and over TCP (socket://).

For each link, side by side in one run:
- floor: a bare pyserial loop writing `4` and reading the reply, as fast as it can;
- driver: the real E201Driver polling at its configured 1 kHz, sampled through its sink.
The emulator runs in its own process, as a USB adapter is outside the PC's Python.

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


def driver_run(url: str, seconds: float, poll_hz: float) -> dict:
    rtts: list[int] = []
    times: list[int] = []
    holder: dict = {}

    def sink(sample) -> None:
        if sample.ok:
            rtts.append(holder["driver"].last_round_trip_ns)
            times.append(sample.time_ns)

    driver = open_encoder({"type": "e201", "joint": 1, "url": url, "position_bits": 26, "radius_mm": 400.0,
                           "poll_hz": poll_hz}, sink=sink)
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
        time.sleep(seconds)
        stop.set()
        consumer.join()
    span_s = (times[-1] - times[0]) / 1e9 if len(times) > 1 else seconds
    return {"poll_hz_configured": poll_hz, "good_samples_per_s": round((len(times) - 1) / span_s, 1),
            "round_trip": percentiles_us(rtts), "sample_age_at_latest": percentiles_us(ages),
            "counters": driver.counters.snapshot()}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--poll-hz", type=float, default=1000.0)
    args = parser.parse_args()
    result = {"seconds_per_run": args.seconds}
    with tempfile.TemporaryDirectory() as tmp:
        for link, emulate_args in (("pty", ["--pty", "--pty-link", str(Path(tmp) / "tty")]),
                                   ("tcp", ["--listen", "tcp://127.0.0.1:0"])):
            process, url = spawn_emulator(["e201", *emulate_args])
            try:
                result[link] = {"floor_bare_pyserial": floor_loop(url, args.seconds),
                                "driver": driver_run(url, args.seconds, args.poll_hz)}
            finally:
                stop_process(process)
    path = write_result("e201", result)
    print(f"{'link':<5}{'what':<10}{'rate/s':>10}{'rtt p50 us':>12}{'rtt p99 us':>12}{'age p50 us':>12}{'age p99 us':>12}")
    for link in ("pty", "tcp"):
        floor, drv = result[link]["floor_bare_pyserial"], result[link]["driver"]
        print(f"{link:<5}{'floor':<10}{floor['polls_per_s']:>10}{floor['round_trip']['p50_us']:>12}"
              f"{floor['round_trip']['p99_us']:>12}{'':>12}{'':>12}")
        print(f"{link:<5}{'driver':<10}{drv['good_samples_per_s']:>10}{drv['round_trip']['p50_us']:>12}"
              f"{drv['round_trip']['p99_us']:>12}{drv['sample_age_at_latest']['p50_us']:>12}"
              f"{drv['sample_age_at_latest']['p99_us']:>12}")
    print(f"written to {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
