"""`hilgw demo`: the gateway compensating an emulated cell, through every real layer.

The emulated KUKA controller talks RSI over UDP at 12 ms wall clock and plays a point
program (PTP, wait for Settled, measure, move on); its axes are the digital twin's (a KR210
drawn from the shipped error budget, with servo dynamics, backlash and gravity twist). Four
gratings sit on the four real device paths: E201 over a pty (A1), CiA 406 through the CAN
hub (A2), Modbus TCP (A3), raw BiSS frames over CAN (A4), reading the twin's output-side
angles. The gateway, armed in feedback mode, drives each grating joint to its commanded
angle and raises Settled. The run ends with a table per point, the controller's counters and
where the cycle trace is.
"""

from __future__ import annotations

import socket
import sys
import tempfile
import time
from pathlib import Path
from typing import TextIO

from control.robot_description import KR210_HOME_DEG
from gateway.trace.schema import TraceFlags
from gateway.loop.states import GatewayState
from gateway.ops.supervisor import Gateway
from gateway.trace.read import read_trace, trace_info
from sim_devices.cell import CellSpec, EmulatedCell
from sim_devices.budget import load_budget
from sim_devices.program import PointProgram
from sim_devices.robot_rsi import StopReason
from sim_devices.twin import KR210Twin
from sim_devices.twin_plant import TwinAxisPlant

POINTS_DEG = (
    (10.0, -80.0, 85.0, 0.0, 30.0, 0.0),
    (-8.0, -95.0, 100.0, 5.0, 40.0, -5.0),
    (15.0, -70.0, 75.0, -5.0, 25.0, 10.0),
    (0.0, -85.0, 95.0, 0.0, 35.0, 0.0),
)


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def run_cell_demo(out_dir: Path | None = None, out: TextIO = sys.stdout, seed: int = 3) -> int:
    base = Path(out_dir or tempfile.mkdtemp(prefix="hilgw-demo-"))
    out_dir = base / time.strftime("run-%Y%m%dT%H%M%S")  # never mix two runs' traces
    out_dir.mkdir(parents=True, exist_ok=True)
    program = PointProgram(POINTS_DEG, KR210_HOME_DEG, settle_timeout_s=8.0, speed_fraction=0.25)
    twin = KR210Twin(load_budget(seed=seed))
    twin.set_run("sampling")
    plant = TwinAxisPlant(twin, start_deg=KR210_HOME_DEG)
    spec = CellSpec(
        gateway_port=_free_port(),
        cycle_ms=12,
        lockstep=False,
        program=program,
        paths={1: "e201-pty", 2: "cia406", 3: "modbus", 4: "biss-can"},
        start_deg=KR210_HOME_DEG,
        plant=plant,
        readhead_params=twin.readhead_params,
        angle_source_factory=plant.angle_source_factory,
    )
    out.write(
        "hil-gateway demo: emulated KUKA controller (RSI, 12 ms) + gratings on E201/pty (A1), "
        "CiA 406/CAN hub (A2), Modbus TCP (A3), raw BiSS over CAN (A4)\n"
    )
    out.write(
        f"the robot is the digital twin of a KR210 R2700 extra (shipped error budget, seed {seed}): zero "
        "offsets, gravity twist, lost motion by approach, transmission error, servo dead time and lag; "
        "the gateway drives the grating joints to the commanded angles (feedback mode)\n"
    )
    out.flush()
    with EmulatedCell(spec) as cell:
        cell_file = out_dir / "demo-cell.toml"
        cell_file.write_text(cell.cell_toml(trace_dir=out_dir / "traces", mode="feedback"))
        gateway = Gateway(str(cell_file), arm=True, log=lambda m: None)
        gateway.start()
        controller = cell.controller
        started = time.monotonic()
        try:
            controller.start()
            last_line = 0.0
            while not program.done and not controller.stats.stopped and time.monotonic() - started < 120:
                time.sleep(0.05)
                if time.monotonic() - last_line >= 1.0:
                    last_line = time.monotonic()
                    status = gateway.read_status()
                    state = GatewayState(status.state).name if status else "-"
                    errors = " ".join(
                        f"{j.error_deg * 1000:+7.2f}" if j.error_deg == j.error_deg else "    ---"
                        for j in (status.joints[:4] if status else ())
                    )
                    out.write(
                        f"  t={time.monotonic() - started:5.1f}s point {program.current_index + 1}/"
                        f"{len(POINTS_DEG)} {program.phase.value:<8} gateway {state:<8} "
                        f"joint error A1..A4 [mdeg] {errors}  settled {int(status.settled) if status else 0}\n"
                    )
                    out.flush()
            time.sleep(0.3)
        finally:
            stats = controller.stop()
            status = gateway.read_status()
            gateway.stop()
    trace = read_trace(out_dir / "traces")
    info = trace_info(out_dir / "traces")
    out.write("\npoint  settle time [s]  A1 error [mdeg]  A2 error [mdeg]  A3 error [mdeg]  A4 error [mdeg]\n")
    cycle_s = spec.cycle_ms / 1000.0
    for result in program.results:
        settle = "timed out" if result.timed_out else f"{result.settled_s - result.arrived_s:6.2f}"
        # The loop's error in the last settled cycle before the robot measured, found by IPOC
        # (the controller's IPOC advances one step per cycle of its own clock).
        measured_ipoc = (
            controller.settings.ipoc_start
            + int(round((result.measured_s or 0.0) / cycle_s)) * controller.settings.ipoc_step
        )
        arrived_ipoc = (
            controller.settings.ipoc_start + int(round(result.arrived_s / cycle_s)) * controller.settings.ipoc_step
        )
        candidates = (
            (trace["ipoc"] <= measured_ipoc)
            & (trace["ipoc"] >= arrived_ipoc)
            & ((trace["flags"] & TraceFlags.SETTLED) != 0)
        ).nonzero()[0]
        if len(candidates):
            errors = "  ".join(f"{trace[f'j{j}.error_deg'][candidates[-1]] * 1000:15.3f}" for j in (1, 2, 3, 4))
        else:
            errors = "  ".join(f"{'not settled':>15}" for _ in (1, 2, 3, 4))
        out.write(f"{result.index + 1:>5}  {settle:>15}  {errors}\n")
    c = status.counters if status else {}
    out.write(
        f"\ncontroller: {stats.cycles} cycles, late {stats.late}, faulty {stats.faulty}, stopped {stats.stopped}\n"
    )
    out.write(
        f"gateway: replies {c.get('replies')}, rejected {c.get('rejected')}, holds {c.get('holds')}, "
        f"clamps {c.get('clamps')}, slow (>2 ms) {c.get('slow_service')}\n"
    )
    out.write(
        f"correction held at the end [deg]: {[round(float(v), 4) for v in controller.total_correction_deg[:4]]}"
        " (what the motor side needed to put the output side on target)\n"
    )
    out.write(
        f"cycle trace: {info['records']} records in {len(info['segments'])} segment(s), dropped "
        f"{info['dropped']} -> {out_dir / 'traces'}  (plot it: hilgw trace plot {out_dir / 'traces'})\n"
    )
    ok = stats.faulty == 0 and stats.stop_reason in (None, StopReason.USER) and len(program.results) == len(POINTS_DEG)
    return 0 if ok else 1
