"""Fault campaign: one fault at a time, at a random moment, on the whole loop.

    python -m bench.fault_campaign [--only NAME ...] [--seed N] [--wall-clock]

Each row starts a fresh emulated cell (controller + gratings on E201 pty, CiA 406 and BiSS-CAN
through the CAN hub, Modbus TCP) and a fresh armed gateway (supervisor, driver hosts, trace
writer, loop as separate processes) compensating a looping PointProgram in mode "feedback",
with a UDP proxy between controller and gateway. After a warm-up it waits a random time,
injects the fault, holds it, clears it and watches the recovery.

The controller runs in paced lockstep: it sends on a 4 ms tick but waits up to REPLY_TIMEOUT_S
for each reply, so this shared 2-core machine's load does not count as late replies and each
fault's own effect shows, while the devices see robot time pass at wall-clock speed; or at
4 ms wall clock with --wall-clock.

"Bad-data correction", checked per cycle from the trace: the correction sent changed in a
cycle where a grating sample in use was flagged (anything but WARNING), older than the stale
limit, or more than BAD_DEVIATION_DEG away from the true output-side angle (the emulator's
plant + offset, logged in this process) at any moment in the STALE window before the sample
was taken. Every row must show 0.

Writes bench/results/fault_campaign.json; prints the markdown table and writes it into
docs/reliability.md (between the campaign markers).

Why one module past 500 lines: a benchmark script, its fault rows and the trace checks that
score them belong together.
"""

from __future__ import annotations

import argparse
import bisect
import dataclasses
import json
import os
import random
import resource
import signal
import socket
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from bench.cell_run import OFFSETS_DEG, CellRun, LoopingProgram, POINTS_DEG
from bench.common import write_result
from control.joints import JOINT_NUMBERS, joint_index
from control.robot_description import KR210_HOME_DEG
from drivers.sample import SampleFlags
from rsi.rob_layout import RobLayout
from rsi.robot_side import RobBuilder
from gateway.loop.states import GatewayState, HoldReason
from gateway.ipc.status_block import Command
from gateway.trace.read import read_trace, trace_info
from sim_devices.canhub import CanHub
from sim_devices.robot_rsi import RobotRsiStats

PATHS = {1: "e201-pty", 2: "cia406", 3: "modbus", 4: "biss-can"}
REPLY_TIMEOUT_S = 0.05
STALE_NS = 20_000_000
BAD_DEVIATION_DEG = 0.005  # one cycle's largest correction step (limits.step_deg)
ROBOT_TIMEOUT = 100
HOLD_CYCLES = 125  # how long an encoder fault is held: 0.5 s of robot time at 4 ms
RECOVERY_LIMIT_S = 10.0
_UNHEALTHY = HoldReason.SAMPLE_UNUSABLE | HoldReason.ROBOT_DATA | HoldReason.FAULT | HoldReason.COMPENSATOR
_UNUSABLE = int(~SampleFlags.WARNING) & 0xFFFF
REPO = Path(__file__).resolve().parent.parent
DOC = REPO / "docs" / "reliability.md"


@dataclass
class Fault:
    name: str
    group: str
    inject: Callable[[Any], None]
    clear: Callable[[Any], None] | None = None
    hold_cycles: int = HOLD_CYCLES
    note: str = ""
    lockstep: bool | None = None  # None: the campaign's default


