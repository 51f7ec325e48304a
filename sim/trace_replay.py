"""`hilgw trace replay`: play a recorded session's robot program into a gateway again.

The emulated KUKA controller (sim_devices.robot_rsi) is configured from the robot's RSI
Ethernet config and plays the recorded program setpoints (ASPos minus the recorded
correction, see sim_devices.recorded_program), one per cycle, then stops. The gateway under
test answers as it would on the cell and adds its own corrections. Useful to try a new
build, gains or limits against the motion of a real session. The axes follow the replayed
setpoints through the emulator's servo model: AIPos is the emulator's, not the recording's.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rsi.ethernet_config import EthernetConfigError, load_ethernet_config
from rsi.elements import CorrectionMode
from gateway.trace.read import TraceReadError, read_sidecar, read_trace, segment_files
from gateway.trace.schema import TraceFlags
from sim_devices.recorded_program import RecordedProgram, program_setpoints_deg
from sim_devices.robot_rsi import (
    AxisPlant,
    EmulatedRobotController,
    RobotRsiSettings,
    RobotRsiStats,
)


@dataclass(frozen=True)
class ReplayResult:
    """What a replay did: the controller's counters and what the gateway signalled."""

    cycles: int
    late: int
    faulty: int
    stopped_early: bool
    stop_reason: str
    settled_cycles: int
    recorded_settled_cycles: int
    stats: RobotRsiStats

    def summary(self) -> str:
        return (
            f"replayed {self.cycles} cycles: late {self.late}, faulty {self.faulty}, "
            f"{'stopped early: ' + self.stop_reason if self.stopped_early else 'ran to the end'}; "
            f"Settled in {self.settled_cycles} cycles (recording: {self.recorded_settled_cycles})"
        )


@dataclass(frozen=True)
class RecordedSession:
    """The parts of a trace a replay needs."""

    setpoints_deg: np.ndarray
    ipoc_start: int
    ipoc_step: int
    cycle_ms: int | None
    settled_cycles: int
    mode: CorrectionMode = CorrectionMode.ABSOLUTE


def load_session(path: str | Path, aspos_includes_correction: bool | None = None) -> RecordedSession:
    """Program setpoints, IPOC start/step and cycle time of a trace directory (or segment).

    `aspos_includes_correction` None: from the trace's cell file when it still loads, else True.
    """
    path = Path(path)
    trace = read_trace(path)
    files = [path] if path.is_file() else segment_files(path)
    sidecar = (read_sidecar(files[0]) if files else None) or {}
    rsi = _recorded_rsi_config(sidecar)
    if aspos_includes_correction is None:
        aspos_includes_correction = rsi.aspos_includes_correction if rsi is not None else True
    ipoc = trace["ipoc"].astype(np.int64) if "ipoc" in trace else np.zeros(0, np.int64)
    steps = np.diff(ipoc)
    positive = steps[steps > 0]
    cycle_ms = sidecar.get("cycle_ms")
    return RecordedSession(
        setpoints_deg=program_setpoints_deg(trace, aspos_includes_correction),
        ipoc_start=int(ipoc[0]) if len(ipoc) else 1000,
        ipoc_step=int(np.min(positive)) if len(positive) else 1,  # the smallest step: gaps are lost packets
        cycle_ms=int(cycle_ms) if cycle_ms in (4, 12) else None,
        settled_cycles=int(np.count_nonzero(trace["flags"].astype(np.int64) & TraceFlags.SETTLED))
        if "flags" in trace
        else 0,
        mode=CorrectionMode(rsi.mode) if rsi is not None else CorrectionMode.ABSOLUTE,
    )


def _recorded_rsi_config(sidecar: dict):
    """The [rsi] section of the cell file the sidecar names, when it still loads; else None."""
    config_file = (sidecar.get("meta") or {}).get("config_file")
    if config_file and Path(config_file).is_file():
        from drivers.options import ConfigError
        from gateway.config import load_config

        try:
            return load_config(config_file).rsi
        except (ConfigError, OSError, ValueError):
            pass
    return None


