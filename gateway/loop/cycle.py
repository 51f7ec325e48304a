"""The RSI cycle loop: one datagram in, one reply out, as fast as possible, every cycle.

Robot-paced: the loop blocks on the socket (with a one-cycle timeout to notice silence),
drains to the newest datagram, and answers it from data that is already there: the latest
grating samples sit in shared memory, the compensator step is a few microseconds. Everything
that is not needed for the reply (trace record, status, transition messages, commands)
happens after the reply has left.

`CycleLoop.handle()` is the whole per-cycle logic without sockets, so tests drive it with
bytes; `CycleLoop.serve()` adds the socket.
"""

from __future__ import annotations

import math
import socket
import time
from dataclasses import dataclass, field
from typing import Callable, Protocol, Sequence

from drivers.sample import UNUSABLE, SampleFlags
from rsi.elements import CorrectionMode
from rsi.errors import RsiRejected
from rsi.rob_parser import RobParser
from rsi.robot_frame import EmptyRobFrame
from rsi.sen_reply import SenBuilder, SenLayout
from gateway.loop.safety import Clamp, SafetyStage
from gateway.loop.session_judge import SessionJudge, Verdict
from gateway.loop.states import GatewayState, HoldReason, StateMachine
from gateway.ipc.status_block import COUNTER_NAMES, N_BUCKETS, Command, StatusBlock, bucket_index
from gateway.trace.schema import TraceFlags

SLOW_SERVICE_NS = 2_000_000  # the best public driver warns above 2 ms receive-to-send
_RECV_BUFFER = 65536


class SampleSource(Protocol):
    """Where the loop finds samples: tuples (raw_counts, position_mm, flags, joint, time_ns, seq)."""

    def read_fields(self, joint: int) -> tuple | None: ...
    def read_good_fields(self, joint: int) -> tuple | None: ...


#: Flags of a newest sample that say only that one poll failed on the link, not that the
#: position is wrong: the newest good sample may stand in for it while it is fresh.
_LINK_ONLY = int(SampleFlags.TIMEOUT | SampleFlags.CRC_ERROR)
_UNUSABLE = int(UNUSABLE)
_NO_SAMPLE_FLAGS = 0xFFFF  # traced when a joint has no sample at all
_RAW, _FLAGS, _TIME = 0, 2, 4  # fields of a sample record
# HoldReason as plain ints: enum arithmetic costs microseconds per operation in the cycle.
_H_NONE = int(HoldReason.NONE)
_H_NOT_ARMED = int(HoldReason.NOT_ARMED)
_H_SAMPLE_UNUSABLE = int(HoldReason.SAMPLE_UNUSABLE)
_H_ROBOT_DATA = int(HoldReason.ROBOT_DATA)
_H_COMPENSATOR = int(HoldReason.COMPENSATOR)
_H_FAULT = int(HoldReason.FAULT)
_H_NEW_SESSION = int(HoldReason.NEW_SESSION)
_H_MOVING = int(HoldReason.MOVING)
_F_SETTLED, _F_ARRIVED = int(TraceFlags.SETTLED), int(TraceFlags.ARRIVED)  # trace flags as plain ints


class Compensator(Protocol):
    """What the loop needs of control.compensation.Compensator."""

    def start(self, q_commanded_deg: Sequence[float], held_correction_deg: Sequence[float] | None = None) -> object: ...
    def reset(self) -> None: ...
    # optional: begin(q_deg), the program pose at the start of an RSI session
    def step(self, grating_joint_deg: Sequence[float]) -> list[float]: ...
    @property
    def settled(self) -> bool: ...


class FaultStore(Protocol):
    """Where a latched FAULT outlives the process (gateway/ops/fault_state.py)."""

    def load(self) -> str | None: ...
    def save(self, reason: str) -> None: ...
    def clear(self) -> None: ...


class TraceSink(Protocol):
    def push(self, *values: object) -> bool: ...