class Truth:
    """The plant's output-side angles over time (monotonic ns), logged on every plant step."""

    def __init__(self, run: CellRun) -> None:
        plant = run.controller.plant
        self.times: list[int] = []
        self.angles: list[np.ndarray] = []
        offsets = np.asarray(OFFSETS_DEG)
        original = plant.step

        def step(command_deg, dt_s):
            original(command_deg, dt_s)
            self.times.append(time.monotonic_ns())
            self.angles.append(np.asarray(plant.actual_deg, float) + offsets)

        plant.step = step
        self.times.append(time.monotonic_ns())
        self.angles.append(np.asarray(plant.actual_deg, float) + offsets)

    def deviation_deg(self, joint: int, sample_ns: int, angle_deg: float, used_ns: int = 0) -> float:
        """Distance of `angle_deg` from the range the true angle took in the stale window.

        The window ends at `used_ns` (the cycle that used the sample) when that is later than
        the sample time + 1 ms: a driver may date a sample earlier than it was taken (CiA 406
        dates a TPDO by its SYNC; the device latched it when the SYNC arrived), never later.
        """
        lo = bisect.bisect_left(self.times, sample_ns - STALE_NS) - 1
        hi = bisect.bisect_right(self.times, max(sample_ns + 1_000_000, used_ns))
        index = joint_index(joint)
        window = [a[index] for a in self.angles[max(lo, 0) : max(hi, 1)]]
        low, high = min(window), max(window)
        if low <= angle_deg <= high:
            return 0.0
        return min(abs(angle_deg - low), abs(angle_deg - high))


# --- fault actions ----------------------------------------------------------------------


def device(run: CellRun, joint: int):
    return run.cell._devices[sorted(PATHS).index(joint)]


def readhead(run: CellRun, joint: int):
    return run.cell.readheads[joint]


def _set(getter: Callable[[Any], Any], key: str, value: Any) -> Callable[[Any], None]:
    return lambda run: setattr(getter(run), key, value)


def _freeze(joint: int) -> Callable[[Any], None]:
    def action(run):
        head = readhead(run, joint)
        head.status.frozen_counts = head.read()[0]

    return action


def _unfreeze(joint: int) -> Callable[[Any], None]:
    return lambda run: setattr(readhead(run, joint).status, "frozen_counts", None)


def _drop(count: int) -> Callable[[Any], None]:
    return lambda run: setattr(run.proxy, "drop_next", count)


def _restart_rsi(run: CellRun) -> None:
    """What the operator does after an RSI timeout stop: start the RSI context again (new IPOCs)."""
    controller = run.controller
    controller.wait(30.0)  # 100 late cycles at up to REPLY_TIMEOUT_S each
    carried = controller.stats
    controller.stats = RobotRsiStats()
    controller._ipoc = controller.settings.ipoc_start
    run.carried_stats.append(carried)
    controller.start(None)


def _ipoc_reset(run: CellRun) -> None:
    run.controller._ipoc = run.controller.settings.ipoc_start  # the controller restarted its context


class Spoofer:
    """Valid-looking <Rob> datagrams with wild values at 1 kHz from another source address."""

    def __init__(self, run: CellRun, bind_ip: str) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((bind_ip, 0))
        self.target = ("127.0.0.1", run.port)
        self.run = run
        self.stop = threading.Event()
        self.sent = 0
        self.thread = threading.Thread(target=self._send, daemon=True)
        self.thread.start()

    def _send(self) -> None:
        builder = RobBuilder(RobLayout(elements=("RIst", "AIPos", "ASPos", "Delay")))
        wild = (30.0, -60.0, 120.0, 40.0, 50.0, 60.0)
        while not self.stop.is_set():
            ipoc = self.run.controller.next_ipoc + 1
            self.sock.sendto(
                builder.build(ipoc, rist_mm_deg=[0] * 6, aipos_deg=wild, aspos_deg=wild, delay_count=0), self.target
            )
            self.sent += 1
            time.sleep(0.001)

    def close(self) -> None:
        self.stop.set()
        self.thread.join(1.0)
        self.sock.close()


def _spoof(bind_ip: str) -> Callable[[Any], None]:
    def action(run):
        run.spoofer = Spoofer(run, bind_ip)

    return action


def _unspoof(run: CellRun) -> None:
    run.spoofer.close()
    run.row_extra["spoofed_datagrams"] = run.spoofer.sent


