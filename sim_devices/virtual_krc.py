"""A KRC's RSI rules in virtual time: datagrams handed to a gateway function, no sockets, no sleeps.

The same rules as the emulated controller (sim_devices/robot_rsi.py), reduced to what the
session-boundary property needs, so hypothesis can run hundreds of scenarios in seconds:
- each RSI_ON makes fresh correction objects at 0 (ABSOLUTE, HOLDON=1); Delay restarts at 0;
- a cycle without a valid reply in time holds the last value taken and counts one Delay;
- Delay reaching Timeout stops RSI (RSITimeout); the program restarts RSI after a pause;
- RSI_OFF leaves the axes where the correction put them;
- the IPOC runs on as a clock, restarts low or jumps across sessions.
Every value the robot takes is checked against the one before: the step it physically makes.
"""

from __future__ import annotations

import math
import random
import re
from dataclasses import dataclass, field

from typing import Callable

from control.joints import JOINT_INDEX, joint_indexes
from control.robot_description import KR210_HOME_DEG
from rsi.ethernet_config import EthernetConfig
from rsi.errors import RsiRejected
from rsi.robot_side import RobBuilder, parse_sen
from sim_devices.robot_rsi import kr210_flange_pose_mm_deg

#: The gateway side: (datagram, arrival time ns) -> reply bytes or None (e.g. CycleLoop.handle
#: plus its after_reply, see sim/plant_cell.py).
Gateway = Callable[[bytes, int], "bytes | None"]

CYCLE_NS = 4_000_000
#: RIst/RSol sent every cycle: the flange at HOME (the gateway corrects joints; it does not read them).
HOME_FLANGE_POSE_MM_DEG = list(kr210_flange_pose_mm_deg(KR210_HOME_DEG))


@dataclass
class RobotSide:
    """What the virtual robot did: the largest step per axis it made and how it went."""

    max_step_deg: list[float] = field(default_factory=lambda: [0.0] * 6)
    replies_taken: int = 0
    unanswered: int = 0
    sessions: int = 1
    timeouts: int = 0


