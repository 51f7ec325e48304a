"""A whole gateway against the whole emulated cell, for the soak and the fault campaign.

`CellRun` starts the emulated cell (controller + gratings on their real device paths), writes
its cell file, starts the gateway armed (supervisor in this process, loop / driver hosts /
trace writer as their own processes, as `hilgw run` does) and keeps `Gateway.watch()` running
so dead children are restarted as in production. `LoopingProgram` plays a point sequence
over and over so a run can last as long as it needs to.
"""

from __future__ import annotations

import socket
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from bench.udp_proxy import UdpProxy
from control.robot_description import KR210_HOME_DEG
from gateway.ops.supervisor import Gateway
from sim_devices.cell import CellSpec, EmulatedCell
from sim_devices.program import PointProgram
from sim_devices.robot_rsi import SensorInputs

POINTS_DEG = (
    (5.0, -80.0, 85.0, 0.0, 10.0, 0.0),
    (-3.0, -95.0, 100.0, 0.0, 20.0, 0.0),
    (2.0, -85.0, 95.0, 0.0, 15.0, 0.0),
)
OFFSETS_DEG = (0.02, -0.015, 0.01, 0.0, 0.0, 0.0)
THREE_PATHS = {1: "e201-pty", 2: "cia406", 3: "modbus"}


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rss_kib(pid: int) -> int | None:
    """Resident set size of a process in KiB (from /proc), None if it is gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


class LoopingProgram:
    """A PointProgram that starts over from its last point when it is done (forever)."""

    def __init__(
        self,
        points_deg: Sequence[Sequence[float]],
        start_deg: Sequence[float],
        settle_timeout_s: float = 4.0,
        min_dwell_s: float = 0.2,
    ) -> None:
        self.points_deg = [tuple(p) for p in points_deg]
        self.settle_timeout_s = settle_timeout_s
        self.min_dwell_s = min_dwell_s
        self.laps = 0
        self.finished: list[Any] = []  # PointResults of completed laps
        self._program = self._new(start_deg)
        self._offset_s = 0.0

    def _new(self, start_deg: Sequence[float]) -> PointProgram:
        return PointProgram(
            self.points_deg, start_deg, settle_timeout_s=self.settle_timeout_s, min_dwell_s=self.min_dwell_s
        )

    @property
    def results(self) -> list[Any]:
        return self.finished + self._program.results

    def setpoint_deg(self, time_s: float, inputs: SensorInputs) -> np.ndarray:
        if self._program.done:
            self.laps += 1
            self.finished.extend(self._program.results)
            self._program = self._new(self.points_deg[-1])
            self._offset_s = time_s
        return self._program.setpoint_deg(time_s - self._offset_s, inputs)


@dataclass
class CellRun:
    """Cell + armed gateway; use as a context manager."""

    cycle_ms: int = 4
    lockstep: bool = False
    paths: Mapping[int, str] = field(default_factory=lambda: dict(THREE_PATHS))
    program: Any = None
    timeout_count: int = 100
    trace_root: Path | None = None
    extra_toml: str = ""
    noise_counts: float = 0.0
    use_proxy: bool = False  # put a fault-injecting UDP proxy between controller and gateway
    # CiA 406 SYNC period: one SYNC per RSI cycle (the cell file's default of 1 ms makes this
    # 2-core machine's Python CAN host fall behind and deliver old PDOs as fresh ones).
    can_sync_ms: float | None = 4.0
    # BiSS-over-CAN adapter rate: one frame per RSI cycle, for the same reason (every frame is
    # parsed in Python by every CAN client, the emulated CiA 406 device included).
    biss_can_rate_hz: float = 250.0

    def __post_init__(self) -> None:
        self._tmp = tempfile.TemporaryDirectory(prefix="hilgw-run-")
        root = self.trace_root or Path(self._tmp.name)
        self.trace_dir = root / "traces"
        self.cell_file = root / "cell.toml"
        self.port = free_udp_port()  # what the gateway binds
        self.proxy: UdpProxy | None = None
        robot_target_port = self.port
        if self.use_proxy:
            self.proxy = UdpProxy(("127.0.0.1", self.port))
            robot_target_port = self.proxy.front_port
        if self.program is None:
            self.program = LoopingProgram(POINTS_DEG, KR210_HOME_DEG)
        self.spec = CellSpec(
            gateway_port=robot_target_port,
            cycle_ms=self.cycle_ms,
            lockstep=self.lockstep,
            program=self.program,
            paths=dict(self.paths),
            output_offset_deg=OFFSETS_DEG,
            timeout_count=self.timeout_count,
            noise_counts=self.noise_counts,
            biss_can_rate_hz=self.biss_can_rate_hz,
        )
        self.cell = EmulatedCell(self.spec)
        self.gateway: Gateway | None = None
        self.messages: list[str] = []
        self._watching = threading.Event()
        self._watcher: threading.Thread | None = None

    def start(self) -> CellRun:
        self.cell.start()
        self.trace_dir.mkdir(parents=True, exist_ok=True)
        for entry in self.cell.encoders:
            if entry["type"] == "cia406" and self.can_sync_ms is not None:
                entry["sync_period_ms"] = self.can_sync_ms
        self.cell_file.write_text(self.cell.cell_toml(trace_dir=self.trace_dir, mode="feedback", extra=self.extra_toml))
        if self.proxy is not None:
            self.proxy.start()
        self.gateway = Gateway(
            str(self.cell_file), arm=True, log=self._log, port_override=self.port if self.proxy is not None else None
        )
        try:
            self.gateway.start()
        except BaseException:
            self.cell.close()
            raise
        self._watching.set()
        self._watcher = threading.Thread(target=self._watch, name="supervisor-watch", daemon=True)
        self._watcher.start()
        return self

    def _log(self, message: str) -> None:
        self.messages.append(f"{time.monotonic():.3f} {message}")

    def _watch(self) -> None:
        while self._watching.is_set():
            reason = self.gateway.watch() if self.gateway is not None else None
            if reason:
                self._log(f"watch: {reason}")
                return
            time.sleep(0.1)

    @property
    def controller(self):
        return self.cell.controller

    def pids(self) -> dict[str, int]:
        """Every gateway process by role."""
        gateway = self.gateway
        assert gateway is not None
        found = {"supervisor": _own_pid()}
        if gateway.loop_process is not None:
            found["loop"] = gateway.loop_process.pid
        if gateway.writer is not None:
            found["trace_writer"] = gateway.writer.pid
        for host in gateway.hosts:
            found[f"driver_host:{host.name}"] = host.process.pid
        return found

    def stop(self) -> None:
        self._watching.clear()
        if self._watcher is not None:
            self._watcher.join(2.0)
        if self.controller is not None:
            self.controller.stop()
        if self.gateway is not None:
            self.gateway.stop()
        if self.proxy is not None:
            self.proxy.close()
        self.cell.close()

    def cleanup(self) -> None:
        self._tmp.cleanup()

    def __enter__(self) -> CellRun:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def _own_pid() -> int:
    import os

    return os.getpid()