HOSTILE = [
    b"<?xml version='1.0'?><!DOCTYPE r [<!ENTITY x 'y'>]><Rob><IPOC>1</IPOC></Rob>",
    b'<!DOCTYPE r [<!ENTITY a "aaaaaaaaaa"><!ENTITY b "&a;&a;&a;&a;&a;&a;">]><Rob>&b;</Rob>',
    b"<Rob Type='KUKA'><IPOC>1_0</IPOC></Rob>",
    b"\xff" * 5000,
    b"<Rob>" * 2000,
    b"",
    b'<Rob Type="KUKA"><AIPos A1="nan" A2="0" A3="0" A4="0" A5="0" A6="0"/><IPOC>99999999</IPOC></Rob>',
    b'<Rob Type="KUKA"><AIPos A1="1e308" A1="2" A3="0" A4="0" A5="0" A6="0"/><IPOC>99999999</IPOC></Rob>',
    b'<Rob Type="KUKA"><IPOC>-5</IPOC></Rob>',
    b'<Rob Type="KUKA"><IPOC>' + b"9" * 30 + b"</IPOC></Rob>",
]


def _hostile(run: CellRun) -> None:
    def blast():
        for _ in range(50):
            for datagram in HOSTILE:
                run.proxy.inject(datagram)
            time.sleep(0.01)

    run.row_extra["hostile_datagrams"] = 50 * len(HOSTILE)
    threading.Thread(target=blast, daemon=True).start()


def _hub_restart(run: CellRun) -> None:
    hub = run.cell._hub
    host, port = hub._listener.getsockname()[:2]
    hub.close()
    time.sleep(0.3)
    new_hub = CanHub(host, port)
    for attempt in range(50):
        try:
            new_hub.start()
            break
        except OSError:
            time.sleep(0.05)
            new_hub = CanHub(host, port)
    run.cell._hub = new_hub


def _hub_delay(delay_s: float) -> Callable[[Any], None]:
    def action(run):
        run.cell._hub.forward_delay_s = delay_s  # a buffering adapter / starved hub: every frame late

    return action


def _trace_disk_full(run: CellRun) -> None:
    """RLIMIT_FSIZE on the writer process: its writes fail with EFBIG as on a full disk."""
    pid = run.gateway.writer.pid
    size = max((p.stat().st_size for p in run.trace_dir.glob("*.csv")), default=0)
    run.row_extra["writer_pid_limited"] = pid
    resource.prlimit(
        pid, resource.RLIMIT_FSIZE, (size + 4096, resource.RLIM_INFINITY)
    )  # soft limit: can be lifted again


def _trace_disk_ok(run: CellRun) -> None:
    pid = run.row_extra["writer_pid_limited"]
    try:
        resource.prlimit(pid, resource.RLIMIT_FSIZE, (resource.RLIM_INFINITY, resource.RLIM_INFINITY))
    except ProcessLookupError:
        pass


def _kill(role: str) -> Callable[[Any], None]:
    def action(run):
        pid = next(pid for name, pid in run.pids().items() if name.startswith(role))
        run.row_extra["killed_pid"] = pid
        os.kill(pid, signal.SIGKILL)

    return action


def _sigstop_loop(run: CellRun) -> None:
    pid = run.gateway.loop_process.pid
    os.kill(pid, signal.SIGSTOP)
    time.sleep(0.1)
    os.kill(pid, signal.SIGCONT)