@dataclass(frozen=True)
class LoopSettings:
    robot_ip: str
    listen: str
    port: int
    mode: CorrectionMode
    cycle_ms: int
    sen_layout: SenLayout
    grating_joints: tuple[int, ...]  # 1-based joints whose gratings the loop reads
    stale_after_ns: int = 20_000_000
    lost_after_cycles: int = 25
    standstill_cycles: int = 10
    standstill_tolerance_deg: float = 1e-6
    fault_after_degraded_cycles: int = 250
    stop_on_fault: bool = False
    aspos_includes_correction: bool = True
    fault_on_clamp: int = int(Clamp.NONFINITE | Clamp.TOTAL | Clamp.JOINT_LIMIT)
    max_datagram_bytes: int = 4096
    # Plausibility against the robot's own axis feedback (AIPos), None = off. A grating that
    # disagrees with its motor-side axis by more than this is not used (a stale backlog, a
    # wrong zero, a swapped cable: nothing the small correction could fix).
    max_disagreement_deg: float | None = None
    # A grating whose count has not changed at all while its axis moved this far is frozen
    # (a stuck readhead or adapter: no protocol flag can say so). None = off.
    frozen_motion_deg: float | None = None
    # Joints whose grating health gates the state (DEGRADED / FAULT) and the corrections: the
    # ones the compensator drives from its grating. None = every grating joint. In modes that
    # use no grating (none, similarity: gratings only read and traced, e.g. while calibrating
    # them) nothing depends on them, so their problems hold nothing.
    gated_joints: tuple[int, ...] | None = None
    # The <Rob> element echoing the correction the robot applies (AXISCORR output wired to SEND
    # channels, A1..A6 in deg; RobParser(applied_correction_element=...)), None = not sent.
    applied_correction_element: str | None = None
    # The robot's ETHERNET Timeout: late replies in one RSI session before it stops
    # (rsi.timeout_packets); a silence that long ends an RSI session (gateway/loop/session_judge.py).
    session_timeout_cycles: int = 100
    # The robot's SEND list has DEF_Delay (True too when no Ethernet config is given): without
    # it ABSOLUTE mode cannot see an RSI restart whose IPOC runs on, so arming is refused.
    delay_in_rob: bool = True


@dataclass
class LoopCounters:
    values: list[int] = field(default_factory=lambda: [0] * len(COUNTER_NAMES))

    def __getitem__(self, name: str) -> int:
        return self.values[_COUNTER_INDEX[name]]


_COUNTER_INDEX = {name: i for i, name in enumerate(COUNTER_NAMES)}
_C_PACKETS, _C_REPLIES, _C_REJECTED, _C_WRONG_SOURCE = (
    _COUNTER_INDEX[n] for n in ("packets", "replies", "rejected", "wrong_source")
)
_C_DUP, _C_REORDER, _C_GAPS, _C_LOST, _C_SESSIONS = (
    _COUNTER_INDEX[n] for n in ("duplicates", "reordered", "gaps", "lost_cycles", "sessions")
)
_C_DRAINED, _C_HOLDS, _C_CLAMPS, _C_SLOW, _C_TRACE_DROP, _C_INTERNAL = (
    _COUNTER_INDEX[n] for n in ("drained", "holds", "clamps", "slow_service", "trace_dropped", "internal_errors")
)
_C_UNSURE, _C_NOT_TAKEN, _C_AFTER_REPLY = (_COUNTER_INDEX[n] for n in ("unsure", "not_taken", "after_reply_errors"))
#: At most this many queued datagrams are read per cycle: a flood cannot keep the loop draining.
MAX_DRAIN_PER_CYCLE = 64


