"""`hilgw demo`: the most complete end-to-end path that exists, on emulated hardware.

Three emulated E201 adapters run as separate processes (two on ptys, one on TCP), each with a
readhead on a moving joint and a timed fault; a cell file is written for them and validated
like any other; the real drivers stream from them with the live status view.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

from gateway.config import load_config
from gateway.ops.stream import stream


@dataclass(frozen=True)
class DemoJoint:
    joint: int
    link: str  # "pty" or "tcp"
    radius_mm: float
    center_deg: float
    amplitude_deg: float
    period_s: float
    faults: str  # fault script of the emulator


DEMO_JOINTS = (
    DemoJoint(1, "pty", 450.0, 5.0, 2.0, 8.0, "9 warning=1; 10.5 clear"),
    DemoJoint(2, "tcp", 400.0, -70.0, 1.0, 6.0, "3 crc_error_rate=0.3; 5 clear"),
    DemoJoint(3, "pty", 350.0, 95.0, 0.5, 4.0, "6 unplug; 7.5 replug"),
)


def _spawn(joint: DemoJoint, workdir: Path, with_faults: bool) -> subprocess.Popen[str]:
    command = [
        sys.executable,
        "-m",
        "cli",
        "emulate",
        "e201",
        "--radius-mm",
        str(joint.radius_mm),
        "--angle-deg",
        str(joint.center_deg),
        "--amplitude-deg",
        str(joint.amplitude_deg),
        "--period-s",
        str(joint.period_s),
        "--noise-counts",
        "2",
        "--seed",
        str(joint.joint),
    ]
    if joint.link == "tcp":
        command += ["--listen", "127.0.0.1:0"]
    else:
        command += ["--pty", "--pty-link", str(workdir / f"ttyE201-a{joint.joint}")]
    if with_faults:
        command += ["--fault-script", joint.faults]
    return subprocess.Popen(command, stdout=subprocess.PIPE, text=True, bufsize=1)


def _address(process: subprocess.Popen[str], timeout_s: float = 10.0) -> str:
    assert process.stdout is not None
    result: list[str] = []
    reader = threading.Thread(target=lambda: result.append(process.stdout.readline()), daemon=True)
    reader.start()
    reader.join(timeout_s)
    if not result or " at " not in result[0]:
        raise RuntimeError(f"emulator did not report its address (got {result[:1]!r})")
    return result[0].rsplit(" at ", 1)[1].strip()


def _forward(process: subprocess.Popen[str], joint: int, out: TextIO) -> None:
    assert process.stdout is not None
    for line in process.stdout:
        out.write(f"  [emulator J{joint}] {line}")
        out.flush()


def _cell_file(workdir: Path, addresses: dict[int, str]) -> Path:
    lines = [
        "[rsi]",
        'robot_ip = "127.0.0.1"',
        'listen = "127.0.0.1"',
        "",
        "[trace]",
        f'dir = "{workdir / "traces"}"',
        "",
    ]
    for joint in DEMO_JOINTS:
        lines += [
            "[[encoders]]",
            'type = "e201"',
            f"joint = {joint.joint}",
            f'url = "{addresses[joint.joint]}"',
            "position_bits = 26",
            f"radius_mm = {joint.radius_mm}",
            "resolution_nm = 50.0",
            "poll_hz = 1000.0",
            f"zero_counts = {1 << 24}",
            "",
        ]
    path = workdir / "demo-cell.toml"
    path.write_text("\n".join(lines))
    return path


def run_demo(seconds: float = 12.0, with_faults: bool = True, out: TextIO = sys.stdout) -> int:
    with tempfile.TemporaryDirectory(prefix="hilgw-demo-") as tmp:
        workdir = Path(tmp)
        processes = {j.joint: _spawn(j, workdir, with_faults) for j in DEMO_JOINTS}
        try:
            addresses = {joint: _address(p) for joint, p in processes.items()}
            for joint, process in processes.items():
                threading.Thread(target=_forward, args=(process, joint, out), daemon=True).start()
            config = load_config(_cell_file(workdir, addresses))
            out.write("hil-gateway demo: 3 emulated E201 adapters (separate processes) -> real drivers\n")
            for joint in DEMO_JOINTS:
                out.write(
                    f"  J{joint.joint}: {joint.link:<3} {addresses[joint.joint]}"
                    f"   faults: {joint.faults if with_faults else 'none'}\n"
                )
            out.flush()
            time.sleep(0.2)
            drivers = stream(config, seconds=seconds, out=out)
        finally:
            for process in processes.values():
                process.terminate()
            for process in processes.values():
                try:
                    process.wait(5.0)
                except subprocess.TimeoutExpired:
                    process.kill()
    frames = sum(d.counters.frames for d in drivers)
    flagged = sum(d.counters.crc_errors + d.counters.timeouts + d.counters.warning_bits for d in drivers)
    out.write(
        f"demo finished: {frames} good frames, {flagged} flagged events, "
        f"{sum(d.counters.reconnects for d in drivers)} reconnects\n"
    )
    return 0 if frames > 0 else 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(run_demo(float(os.environ.get("HILGW_DEMO_SECONDS", "12"))))