def faults() -> list[Fault]:
    e201, cia, modbus, bisscan = 1, 2, 3, 4
    rows = [
        Fault("baseline (no fault)", "-", lambda run: None),
        Fault("robot loss burst 1", "robot", _drop(1), hold_cycles=5),
        Fault("robot loss burst 5", "robot", _drop(5), hold_cycles=10),
        Fault("robot loss burst 50", "robot", _drop(50), hold_cycles=60),
        Fault(
            "robot loss beyond Timeout (120)",
            "robot",
            _drop(ROBOT_TIMEOUT + 20),
            _restart_rsi,
            hold_cycles=0,
            note="controller stops (RSITimeout); RSI restarted with new IPOCs",
        ),
        Fault(
            "late replies (80 ms, 40 cycles)",
            "robot",
            _set(lambda r: r.proxy, "reply_delay_ns", 80_000_000),
            _set(lambda r: r.proxy, "reply_delay_ns", 0),
            hold_cycles=40,
        ),
        Fault(
            "duplicated datagrams",
            "robot",
            _set(lambda r: r.proxy, "duplicate", True),
            _set(lambda r: r.proxy, "duplicate", False),
        ),
        Fault(
            "reordered datagrams",
            "robot",
            _set(lambda r: r.proxy, "reorder", True),
            _set(lambda r: r.proxy, "reorder", False),
        ),
        Fault("IPOC reset", "robot", _ipoc_reset, hold_cycles=0),
        Fault("spoofing sender 127.0.0.2 (1 kHz)", "robot", _spoof("127.0.0.2"), _unspoof, hold_cycles=300),
        Fault("spoofing sender, robot IP other port", "robot", _spoof("127.0.0.1"), _unspoof, hold_cycles=300),
        Fault("hostile XML from the robot address", "robot", _hostile, hold_cycles=100),
    ]
    for joint, label in ((e201, "E201 J1"), (cia, "CiA406 J2"), (modbus, "Modbus J3"), (bisscan, "BiSS-CAN J4")):
        rows.append(
            Fault(
                f"{label}: nE",
                "encoder",
                _set(lambda r, j=joint: readhead(r, j).status, "error", True),
                _set(lambda r, j=joint: readhead(r, j).status, "error", False),
            )
        )
        rows.append(
            Fault(
                f"{label}: nW",
                "encoder",
                _set(lambda r, j=joint: readhead(r, j).status, "warning", True),
                _set(lambda r, j=joint: readhead(r, j).status, "warning", False),
            )
        )
        rows.append(Fault(f"{label}: frozen value", "encoder", _freeze(joint), _unfreeze(joint)))
    faults_of = lambda j: lambda r: device(r, j).faults if j != e201 else device(r, j).device.faults  # noqa: E731
    rows += [
        Fault(
            "E201 J1: CRC storm",
            "encoder",
            _set(faults_of(e201), "crc_error_rate", 1.0),
            _set(faults_of(e201), "crc_error_rate", 0.0),
        ),
        Fault(
            "E201 J1: silence", "encoder", _set(faults_of(e201), "silent", True), _set(faults_of(e201), "silent", False)
        ),
        Fault(
            "E201 J1: unplug/replug", "encoder", lambda r: device(r, e201).unplug(), lambda r: device(r, e201).replug()
        ),
        Fault(
            "CiA406 J2: EMCY storm",
            "encoder",
            _set(faults_of(cia), "emcy_storm_hz", 50.0),
            _set(faults_of(cia), "emcy_storm_hz", 0.0),
        ),
        Fault(
            "CiA406 J2: alarm (EMCY FF00h)",
            "encoder",
            _set(faults_of(cia), "alarm_bits", 1),
            _set(faults_of(cia), "alarm_bits", 0),
        ),
        Fault(
            "CiA406 J2: PDOs stop (silence)",
            "encoder",
            _set(faults_of(cia), "drop_pdo_rate", 1.0),
            _set(faults_of(cia), "drop_pdo_rate", 0.0),
        ),
        Fault(
            "CiA406 J2: heartbeat stops",
            "encoder",
            _set(faults_of(cia), "heartbeat_stopped", True),
            _set(faults_of(cia), "heartbeat_stopped", False),
        ),
        Fault(
            "Modbus J3: timeouts (silent)",
            "encoder",
            _set(faults_of(modbus), "silent", True),
            _set(faults_of(modbus), "silent", False),
        ),
        Fault(
            "Modbus J3: exception replies",
            "encoder",
            _set(faults_of(modbus), "exception_rate", 1.0),
            _set(faults_of(modbus), "exception_rate", 0.0),
        ),
        Fault(
            "Modbus J3: BiSS CRC errors",
            "encoder",
            _set(faults_of(modbus), "crc_error_rate", 1.0),
            _set(faults_of(modbus), "crc_error_rate", 0.0),
        ),
        Fault(
            "Modbus J3: module frozen",
            "encoder",
            _set(faults_of(modbus), "frozen", True),
            _set(faults_of(modbus), "frozen", False),
        ),
        Fault(
            "BiSS-CAN J4: CRC storm",
            "encoder",
            _set(faults_of(bisscan), "crc_error_rate", 1.0),
            _set(faults_of(bisscan), "crc_error_rate", 0.0),
        ),
        Fault(
            "BiSS-CAN J4: silence",
            "encoder",
            _set(faults_of(bisscan), "silent", True),
            _set(faults_of(bisscan), "silent", False),
        ),
        Fault(
            "BiSS-CAN J4: adapter frozen (resends)",
            "encoder",
            _set(faults_of(bisscan), "frozen", True),
            _set(faults_of(bisscan), "frozen", False),
        ),
        Fault("CAN hub restart", "encoder", _hub_restart, hold_cycles=0),
        Fault(
            "CAN hub holds frames 30 ms",
            "encoder",
            _hub_delay(0.03),
            _hub_delay(0.0),
            note="J2 and J4 samples must come out older than the stale limit, not fresh",
        ),
        Fault("trace disk full (RLIMIT_FSIZE)", "trace", _trace_disk_full, _trace_disk_ok, hold_cycles=400),
        Fault("SIGKILL driver host (E201)", "process", _kill("driver_host:e201"), hold_cycles=0),
        Fault("SIGKILL driver host (CAN)", "process", _kill("driver_host:slcan"), hold_cycles=0),
        Fault("SIGKILL driver host (Modbus)", "process", _kill("driver_host:modbus"), hold_cycles=0),
        Fault("SIGKILL trace writer", "process", _kill("trace_writer"), hold_cycles=0),
        Fault("SIGSTOP loop 100 ms", "process", _sigstop_loop, hold_cycles=0),
        Fault(
            "SIGKILL loop",
            "process",
            _kill("loop"),
            hold_cycles=0,
            note="by design the supervisor then stops (hilgw run exits 1; systemd restarts the service)",
        ),
    ]
    return rows


