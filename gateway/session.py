"""IPOC bookkeeping: sessions, duplicates, reordering and gaps.

The IPOC is opaque: only its order and its step matter. The step is learned from the first
small positive difference, so +1, +4 and +12 per cycle all work. A packet going far back or
jumping far ahead is a new session (the controller restarted RSI).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass


class IpocEvent(enum.Enum):
    NEW_SESSION = "new_session"
    NEXT = "next"  # the expected successor
    GAP = "gap"  # newer than expected: cycles were lost on the way
    DUPLICATE = "duplicate"  # same IPOC again: drop
    REORDERED = "reordered"  # slightly older than the newest seen: drop


@dataclass
class SessionCounters:
    sessions: int = 0
    duplicates: int = 0
    reordered: int = 0
    gaps: int = 0  # gap events
    lost_cycles: int = 0  # cycles missing inside those gaps


class IpocTracker:
    """Classifies each IPOC against the newest one answered."""

    def __init__(self, max_gap_cycles: int = 250, reorder_window_cycles: int = 8, max_step: int = 1000) -> None:
        self.max_gap_cycles = max_gap_cycles
        self.reorder_window_cycles = reorder_window_cycles
        self.max_step = max_step
        self.last_ipoc: int | None = None
        self.step: int = 0  # 0 = not learned yet
        self.counters = SessionCounters()

    def reset(self) -> None:
        self.last_ipoc = None
        self.step = 0

    def observe(self, ipoc: int) -> tuple[IpocEvent, int]:
        """Classify `ipoc`; returns (event, missing cycles for GAP else 0)."""
        last = self.last_ipoc
        counters = self.counters
        if last is None:
            return self._new_session(ipoc)
        diff = ipoc - last
        if diff == 0:
            counters.duplicates += 1
            return IpocEvent.DUPLICATE, 0
        if not self.step:
            if 0 < diff <= self.max_step:
                self.step = diff
                self.last_ipoc = ipoc
                return IpocEvent.NEXT, 0
            return self._new_session(ipoc)
        step = self.step
        if diff < 0:
            if -diff <= self.reorder_window_cycles * step:
                counters.reordered += 1
                return IpocEvent.REORDERED, 0
            return self._new_session(ipoc)
        if diff > self.max_gap_cycles * step:
            return self._new_session(ipoc)
        self.last_ipoc = ipoc
        if diff <= step:
            self.step = diff  # a smaller step than first learned: the first one spanned a loss
            return IpocEvent.NEXT, 0
        missing = -(-diff // step) - 1
        counters.gaps += 1
        counters.lost_cycles += missing
        return IpocEvent.GAP, missing

    def _new_session(self, ipoc: int) -> tuple[IpocEvent, int]:
        self.last_ipoc = ipoc
        self.step = 0
        self.counters.sessions += 1
        return IpocEvent.NEW_SESSION, 0