class VirtualKrc:
    def __init__(
        self,
        gateway: Gateway,
        ethernet: EthernetConfig,
        *,
        joint_error_deg=(0.2, -0.1, 0.15),
        timeout_cycles: int = 100,
        seed: int = 0,
        ipoc_start: int = 4_208_000,
        ipoc_step: int = 4,
    ) -> None:
        self.gateway = gateway
        self.ethernet = ethernet
        self.builder = RobBuilder(ethernet.rob_layout())
        self.attributes = ethernet.correction_attributes()
        self.joints = [int(name[1:]) for name in self.attributes]  # joint numbers of the correction, A1 -> 1
        self._correction_indexes = joint_indexes(self.joints)
        self.timeout_cycles = timeout_cycles
        self.joint_error_deg = list(joint_error_deg) + [0.0] * (6 - len(joint_error_deg))
        self.program_deg = list(KR210_HOME_DEG)
        self.carried_deg = [0.0] * 6  # kept from earlier sessions
        self.total_deg = [0.0] * 6  # this session's correction
        self.ipoc = ipoc_start
        self.ipoc_start = ipoc_start
        self.ipoc_step = ipoc_step
        self.delay = 0
        self.now_ns = 0
        self.stopped = False
        self.rng = random.Random(seed)
        self.sent: list[bytes] = []
        self.side = RobotSide()

    # --- what the gratings see -----------------------------------------------------------
    def output_deg(self, joint: int) -> float:
        """The joint's true angle: commanded pose plus the error the motor encoder misses."""
        index = JOINT_INDEX[joint]
        return self.program_deg[index] + self.carried_deg[index] + self.total_deg[index] + self.joint_error_deg[index]

    # --- the cycle -----------------------------------------------------------------------
    def datagram(self) -> bytes:
        command = [self.program_deg[a] + self.carried_deg[a] + self.total_deg[a] for a in range(6)]
        return self.builder.build(
            self.ipoc,
            rist_mm_deg=HOME_FLANGE_POSE_MM_DEG,
            rsol_mm_deg=HOME_FLANGE_POSE_MM_DEG,
            aipos_deg=command,
            aspos_deg=command,
            delay_count=self.delay,
        )

    def cycle(self, *, to_gateway: bool = True, reply_in_time: bool = True) -> None:
        """One interpolation cycle: send, take the reply if it came in time, else hold."""
        if self.stopped:
            self.rsi_off_on(50, "restart")  # the operator restarts the program after RSITimeout
        data = self.datagram()
        self.sent.append(data)
        self.now_ns += CYCLE_NS
        reply = self.gateway(data, self.now_ns) if to_gateway else None
        values = self._valid(reply) if reply_in_time else None
        if values is None:
            self.side.unanswered += 1
            self.delay += 1
            if self.delay >= self.timeout_cycles:
                self.stopped = True
                self.side.timeouts += 1
        else:
            self.side.replies_taken += 1
            self._take(values)
        self.ipoc += self.ipoc_step

    def _valid(self, reply: bytes | None) -> list[float] | None:
        if reply is None:
            return None
        try:
            sen = parse_sen(
                reply,
                self.ethernet.sentype,
                self.ethernet.correction_tag,
                self.attributes,
                text_elements=self.ethernet.receive_text_types(),
                expected_ipoc_text=str(self.ipoc),
            )
        except RsiRejected:
            return None
        return list(sen.correction)

    def _take(self, values: list[float]) -> None:
        new = list(self.total_deg)
        for value, index in zip(values, self._correction_indexes):
            new[index] = value
        for axis in range(6):
            step = abs(new[axis] - self.total_deg[axis])
            if step > self.side.max_step_deg[axis]:
                self.side.max_step_deg[axis] = step
        self.total_deg = new

    # --- events --------------------------------------------------------------------------
    def silence(self, cycles: int) -> None:
        """No datagram reaches the gateway and none is answered (a cable pulled for a while)."""
        for _ in range(cycles):
            if self.stopped:
                self.now_ns += CYCLE_NS
                continue
            self.cycle(to_gateway=False)

    def rsi_off_on(self, pause_cycles: int, ipoc_policy: str) -> None:
        self.carried_deg = [self.carried_deg[a] + self.total_deg[a] for a in range(6)]
        self.total_deg = [0.0] * 6
        self.delay = 0
        self.stopped = False
        self.side.sessions += 1
        self.now_ns += pause_cycles * CYCLE_NS
        if ipoc_policy == "clock":
            self.ipoc += pause_cycles * self.ipoc_step
        elif ipoc_policy == "restart":
            self.ipoc = self.ipoc_start
        else:
            self.ipoc = self.rng.randrange(0, 2**40)

    def replay(self, back: int) -> None:
        """An old datagram arrives again, mid-cycle (its reply, if any, is for an old IPOC)."""
        if len(self.sent) > back:
            data = self.sent[-1 - back]
            self.gateway(data, self.now_ns + CYCLE_NS // 2)

    def absurd(self, kind: str) -> None:
        """A datagram with a number no controller sends, mid-cycle."""
        text = self.datagram().decode()
        if kind == "delay":
            start = text.index('<Delay D="') + len('<Delay D="')
            text = text[:start] + "2147483648" + text[text.index('"', start) :]
        elif kind == "ipoc":
            start = text.index("<IPOC>") + len("<IPOC>")
            text = text[:start] + str(2**64) + text[text.index("</IPOC>") :]
        elif kind == "axis":
            text = re.sub(r'(<AIPos A1=")[^"]*', r"\g<1>1e300", text, count=1)
        self.gateway(text.encode(), self.now_ns + CYCLE_NS // 2)


def worst_step(side: RobotSide) -> float:
    return max(side.max_step_deg) if side.max_step_deg else math.nan