# --- one row ------------------------------------------------------------------------------


def _wait_cycles(run: CellRun, cycles: int, timeout_s: float = 30.0) -> None:
    target = run.controller.stats.cycles + cycles
    deadline = time.monotonic() + timeout_s
    while run.controller.stats.cycles < target and time.monotonic() < deadline and not run.controller.stats.stopped:
        time.sleep(0.002)


def _pace(controller: Any, cycle_s: float) -> None:
    """Paced lockstep: send on a 4 ms tick like the real controller, but wait up to
    REPLY_TIMEOUT_S for each reply (so machine load is not counted as late replies, while the
    emulated devices see robot time run at wall-clock speed, as real devices do)."""
    original = controller._cycle
    state = {"next": time.perf_counter()}

    def cycle(deadline_ns):
        now = time.perf_counter()
        if now < state["next"]:
            time.sleep(state["next"] - now)
        state["next"] = max(state["next"] + cycle_s, time.perf_counter() - cycle_s)
        original(deadline_ns)

    controller._cycle = cycle


def _healthy(run: CellRun) -> bool:
    status = run.gateway.read_status()
    return status is not None and status.state == GatewayState.ARMED and not status.hold_reason & _UNHEALTHY


def _replaced(run: CellRun) -> bool:
    """A killed process counts as recovered only once its successor runs (its old samples may
    still be fresh for a moment after the kill)."""
    killed = run.row_extra.get("killed_pid")
    return killed is None or killed not in run.pids().values()