class CycleLoop:
    """Per-cycle logic of the gateway (see module docstring)."""

    def __init__(
        self,
        settings: LoopSettings,
        samples: SampleSource,
        to_angle_deg: dict[int, Callable[[int], float]],
        compensator: Compensator | None,
        safety: SafetyStage,
        *,
        trace: TraceSink | None = None,
        trace_fields: Sequence[str] = (),
        status: StatusBlock | None = None,
        log: Callable[[str], None] = print,
        clock_ns: Callable[[], int] = time.monotonic_ns,
        initial_total_deg: Sequence[float] | None = None,
        robot_silent_since_ns: int | None = None,
        fault_store: FaultStore | None = None,
    ) -> None:
        """`initial_total_deg`: the correction a previous loop process last published (a
        restart by the supervisor); until the evidence says otherwise, the robot applies it or
        has restarted at 0. `robot_silent_since_ns` (monotonic): since when the robot has had no
        answer (the previous loop's death); a Timeout after it, the robot has stopped.
        `fault_store`: where a latched FAULT is persisted across restarts."""
        self.settings = settings
        self.samples = samples
        self.to_angle_deg = to_angle_deg
        self.compensator = compensator
        self.safety = safety
        self.trace = trace
        self.status = status
        self.log = log
        self.clock_ns = clock_ns
        self.parser = RobParser(
            max_bytes=settings.max_datagram_bytes, applied_correction_element=settings.applied_correction_element
        )
        self.sen = SenBuilder(settings.sen_layout)
        self.corrected_joints = self.sen.corrected_joints
        self._corrected = [joint in self.corrected_joints for joint in range(1, 7)]
        self.judge = SessionJudge(settings.session_timeout_cycles, settings.cycle_ms * 1_000_000)
        self._absolute = settings.mode is CorrectionMode.ABSOLUTE
        self._echo = settings.applied_correction_element is not None
        self._messages: list[str] = []
        self.machine = StateMachine(
            settings.fault_after_degraded_cycles,
            on_transition=lambda a, b, why: self._messages.append(f"state {a.name} -> {b.name}: {why}"),
        )
        self.counters = LoopCounters()
        self.histogram = [0] * N_BUCKETS
        self.heartbeat = 0
        # Correction state, per axis (deg), as totals from the pose at RSI start whatever the
        # mode. What the robot applies now lies in [_applied_low, _applied_high]: one value
        # while the evidence is certain. _pending_* is what that range becomes when the robot
        # takes the reply we sent last. total_deg is the total that reply commanded.
        self.total_deg = [0.0] * 6
        self._applied_low = [0.0] * 6
        self._applied_high = [0.0] * 6
        self._pending_low = [0.0] * 6
        self._pending_high = [0.0] * 6
        self._applied_mid = [0.0] * 6
        self._desired = [0.0] * 6
        self._allowed = [0.0] * 6
        self._sent = [0.0] * 6
        self._initial_total = [float(v) for v in initial_total_deg] if initial_total_deg is not None else None
        if self._initial_total is not None:
            if len(self._initial_total) != 6 or not all(map(math.isfinite, self._initial_total)):
                raise ValueError(f"initial_total_deg needs 6 finite values, got {initial_total_deg!r}")
            self.judge.resume(robot_silent_since_ns if robot_silent_since_ns is not None else clock_ns())
            self.total_deg[:] = self._initial_total  # published as held until the robot speaks
        self._increments = [0.0] * 6
        self._angles = [math.nan] * 6
        self._program_deg = [math.nan] * 6
        self._previous_program_deg = [math.nan] * 6
        self._still_cycles = 0
        self._last_step_deg = 0.0
        self.arrived = False
        self._begin_pending = True
        self._compensator_begin = getattr(compensator, "begin", None)
        self.settled = False
        self.robot_port: int | None = None
        self._last_valid_ns = 0
        self.robot_delay = 0
        self.last_ipoc = 0
        self.hold_reason = HoldReason.NOT_ARMED
        self.clamp_flags = 0
        self.last_frame = None
        self._samples: list[tuple | None] = [None] * 6
        gated = settings.grating_joints if settings.gated_joints is None else settings.gated_joints
        self._gated = [joint in gated for joint in range(1, 7)]
        self._errors = [math.nan] * 6
        self._count_reference: list[tuple[int, float] | None] = [None] * 6  # (counts, AIPos) when counts last changed
        self._implausible = [False] * 6
        self._trace_record: list[object] = [0] * len(trace_fields)
        self._trace_slots = _TraceSlots(trace_fields, settings.grating_joints)
        self._trace_seq = 0
        self._ambiguous_reported = False
        self._superseded_range: tuple[list[float], ...] | None = None
        self.fault_store = fault_store
        self._persisted_fault = ""
        if fault_store is not None:
            reason = fault_store.load()
            if reason:
                self._persisted_fault = reason
                self.machine.fault(f"latched before this start: {reason}")

    # --- commands ----------------------------------------------------------------------
    def arm(self) -> None:
        if self._absolute and not self.settings.delay_in_rob:
            self._messages.append(
                "arming refused: ABSOLUTE mode needs DEF_Delay in the robot's SEND list, "
                "without it the gateway cannot tell whether the robot took a reply"
            )
            return
        self.machine.arm()

    def disarm(self) -> None:
        self.machine.disarm()

    def reset_fault(self) -> None:
        self.machine.reset()

    @property
    def state(self) -> GatewayState:
        return self.machine.state

    # --- the cycle ---------------------------------------------------------------------
    def handle(self, datagram: bytes | memoryview, address: tuple[str, int], recv_ns: int) -> bytes | None:
        """Everything between receiving a datagram and sending its reply (None: no reply)."""
        c = self.counters.values
        settings = self.settings
        if address[0] != settings.robot_ip:
            c[_C_WRONG_SOURCE] += 1
            return None
        if self.robot_port is not None and address[1] != self.robot_port:
            # Another port of the robot's address: a restarted controller, or someone else.
            # Only take it over once the old session has gone quiet.
            silent_ns = recv_ns - self._last_valid_ns
            if silent_ns < settings.lost_after_cycles * settings.cycle_ms * 1_000_000:
                c[_C_WRONG_SOURCE] += 1
                return None
            self.robot_port = None
        c[_C_PACKETS] += 1
        try:
            frame = self.parser.parse(datagram)
        except RsiRejected:
            c[_C_REJECTED] += 1
            return None
        if type(frame) is EmptyRobFrame:
            return None
        verdict, missing, taken = self.judge.observe(frame.ipoc, frame.delay_count, recv_ns)
        if verdict is Verdict.DUPLICATE:
            c[_C_DUP] += 1
            return None
        if verdict is Verdict.STALE:
            c[_C_REORDER] += 1
            return None
        if verdict is Verdict.UNSURE:
            c[_C_UNSURE] += 1
            return None
        hold = _H_NONE
        if verdict is Verdict.NEW_SESSION or verdict is Verdict.RESUMED:
            c[_C_SESSIONS] += 1
            self._superseded_range = (
                list(self._applied_low),
                list(self._applied_high),
                list(self._pending_low),
                list(self._pending_high),
            )
            self._new_session(resumed=verdict is Verdict.RESUMED)
            hold |= _H_NEW_SESSION
        elif verdict is Verdict.REVERTED:
            # The "new session" was old datagrams coming back; the robot still runs the one
            # before it and applies what it applied there.
            c[_C_SESSIONS] -= 1
            self._revert_session(taken)
            hold |= _H_NEW_SESSION
        else:
            if verdict is Verdict.GAP:
                c[_C_GAPS] += 1
                c[_C_LOST] += missing
            if taken is None and not self._absolute:
                taken = True  # RELATIVE without Delay: a lost increment is a bounded drift
            c[_C_NOT_TAKEN] = self.judge.counters.reply_not_taken
            self._take_evidence(taken)
        if frame.delay_count is None and self._absolute and self.machine.armed:
            self.machine.disarm()
            self._messages.append("disarmed: the robot sends no Delay; ABSOLUTE mode needs DEF_Delay in its SEND list")
        applied_echo = frame.applied_correction_deg if self._echo else None
        if applied_echo is not None:
            self._take_echo(applied_echo)
        if self.robot_port is None:
            self.robot_port = address[1]
        self._last_valid_ns = recv_ns
        self.machine.set_lost(False)
        self.last_frame = frame
        self.last_ipoc = frame.ipoc
        if frame.delay_count is not None:
            self.robot_delay = frame.delay_count
        low, high, mid = self._applied_low, self._applied_high, self._applied_mid
        for axis in range(6):
            mid[axis] = 0.5 * (low[axis] + high[axis])
        hold |= self._update_program_pose(frame.aspos_deg)
        healthy = self._read_gratings(recv_ns)
        self._track_counts(frame.aipos_deg)
        if healthy and not hold & HoldReason.MOVING:
            healthy = self._plausible(frame.aipos_deg)
        if not healthy:
            hold |= _H_SAMPLE_UNUSABLE
        usable = healthy and not (hold & _H_ROBOT_DATA)
        state = self.machine.cycle(
            usable,
            "data usable again" if usable else ("grating sample unusable" if not healthy else "robot data unusable"),
        )
        if state is not GatewayState.ARMED:
            hold |= (
                _H_FAULT
                if state is GatewayState.FAULT
                else (_H_NOT_ARMED if state is GatewayState.PASSIVE else _H_NONE)
            )
        if not self.arrived:
            hold |= _H_MOVING
        desired = self._desired
        total = self.total_deg
        increments = self._increments
        corrected = self._corrected
        for axis in range(6):
            desired[axis] = mid[axis]
            increments[axis] = 0.0
        settled = False
        if state is GatewayState.ARMED and not hold and self.compensator is not None:
            try:
                step = self.compensator.step(self._angles)
                for axis in range(6):
                    if corrected[axis]:
                        increments[axis] = step[axis]
                        desired[axis] = mid[axis] + step[axis]
                settled = self.compensator.settled
            except Exception as exc:  # a compensator bug must become a hold, never a crash
                c[_C_INTERNAL] += 1
                self.machine.fault(f"compensator failed: {exc!r}")
                hold |= _H_COMPENSATOR
        elif hold & ~_H_NOT_ARMED & 0xFFFF and state is not GatewayState.PASSIVE:
            c[_C_HOLDS] += 1
        if self._absolute and not self.safety.window_exists(low, high):
            # No reply is within the step limit of everything the robot may apply now: guessing
            # is not allowed. Unanswered, the robot holds and counts Delay, which tells us more.
            c[_C_UNSURE] += 1
            if not self._ambiguous_reported:
                self._ambiguous_reported = True
                self._messages.append(
                    "not answering: the robot applies between "
                    + ", ".join(f"A{a + 1} {low[a]:+.4f}..{high[a]:+.4f}" for a in range(6) if high[a] > low[a])
                    + " deg, wider than twice limits.step_deg; waiting for its Delay, its Timeout or a new session"
                )
            self.hold_reason = hold | _H_ROBOT_DATA
            self.settled = False
            return None
        allowed = self._allowed
        if self._absolute:
            clamps = self.safety.apply(desired, low, high, self._setpoint_for_limits(frame.aspos_deg), allowed)
        else:  # the increment alone is bounded; the robot adds it to whatever it holds
            clamps = self.safety.apply(desired, mid, mid, self._setpoint_for_limits(frame.aspos_deg), allowed)
        self.clamp_flags = clamps
        if clamps:
            c[_C_CLAMPS] += 1
            if any(flag & settings.fault_on_clamp for flag in self.safety.flags):
                self.machine.fault(f"correction limit reached (clamp flags {clamps:#x})")
                allowed[:] = mid  # a breach holds: the clamped value is not sent either
                settled = False
        sent = self._sent
        pending_low, pending_high = self._pending_low, self._pending_high
        largest_step = 0.0
        for axis in range(6):
            value = allowed[axis] if corrected[axis] else 0.0
            change = value - mid[axis]
            if self._absolute:
                sent[axis] = value
                pending_low[axis] = pending_high[axis] = value
            else:
                sent[axis] = change
                pending_low[axis] = low[axis] + change
                pending_high[axis] = high[axis] + change
            if abs(change) > largest_step:
                largest_step = abs(change)
            total[axis] = value
        self._last_step_deg = largest_step
        self._ambiguous_reported = False
        self.settled = settled
        self.hold_reason = hold
        stop = settings.stop_on_fault and self.machine.state is GatewayState.FAULT
        try:
            reply = self.sen.build_axes(sent, frame.ipoc_text, stop=stop, settled=settled)
        except ValueError as exc:  # cannot happen with finite numbers; never send garbage
            c[_C_INTERNAL] += 1
            self.machine.fault(f"reply could not be built: {exc}")
            return None
        self.judge.answered()
        return reply

    def _revert_session(self, taken: bool | None) -> None:
        saved = self._superseded_range
        if saved is not None:
            self._applied_low[:], self._applied_high[:] = saved[0], saved[1]
            self._pending_low[:], self._pending_high[:] = saved[2], saved[3]
        self._superseded_range = None
        self._take_evidence(taken)
        self.robot_port = None
        self._still_cycles = 0
        self._leave_pose()
        self._messages.append(
            "the RSI session the gateway had taken for a new one was old datagrams: back to the running session"
        )

    def _take_evidence(self, taken: bool | None) -> None:
        """What the robot applies now, from whether it took our last reply."""
        low, high = self._applied_low, self._applied_high
        pending_low, pending_high = self._pending_low, self._pending_high
        if taken is True:
            low[:] = pending_low
            high[:] = pending_high
        elif taken is None:  # either: the range covers both
            for axis in range(6):
                if pending_low[axis] < low[axis]:
                    low[axis] = pending_low[axis]
                if pending_high[axis] > high[axis]:
                    high[axis] = pending_high[axis]
        pending_low[:] = low  # until we answer again, nothing of ours can be taken
        pending_high[:] = high

    def _take_echo(self, echo: Sequence[float]) -> None:
        """The robot says what it applies (its AXISCORR output in a SEND channel): use it."""
        low, high = self._applied_low, self._applied_high
        for axis in range(min(6, len(echo))):
            value = echo[axis]
            if self._corrected[axis] and math.isfinite(value):
                low[axis] = high[axis] = value
                self._pending_low[axis] = self._pending_high[axis] = value

    def _new_session(self, resumed: bool = False) -> None:
        """RSI_ON made fresh correction objects: the robot applies 0 and ramps from there.

        `resumed`: the first datagram after a loop restart, whose session is unknown. The robot
        applies either what the previous loop last published (the same session, held) or 0
        (a new one): the range covers both, so the first replies are safe for either.
        """
        initial = self._initial_total if resumed else None
        for axis in range(6):
            value = initial[axis] if initial is not None and self._corrected[axis] else 0.0
            self._applied_low[axis] = min(0.0, value)
            self._applied_high[axis] = max(0.0, value)
            self.total_deg[axis] = value
        self._pending_low[:] = self._applied_low
        self._pending_high[:] = self._applied_high
        self.robot_port = None
        self._still_cycles = 0
        self.arrived = False
        self._begin_pending = True
        if self.compensator is not None:
            self.compensator.reset()

    def _update_program_pose(self, aspos: Sequence[float] | None) -> int:
        """Track the program's own setpoint and detect arrival (standstill for N cycles)."""
        program = self._program_deg
        previous = self._previous_program_deg
        if aspos is None or len(aspos) < 6:
            self._still_cycles = 0
            self._leave_pose()
            return _H_ROBOT_DATA
        includes = self.settings.aspos_includes_correction
        moved = False
        # Our own corrections move ASPos too; a late reply makes the robot apply one step
        # more or less than we think, so allow twice the last step on top of the tolerance.
        tolerance = self.settings.standstill_tolerance_deg + 2.0 * self._last_step_deg
        for axis in range(6):
            value = aspos[axis] - self._applied_mid[axis] if includes else aspos[axis]
            if not (abs(value - previous[axis]) <= tolerance):  # also true for NaN
                moved = True
            previous[axis] = program[axis] = value
        if self._begin_pending:  # once per session: where the robot stood when it began
            self._begin_pending = False
            if self._compensator_begin is not None:
                self._compensator_begin(program)
        if moved:
            self._still_cycles = 0
            self._leave_pose()
            return _H_MOVING
        self._still_cycles += 1
        if not self.arrived and self._still_cycles >= self.settings.standstill_cycles:
            self.arrived = True
            if self.compensator is not None:
                try:
                    self.compensator.start(program, self._applied_mid)
                except Exception as exc:  # e.g. a singular pose: no plan, hold, say why
                    self.arrived = False
                    self.counters.values[_C_INTERNAL] += 1
                    self._messages.append(f"no compensation plan at {program}: {exc}")
                    return _H_COMPENSATOR
        return _H_NONE

    def _leave_pose(self) -> None:
        if self.arrived:
            self.arrived = False
            if self.compensator is not None:
                self.compensator.reset()

    def _setpoint_for_limits(self, aspos: Sequence[float] | None) -> Sequence[float] | None:
        return self._program_deg if aspos is not None and len(aspos) >= 6 else None

    def _read_gratings(self, now_ns: int) -> bool:
        """A usable, fresh sample per grating joint; True when every joint has one.

        The newest sample is used when it is ok. When only its link failed (a timed-out poll,
        a CRC error), the newest good sample stands in while it is younger than the stale
        limit: it is a real measurement of that age. A readhead error (nE, alarm) or no data
        never has a stand-in.
        """
        healthy = True
        stale_ns = self.settings.stale_after_ns
        angles = self._angles
        board = self.samples
        for joint in self.settings.grating_joints:
            sample = board.read_fields(joint)
            if sample is None:
                # Slot busy (its writer preempted mid-update) or never written: last cycle's
                # sample is still a real measurement; its age keeps growing to the stale limit.
                sample = self._samples[joint - 1]
            if sample is not None and sample[_FLAGS] & _UNUSABLE and not sample[_FLAGS] & ~_LINK_ONLY:
                good = board.read_good_fields(joint)
                if good is not None:
                    sample = good
            self._samples[joint - 1] = sample
            if sample is None or sample[_FLAGS] & _UNUSABLE or now_ns - sample[_TIME] > stale_ns:
                angles[joint - 1] = math.nan
                if self._gated[joint - 1]:
                    healthy = False
            else:
                angles[joint - 1] = self.to_angle_deg[joint](sample[_RAW])
        return healthy

    def _track_counts(self, aipos: Sequence[float] | None) -> None:
        """Every cycle, moving or not: remember AIPos whenever a grating's count changes.

        The frozen check compares against it at standstill. Tracked only there, a count that
        froze during a move looked like a count that had changed when the robot arrived, and
        the loop corrected from a mid-move position (found by the fault campaign).
        """
        if self.settings.frozen_motion_deg is None or aipos is None or len(aipos) < 6:
            return
        references = self._count_reference
        for joint in self.settings.grating_joints:
            index = joint - 1
            sample = self._samples[index]
            if sample is None:
                continue
            reference = references[index]
            if reference is None or sample[_RAW] != reference[0]:
                references[index] = (sample[_RAW], aipos[index])

    def _plausible(self, aipos: Sequence[float] | None) -> bool:
        """Fresh, unflagged gratings that contradict the robot's own axis feedback are not used.

        Runs only at standstill (while moving, the loop holds anyway and AIPos runs ahead of a
        sample by up to its age). Two checks, each off when its setting is None: the grating
        angle differs from AIPos by more than `max_disagreement_deg`; or its count has not
        changed at all while AIPos moved more than `frozen_motion_deg` (at nanometre
        resolution a real readhead's count always changes when the joint moves).
        """
        limit = self.settings.max_disagreement_deg
        frozen_limit = self.settings.frozen_motion_deg
        if aipos is None or len(aipos) < 6 or (limit is None and frozen_limit is None):
            return True
        plausible = True
        for joint in self.settings.grating_joints:
            index = joint - 1
            sample = self._samples[index]
            angle = self._angles[index]
            axis = aipos[index]
            problem = None
            if limit is not None and not abs(angle - axis) <= limit:
                problem = f"reads {angle:.4f} deg, the robot's A{joint} is at {axis:.4f} deg"
            if frozen_limit is not None and sample is not None:
                reference = self._count_reference[index]  # kept up to date by _track_counts
                if reference is not None and sample[_RAW] == reference[0] and abs(axis - reference[1]) > frozen_limit:
                    problem = (
                        f"count {sample[_RAW]} unchanged while A{joint} moved {axis - reference[1]:+.4f} deg: frozen"
                    )
            if problem is not None:
                self._angles[index] = math.nan
                if self._gated[index]:
                    plausible = False
                if not self._implausible[index]:
                    self._messages.append(f"grating J{joint} implausible, not used: {problem}")
            elif self._implausible[index]:
                self._messages.append(f"grating J{joint} plausible again")
            self._implausible[index] = problem is not None
        return plausible

    # --- after the reply ---------------------------------------------------------------
    def after_reply(self, recv_ns: int, send_ns: int) -> None:
        """Trace, status, messages, commands: off the reply path, before the next receive.

        Nothing here may end the loop: an exception is counted, logged and survived."""
        try:
            self._after_reply(recv_ns, send_ns)
        except Exception as exc:  # noqa: BLE001 - the loop must keep answering
            self._survive(exc)

    def after_silence(self) -> None:
        """A cycle without a datagram: the loop is alive (the watchdog sees the heartbeat)."""
        try:
            self.heartbeat += 1
            self.publish_status()
            self._sync_fault_store()
            self._flush_messages()
            self._poll_command()
        except Exception as exc:  # noqa: BLE001 - the loop must keep answering
            self._survive(exc)

    def _survive(self, exc: BaseException) -> None:
        self.counters.values[_C_AFTER_REPLY] += 1
        try:
            self.log(f"error after a reply, carrying on: {exc!r}")
        except Exception:  # noqa: BLE001 - even a failing log must not end the loop
            pass

    def _sync_fault_store(self) -> None:
        """Persist a newly latched FAULT, forget one the operator reset (rare: off the reply path)."""
        store = self.fault_store
        reason = self.machine.fault_reason
        if store is None or reason == self._persisted_fault:
            return
        self._persisted_fault = reason
        try:
            if reason:
                store.save(reason)
            else:
                store.clear()
        except OSError as exc:  # the fault stays latched in memory; say the file could not follow
            self._messages.append(f"fault state file not updated: {exc}")

    def _after_reply(self, recv_ns: int, send_ns: int) -> None:
        c = self.counters.values
        service_ns = send_ns - recv_ns
        self.heartbeat += 1
        self._update_errors()
        self.histogram[bucket_index(service_ns)] += 1
        if service_ns > SLOW_SERVICE_NS:
            c[_C_SLOW] += 1
        if self.trace is not None and self._trace_record:
            if not self.trace.push(*self._fill_trace(recv_ns, send_ns, service_ns)):
                c[_C_TRACE_DROP] += 1
        self.publish_status()
        self._sync_fault_store()
        self._flush_messages()
        self._poll_command()

    def _update_errors(self) -> None:
        """Per-joint loop error of this cycle (NaN when no pose is being compensated)."""
        errors = self._errors
        state = getattr(getattr(self.compensator, "loop", None), "state", None)
        last = getattr(state, "last_error_deg", None) if self.arrived else None
        for j in range(6):
            errors[j] = last[j] if last and j < len(last) and state.active[j] else math.nan

    def publish_status(self) -> None:
        if self.status is None:
            return
        now = self.clock_ns()
        joints = []
        for j in range(6):
            sample = self._samples[j]
            if sample is None:
                joints.append((self._errors[j], self.total_deg[j], -1, _NO_SAMPLE_FLAGS))
            else:
                joints.append((self._errors[j], self.total_deg[j], now - sample[_TIME], sample[_FLAGS]))
        self.status.write(
            self.heartbeat,
            self.last_ipoc,
            int(self.machine.state),
            self.machine.armed,
            self.settled,
            int(self.hold_reason),
            self.robot_delay,
            self.counters.values,
            joints,
            self.histogram,
        )

    def _fill_trace(self, recv_ns: int, send_ns: int, service_ns: int) -> list[object]:
        record = self._trace_record
        slots = self._trace_slots
        frame = self.last_frame
        self._trace_seq += 1
        for position, value in (
            (slots.seq, self._trace_seq),
            (slots.ipoc, self.last_ipoc),
            (slots.recv_ns, recv_ns),
            (slots.send_ns, send_ns),
            (slots.service_ns, service_ns),
            (slots.state, int(self.machine.state)),
            (slots.hold_reason, int(self.hold_reason)),
            (slots.flags, (_F_SETTLED if self.settled else 0) | (_F_ARRIVED if self.arrived else 0)),
            (slots.robot_delay, self.robot_delay),
        ):
            if position >= 0:
                record[position] = value
        aipos = frame.aipos_deg if frame is not None else None
        aspos = frame.aspos_deg if frame is not None else None
        for axis in range(6):
            if slots.aipos[axis] >= 0:
                record[slots.aipos[axis]] = _finite_or_nan(aipos, axis)
            if slots.aspos[axis] >= 0:
                record[slots.aspos[axis]] = _finite_or_nan(aspos, axis)
            if slots.corr[axis] >= 0:
                record[slots.corr[axis]] = self.total_deg[axis]
        plan = getattr(self.compensator, "plan", None) if self.arrived else None
        for joint, (raw, angle, age, flags, target, error, increment, clamp) in slots.joints:
            j = joint - 1
            sample = self._samples[j]
            record[raw] = sample[_RAW] if sample is not None else 0
            record[angle] = self._angles[j]
            record[age] = recv_ns - sample[_TIME] if sample is not None else -1
            record[flags] = sample[_FLAGS] if sample is not None else _NO_SAMPLE_FLAGS
            record[target] = float(plan.target_deg[j]) if plan is not None else math.nan
            record[error] = self._errors[j]
            record[increment] = self._increments[j]
            record[clamp] = (self.clamp_flags >> (4 * j)) & 0xF
        c = self.counters.values
        for position, value in (
            (slots.packets, c[_C_PACKETS]),
            (slots.duplicates, c[_C_DUP]),
            (slots.gaps, c[_C_GAPS]),
            (slots.rejected, c[_C_REJECTED]),
            (slots.late, c[_C_SLOW]),
        ):
            if position >= 0:
                record[position] = value
        return record

    # --- sockets -----------------------------------------------------------------------
    def bind(self) -> socket.socket:
        # No SO_REUSEADDR: with it another local process could bind the same port and receive
        # the robot's datagrams (on UDP, any user's process).
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind((self.settings.listen, self.settings.port))
        return sock

    def serve(self, sock: socket.socket, should_stop: Callable[[], bool]) -> None:
        """Answer datagrams on `sock` until `should_stop()`; counts silence as LOST."""
        settings = self.settings
        cycle_s = settings.cycle_ms / 1000.0
        # Two buffers: while draining a backlog, the newest datagram from the robot is kept in
        # one while the next is read into the other.
        buffers = (bytearray(_RECV_BUFFER), bytearray(_RECV_BUFFER))
        views = (memoryview(buffers[0]), memoryview(buffers[1]))
        current = 0
        silent_cycles = 0
        c = self.counters.values
        sock.settimeout(cycle_s)
        recv_into = sock.recvfrom_into
        clock = self.clock_ns
        while not should_stop():
            try:
                size, address = recv_into(buffers[current])
            except socket.timeout:
                silent_cycles += 1
                if silent_cycles >= settings.lost_after_cycles:
                    self.machine.set_lost(True, f"no packet for {silent_cycles} cycles")
                self.after_silence()
                continue
            except OSError:
                continue
            recv_ns = clock()
            silent_cycles = 0
            # Answer only the newest: a backlog answered in order keeps every reply late. But a
            # datagram from another sender never displaces the robot's: a flood from elsewhere
            # would otherwise leave the robot unanswered until its RSI Timeout.
            sock.setblocking(False)
            try:
                for _ in range(MAX_DRAIN_PER_CYCLE):
                    try:
                        newer_size, newer_address = recv_into(buffers[1 - current])
                    except (BlockingIOError, InterruptedError):
                        break
                    if not self._from_robot(newer_address) and self._from_robot(address):
                        c[_C_WRONG_SOURCE] += 1
                        continue
                    current = 1 - current
                    size, address = newer_size, newer_address
                    c[_C_DRAINED] += 1
                    recv_ns = clock()
            finally:
                sock.settimeout(cycle_s)
            try:
                reply = self.handle(views[current][:size], address, recv_ns)
            except Exception as exc:  # noqa: BLE001 - a bug must become a hold, never a dead loop
                c[_C_INTERNAL] += 1
                self.machine.fault(f"cycle failed: {exc!r}")
                self._survive(exc)
                continue
            if reply is None:
                continue
            try:
                sock.sendto(reply, address)
            except OSError:
                c[_C_INTERNAL] += 1
                continue
            send_ns = clock()
            c[_C_REPLIES] += 1
            self.after_reply(recv_ns, send_ns)

    def _from_robot(self, address: tuple[str, int]) -> bool:
        """The robot's address, and the session's port once there is a session."""
        return address[0] == self.settings.robot_ip and (self.robot_port is None or address[1] == self.robot_port)

    def _flush_messages(self) -> None:
        if self._messages:
            for message in self._messages:
                self.log(message)
            self._messages.clear()

    def _poll_command(self) -> None:
        if self.status is not None:
            command = self.status.take_command()
            if command is Command.ARM:
                self.arm()
            elif command is Command.DISARM:
                self.disarm()
            elif command is Command.RESET:
                self.reset_fault()


