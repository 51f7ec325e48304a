"""What the robot applies now, per axis: a range of totals that the evidence narrows, one value while certain.

The loop cannot see the correction the robot applies; it knows what it sent and, from the
session judge, whether the robot took it (gateway/loop/session_judge.py). While that is
unsure the robot applies one of two values, so the loop keeps both ends and answers only
with what is safe from either (gateway/loop/safety.py). Totals are in deg from the pose at
RSI start, whatever the correction mode; index = axis (A1 first).
"""

from __future__ import annotations

import math
from typing import Sequence


class AppliedRange:
    """[low, high] the robot applies now; `pending_*` is what it becomes when the robot takes our last reply."""

    def __init__(self, corrected: Sequence[bool]) -> None:
        """`corrected`: per axis, whether the reply corrects it (others stay at 0)."""
        self.corrected = list(corrected)
        self.low = [0.0] * 6
        self.high = [0.0] * 6
        self.pending_low = [0.0] * 6
        self.pending_high = [0.0] * 6
        self.mid = [0.0] * 6  # the middle of [low, high]: what the loop takes the robot to apply
        self._superseded: tuple[list[float], ...] | None = None

    def take_evidence(self, taken: bool | None) -> None:
        """From whether the robot took our last reply (None: it may have or not)."""
        low, high = self.low, self.high
        pending_low, pending_high = self.pending_low, self.pending_high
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

    def take_echo(self, echo: Sequence[float]) -> None:
        """The robot says what it applies (its AXISCORR output in a SEND channel): use it."""
        low, high = self.low, self.high
        for axis in range(min(6, len(echo))):
            value = echo[axis]
            if self.corrected[axis] and math.isfinite(value):
                low[axis] = high[axis] = value
                self.pending_low[axis] = self.pending_high[axis] = value

    def update_mid(self) -> None:
        low, high, mid = self.low, self.high, self.mid
        for axis in range(6):
            mid[axis] = 0.5 * (low[axis] + high[axis])

    def start_session(self, held: Sequence[float] | None, total_deg: list[float]) -> None:
        """A new RSI session: the robot applies 0, or (`held`, after a loop restart) that or 0.

        Writes the total the session starts from into `total_deg`. The range before it is
        kept, in case the new session turns out to be old datagrams."""
        self._superseded = (list(self.low), list(self.high), list(self.pending_low), list(self.pending_high))
        for axis in range(6):
            value = held[axis] if held is not None and self.corrected[axis] else 0.0
            self.low[axis] = min(0.0, value)
            self.high[axis] = max(0.0, value)
            total_deg[axis] = value
        self.pending_low[:] = self.low
        self.pending_high[:] = self.high

    def revert_session(self) -> None:
        """The "new session" was old datagrams: back to the range of the session it superseded."""
        saved = self._superseded
        if saved is not None:
            self.low[:], self.high[:] = saved[0], saved[1]
            self.pending_low[:], self.pending_high[:] = saved[2], saved[3]
        self._superseded = None