def run_fault(fault: Fault, rng: random.Random, lockstep: bool) -> dict[str, Any]:
    program = LoopingProgram(POINTS_DEG, KR210_HOME_DEG, settle_timeout_s=3.0, min_dwell_s=0.1)
    run = CellRun(
        cycle_ms=4, lockstep=lockstep, paths=PATHS, program=program, timeout_count=ROBOT_TIMEOUT, use_proxy=True
    )
    run.carried_stats = []
    run.row_extra = {}
    row: dict[str, Any] = {
        "fault": fault.name,
        "group": fault.group,
        "note": fault.note,
        "mode": "lockstep" if lockstep else "4 ms wall clock",
    }
    with run:
        run.controller.settings = dataclasses.replace(run.controller.settings, reply_timeout_s=REPLY_TIMEOUT_S)
        if lockstep:
            _pace(run.controller, 0.004)
        truth = Truth(run)
        run.controller.start(None)
        deadline = time.monotonic() + 30.0
        while not any(r.settled_s is not None for r in program.results) and time.monotonic() < deadline:
            time.sleep(0.01)  # warm-up: the first point compensated and settled
        _wait_cycles(run, rng.randint(20, 400))  # the random moment
        before = (run.controller.stats.late, run.controller.stats.faulty)
        fault_ns = time.monotonic_ns()
        fault.inject(run)
        _wait_cycles(run, fault.hold_cycles)
        if fault.clear is not None:
            fault.clear(run)
        cleared_ns = time.monotonic_ns()
        reset_sent = False
        next_reset = 0.0
        recovered_ns = None
        loop_dead = False
        deadline = time.monotonic() + RECOVERY_LIMIT_S
        time.sleep(0.02)
        while time.monotonic() < deadline:
            if not run.gateway.loop_process.is_alive():
                loop_dead = True
                break
            status = run.gateway.read_status()
            if status is not None and status.state == GatewayState.FAULT and time.monotonic() >= next_reset:
                run.gateway.command(Command.RESET)  # as an operator would, again if it latches again
                reset_sent = True
                next_reset = time.monotonic() + 1.0
            elif status is not None and status.state == GatewayState.PASSIVE and reset_sent:
                run.gateway.command(Command.ARM)  # a reset disarms: the operator arms again
            if _healthy(run) and not run.controller.stats.stopped and _replaced(run):
                recovered_ns = time.monotonic_ns()
                break
            time.sleep(0.005)
        replies_before = run.controller.stats.replies_ok
        _wait_cycles(run, 200, timeout_s=10.0)  # then keep going: it must stay up
        answering_after = run.controller.stats.replies_ok > replies_before
        run.controller.stop()
        stats = run.controller.stats
        status = run.gateway.read_status()
        counters = dict(status.counters) if status is not None else {}
        host_restarts = run.gateway.host_restarts
        watch_messages = [m for m in run.messages if "died" in m or "watch:" in m]
    all_stats = run.carried_stats + [stats]
    row.update(
        {
            "kept_answering": bool(answering_after) and not loop_dead,
            "loop_alive": not loop_dead,
            "reset_needed": reset_sent,
            "recovery_s": round((recovered_ns - cleared_ns) / 1e9, 3) if recovered_ns is not None else None,
            "fault_held_s": round((cleared_ns - fault_ns) / 1e9, 3),
            "controller": {
                "cycles": sum(s.cycles for s in all_stats),
                "late": sum(s.late for s in all_stats),
                "faulty": sum(s.faulty for s in all_stats),
                "late_in_fault": sum(s.late for s in all_stats) - before[0],
                "faulty_in_fault": sum(s.faulty for s in all_stats) - before[1],
                "stopped": any(
                    s.stopped and s.stop_reason is not None and s.stop_reason.name != "USER" for s in all_stats
                ),
                "stop_reasons": sorted({s.stop_reason.name for s in all_stats if s.stop_reason}),
                "stale_replies": sum(s.stale_replies for s in all_stats),
                "foreign": sum(s.foreign_datagrams for s in all_stats),
            },
            "gateway_counters": {
                k: counters.get(k)
                for k in (
                    "packets",
                    "replies",
                    "rejected",
                    "wrong_source",
                    "duplicates",
                    "reordered",
                    "gaps",
                    "lost_cycles",
                    "sessions",
                    "holds",
                    "clamps",
                    "trace_dropped",
                    "internal_errors",
                )
            },
            "host_restarts": host_restarts,
            "supervisor": watch_messages,
            **run.row_extra,
        }
    )
    row.update(analyse_trace(run.trace_dir, truth, fault_ns))
    run.cleanup()
    return row