class _TraceSlots:
    """Positions of the trace schema's fields in the record list, looked up once (-1: absent)."""

    def __init__(self, names: Sequence[str], grating_joints: Sequence[int]) -> None:
        index = {name: i for i, name in enumerate(names)}
        get = lambda name: index.get(name, -1)  # noqa: E731
        for name in (
            "seq",
            "ipoc",
            "recv_ns",
            "send_ns",
            "service_ns",
            "state",
            "hold_reason",
            "flags",
            "robot_delay",
            "packets",
            "duplicates",
            "gaps",
            "rejected",
            "late",
        ):
            setattr(self, name, get(name))
        self.aipos = [get(f"aipos.a{a}_deg") for a in range(1, 7)]
        self.aspos = [get(f"aspos.a{a}_deg") for a in range(1, 7)]
        self.corr = [get(f"corr.a{a}_deg") for a in range(1, 7)]
        fields = (
            "raw_counts",
            "angle_deg",
            "sample_age_ns",
            "sample_flags",
            "target_deg",
            "error_deg",
            "increment_deg",
            "clamp_flags",
        )
        self.joints = [
            (j, tuple(get(f"j{j}.{f}") for f in fields))
            for j in grating_joints
            if all(get(f"j{j}.{f}") >= 0 for f in fields)
        ]


def _finite_or_nan(values: Sequence[float] | None, axis: int) -> float:
    return values[axis] if values is not None and axis < len(values) else math.nan
