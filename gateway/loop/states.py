"""The gateway's states and how they follow from what it knows.

The state is derived, not stepped: the operator's `armed` intent, a latched fault, silence
from the robot, and this cycle's health decide it. That keeps the transitions few and
obvious:

    FAULT     latched by a persistent degradation, a limit breach or an internal error;
              cleared only by reset (then PASSIVE until armed again)
    LOST      no valid packet for `lost_after_cycles` cycles
    PASSIVE   not armed: every packet is answered with a hold
    DEGRADED  armed, but this cycle's data is not usable: hold
    ARMED     armed and healthy: corrections are applied
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Callable


class GatewayState(enum.IntEnum):
    PASSIVE = 0
    ARMED = 1
    DEGRADED = 2
    LOST = 3
    FAULT = 4


class HoldReason(enum.IntFlag):
    """Why this cycle held instead of applying the compensator's output (traced per cycle)."""

    NONE = 0
    NOT_ARMED = 1 << 0
    SAMPLE_UNUSABLE = 1 << 1  # a grating sample was stale/flagged
    ROBOT_DATA = 1 << 2  # the robot's packet lacked or had unusable axis data
    COMPENSATOR = 1 << 3  # the compensator failed or produced no output
    FAULT = 1 << 4
    NEW_SESSION = 1 << 5
    MOVING = 1 << 6  # the robot is moving: no corrections while it travels


Transition = Callable[[GatewayState, GatewayState, str], None]


@dataclass
class StateMachine:
    """Holds the inputs of the state and reports each change once."""

    fault_after_degraded_cycles: int = 250
    on_transition: Transition | None = None
    armed: bool = False
    fault_reason: str = ""
    lost: bool = False
    state: GatewayState = GatewayState.PASSIVE
    degraded_cycles: int = 0
    transitions: int = 0

    def arm(self) -> None:
        self.armed = True
        self._update("armed by operator")

    def disarm(self) -> None:
        self.armed = False
        self._update("disarmed by operator")

    def reset(self) -> None:
        """Clear a latched fault. The gateway is disarmed too: going live again is a decision."""
        self.fault_reason = ""
        self.armed = False
        self.degraded_cycles = 0
        self._update("fault reset by operator")

    def fault(self, reason: str) -> None:
        if not self.fault_reason:
            self.fault_reason = reason
        self._update(reason)

    def set_lost(self, lost: bool, reason: str = "") -> None:
        if lost != self.lost:
            self.lost = lost
            self._update(reason or ("robot silent" if lost else "robot packets again"))

    def cycle(self, healthy: bool, reason: str = "") -> GatewayState:
        """Record this cycle's health (only counts while armed); returns the state."""
        if self.armed and not self.fault_reason and not healthy:
            self.degraded_cycles += 1
            if self.degraded_cycles >= self.fault_after_degraded_cycles:
                self.fault(f"degraded for {self.degraded_cycles} cycles: {reason}")
                return self.state
        else:
            self.degraded_cycles = 0
        self._update(reason)
        return self.state

    def _derive(self) -> GatewayState:
        if self.fault_reason:
            return GatewayState.FAULT
        if self.lost:
            return GatewayState.LOST
        if not self.armed:
            return GatewayState.PASSIVE
        if self.degraded_cycles:
            return GatewayState.DEGRADED
        return GatewayState.ARMED

    def _update(self, reason: str) -> None:
        new = self._derive()
        if new is not self.state:
            old, self.state = self.state, new
            self.transitions += 1
            if self.on_transition is not None:
                self.on_transition(old, new, reason)