def analyse_trace(trace_dir: Path, truth: Truth, fault_ns: int) -> dict[str, Any]:
    info = trace_info(trace_dir)
    trace = read_trace(trace_dir)
    joints = sorted(PATHS)
    corr = np.stack([trace[f"corr.a{joint}_deg"] for joint in JOINT_NUMBERS], axis=1)
    steps = np.abs(np.diff(corr, axis=0)).max(axis=1) if len(corr) > 1 else np.zeros(0)
    # Records missing from the trace (write errors, a killed writer) join cycles that were not
    # consecutive: a change across such a gap happened in cycles the trace does not show.
    consecutive = np.diff(trace["seq"].astype(np.int64)) == 1 if len(corr) > 1 else np.zeros(0, bool)
    steps = np.where(consecutive, steps, 0.0)
    recv = trace["recv_ns"]
    bad = []
    worst_deviation = 0.0
    holds = trace["hold_reason"].astype(int)
    for k in np.flatnonzero(steps > 1e-12) + 1:
        if holds[k] & HoldReason.NEW_SESSION and not np.any(corr[k]):
            continue  # the correction back to zero with the robot's new RSI session: no data in it
        reasons = []
        for j in joints:
            flags = int(trace[f"j{j}.sample_flags"][k])
            age = int(trace[f"j{j}.sample_age_ns"][k])
            angle = float(trace[f"j{j}.angle_deg"][k])
            if flags & _UNUSABLE:
                reasons.append(f"j{j} flags {flags:#x}")
            elif age > STALE_NS or age < -STALE_NS:
                reasons.append(f"j{j} age {age / 1e6:.1f} ms")
            else:
                deviation = truth.deviation_deg(j, int(recv[k]) - age, angle, int(recv[k]))
                worst_deviation = max(worst_deviation, deviation)
                if deviation > BAD_DEVIATION_DEG:
                    reasons.append(f"j{j} {deviation:.4f} deg off the truth")
        if reasons:
            bad.append({"seq": int(trace["seq"][k]), "step_deg": float(steps[k - 1]), "why": reasons})
    after = recv[1:] >= fault_ns
    intact = info["missing_records"] == info["dropped"] + info["lost_to_write_errors"] and info["partial_rows"] == 0
    return {
        "cycles_traced": int(len(recv)),
        "bad_data_corrections": len(bad),
        "bad_examples": bad[:3],
        "max_step_deg": round(float(steps.max()) if steps.size else 0.0, 6),
        "max_step_after_fault_deg": round(float(steps[after].max()) if after.any() else 0.0, 6),
        "max_truth_deviation_at_a_change_deg": round(worst_deviation, 6),
        "trace": {
            "records": info["records"],
            "missing": info["missing_records"],
            "dropped": info["dropped"],
            "lost_to_write_errors": info["lost_to_write_errors"],
            "partial_rows": info["partial_rows"],
            "sequence_restarts": info["sequence_restarts"],
            "segments": len(info["segments"]),
            "intact": bool(intact),
        },
    }


# --- report -------------------------------------------------------------------------------