def replay_session(
    session: RecordedSession,
    ethernet_config: str | Path,
    gateway: tuple[str, int],
    *,
    lockstep: bool = False,
    cycle_ms: int | None = None,
    plant: AxisPlant | None = None,
    timeout_count: int = 100,
    reply_timeout_s: float = 0.5,
    lockstep_min_period_s: float = 0.002,
    mode: CorrectionMode | None = None,
) -> tuple[ReplayResult, RecordedProgram]:
    """Run the emulated controller with the recorded program against `gateway` (host, port).

    Blocks until every recorded cycle was played or the controller stopped (RSITimeout,
    AXISCORRMON, a Stop from the gateway). `plant` lets a caller share the axes with emulated
    gratings; `lockstep_min_period_s` is the least wall time of a lockstep cycle, so gratings
    sampled on the wall clock stay near the virtual time. Returns the result and the program
    (what was handed out and what was seen).
    """
    cycle = cycle_ms or session.cycle_ms or 4
    if cycle not in (4, 12):
        raise ValueError(f"cycle_ms {cycle}: expected 4 or 12 (the RSI interpolation cycles)")
    config = load_ethernet_config(ethernet_config)
    program = RecordedProgram(session.setpoints_deg)
    settings = RobotRsiSettings(
        gateway_host=gateway[0],
        gateway_port=gateway[1],
        cycle_s=cycle / 1000.0,
        lockstep=lockstep,
        lockstep_min_period_s=lockstep_min_period_s,
        reply_timeout_s=reply_timeout_s,
        ipoc_start=session.ipoc_start,
        ipoc_step=session.ipoc_step,
        timeout_count=timeout_count,
        start_axes_deg=program.start_deg,
        correction_mode=mode or session.mode,
    )
    with EmulatedRobotController(config, settings, plant=plant, program=program) as controller:
        stats = controller.run_cycles(len(session.setpoints_deg), finish=True)
    settled = sum(1 for s in program.settled if s)
    early = stats.stop_reason is not None and stats.cycles < len(session.setpoints_deg)
    return ReplayResult(
        cycles=stats.cycles,
        late=stats.late,
        faulty=stats.faulty,
        stopped_early=early,
        stop_reason=stats.stop_reason.value if stats.stop_reason else "-",
        settled_cycles=settled,
        recorded_settled_cycles=session.settled_cycles,
        stats=stats,
    ), program


def _host_port(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 1 <= int(port) <= 65535:
        raise argparse.ArgumentTypeError(f"--gateway {text!r}: expected HOST:PORT, e.g. 127.0.0.1:59152")
    return host, int(port)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """`hilgw trace replay DIR --ethernet-config FILE --gateway HOST:PORT [--lockstep] [--cycle-ms N]`."""
    parser.description = (
        "Replay a recorded session into a gateway: the emulated KUKA controller plays the "
        "recorded program setpoints (ASPos minus the recorded correction), one per cycle, "
        "and the gateway adds its own corrections. Ends with the controller's summary."
    )
    parser.add_argument("directory", help="trace directory (or one trace-*.csv segment)")
    parser.add_argument(
        "--ethernet-config", required=True, metavar="FILE", help="the RSI_EthernetConfig.xml the robot would load"
    )
    parser.add_argument(
        "--gateway", required=True, type=_host_port, metavar="HOST:PORT", help="the gateway's RSI address"
    )
    parser.add_argument(
        "--lockstep", action="store_true", help="send the next <Rob> as soon as the reply came (faster than real time)"
    )
    parser.add_argument(
        "--cycle-ms", type=int, choices=(4, 12), default=None, help="RSI cycle (default: the trace's, else 4)"
    )
    parser.add_argument(
        "--mode",
        choices=[m.value for m in CorrectionMode],
        default=None,
        help="RSI_ON correction mode (default: the trace's cell file, else absolute)",
    )
    parser.add_argument(
        "--aspos-excludes-correction",
        action="store_true",
        help="the recording's ASPos did not include the correction (default: from the trace's cell file)",
    )


def run(args: argparse.Namespace) -> int:
    """Exit 0 when every cycle was answered in time, 1 otherwise, 2 for bad input."""
    try:
        session = load_session(args.directory, False if args.aspos_excludes_correction else None)
        print(
            f"replaying {len(session.setpoints_deg)} cycles from {args.directory} to "
            f"{args.gateway[0]}:{args.gateway[1]} ({args.cycle_ms or session.cycle_ms or 4} ms, "
            f"{'lockstep' if args.lockstep else 'wall clock'}, {args.mode or session.mode.value})",
            flush=True,
        )
        result, _program = replay_session(
            session,
            args.ethernet_config,
            args.gateway,
            lockstep=args.lockstep,
            cycle_ms=args.cycle_ms,
            mode=CorrectionMode(args.mode) if args.mode else None,
        )
    except (TraceReadError, EthernetConfigError, ValueError, OSError) as exc:
        print(f"trace replay: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("trace replay: interrupted", file=sys.stderr)
        return 130
    print(result.summary())
    print(result.stats.summary())
    return 0 if not result.stopped_early and result.late == 0 and result.faulty == 0 else 1