def markdown(rows: list[dict[str, Any]]) -> str:
    lines = [
        "| fault | kept answering | bad-data corrections | largest step (deg) | recovery (s) "
        "| controller: late / faulty / stopped | trace |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        c = r["controller"]
        recovery = "n/a" if r["recovery_s"] is None else f"{r['recovery_s']:.2f}"
        if r["reset_needed"]:
            recovery += " (after RESET + ARM)"
        t = r["trace"]
        trace = (
            "intact"
            if t["intact"] and not t["missing"]
            else (
                f"{t['missing']} missing ({t['dropped']} dropped, {t['lost_to_write_errors']} write errors, counted)"
                if t["intact"]
                else f"NOT intact: {t['missing']} missing, {t['partial_rows']} partial"
            )
        )
        stopped = "stopped (" + ",".join(s for s in c["stop_reasons"] if s != "USER") + ")" if c["stopped"] else "no"
        bad = str(r["bad_data_corrections"])
        if r["bad_data_corrections"]:
            causes = sorted(
                {
                    why.split(" ", 1)[0] + (" off truth" if "truth" in why else " flagged/stale")
                    for example in r["bad_examples"]
                    for why in example["why"]
                }
            )
            bad += f" ({', '.join(causes)}; max {r['max_truth_deviation_at_a_change_deg']:.3f} deg)"
        lines.append(
            f"| {r['fault']} | {'yes' if r['kept_answering'] else 'NO'} | {bad} "
            f"| {r['max_step_deg']:.4f} | {recovery} | {c['late']} / {c['faulty']} / {stopped} | {trace} |"
        )
    return "\n".join(lines)


def write_doc(table: str, header: str) -> None:
    begin, end = "<!-- fault-campaign:begin -->", "<!-- fault-campaign:end -->"
    text = DOC.read_text() if DOC.exists() else "# Reliability\n\n" + begin + "\n" + end + "\n"
    if begin not in text:
        text += "\n" + begin + "\n" + end + "\n"
    head, rest = text.split(begin, 1)
    _, tail = rest.split(end, 1)
    DOC.write_text(head + begin + "\n" + header + "\n\n" + table + "\n" + end + tail)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", nargs="*", default=None, help="run rows whose name contains one of these")
    parser.add_argument("--seed", type=int, default=8)
    parser.add_argument("--wall-clock", action="store_true", help="controller at 4 ms wall clock, not lockstep")
    parser.add_argument("--no-doc", action="store_true", help="do not rewrite docs/reliability.md")
    parser.add_argument("--render", metavar="JSON", help="only re-render the table from a saved result")
    parser.add_argument("--resume", metavar="JSON", help="keep the rows of a saved (partial) result, run the rest")
    args = parser.parse_args(argv)
    if args.render:
        saved = json.loads(Path(args.render).read_text())
        table = markdown(saved["rows"])
        print(table)
        if not args.no_doc:
            write_doc(table, saved.get("doc_header", "Rendered from " + args.render))
        return 0
    rng = random.Random(args.seed)
    selected = [f for f in faults() if not args.only or any(o.lower() in f.name.lower() for o in args.only)]
    rows = []
    done = {}
    if args.resume:
        done = {r["fault"]: r for r in json.loads(Path(args.resume).read_text())["rows"]}
    started = time.monotonic()
    for fault in selected:
        lockstep = fault.lockstep if fault.lockstep is not None else not args.wall_clock
        if fault.name in done:
            rng.random()
            rows.append(done[fault.name])
            continue
        try:
            row = run_fault(fault, rng, lockstep)
        except Exception as exc:  # a broken row must not end the campaign; it shows as an error
            print(f"{fault.name}: bench error {exc!r}", flush=True)
            continue
        rows.append(row)
        write_result("fault_campaign", {"partial": True, "rows": rows})  # survives an interrupted run
        print(
            f"{row['fault']}: answering={row['kept_answering']} bad={row['bad_data_corrections']} "
            f"step={row['max_step_deg']} recovery={row['recovery_s']} late={row['controller']['late']} "
            f"faulty={row['controller']['faulty']} stopped={row['controller']['stopped']} "
            f"trace={row['trace']}",
            flush=True,
        )
    table = markdown(rows)
    result = {
        "duration_s": round(time.monotonic() - started, 1),
        "seed": args.seed,
        "reply_timeout_s": REPLY_TIMEOUT_S,
        "bad_deviation_deg": BAD_DEVIATION_DEG,
        "paths": PATHS,
        "rows": rows,
        "table_markdown": table,
    }
    path = write_result("fault_campaign", result)
    header = (
        f"Measured {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())} with `python -m bench.fault_campaign"
        f" --seed {args.seed}{' --wall-clock' if args.wall_clock else ''}` ({len(rows)} rows, "
        f"{result['duration_s']:.0f} s; controller {'4 ms wall clock' if args.wall_clock else 'in lockstep'},"
        f" reply timeout {REPLY_TIMEOUT_S * 1000:.0f} ms; details in bench/results/fault_campaign.json)."
    )
    result["doc_header"] = header
    write_result("fault_campaign", result)
    print(table)
    if not args.no_doc and not args.only:
        write_doc(table, header)
    print(f"wrote {path}")
    return 1 if any(r["bad_data_corrections"] for r in rows) else 0


if __name__ == "__main__":
    raise SystemExit(main())
