"""The loop's counters (gateway.ipc.status_block.COUNTER_NAMES) and their list indexes, looked up once."""

from __future__ import annotations

from dataclasses import dataclass, field

from gateway.ipc.status_block import COUNTER_NAMES

COUNTER_INDEX = {name: i for i, name in enumerate(COUNTER_NAMES)}


@dataclass
class LoopCounters:
    values: list[int] = field(default_factory=lambda: [0] * len(COUNTER_NAMES))

    def __getitem__(self, name: str) -> int:
        return self.values[COUNTER_INDEX[name]]


# Indexes into LoopCounters.values: the cycle counts by index, a dict lookup per count would cost.
C_PACKETS, C_REPLIES, C_REJECTED, C_WRONG_SOURCE = (
    COUNTER_INDEX[n] for n in ("packets", "replies", "rejected", "wrong_source")
)
C_DUP, C_REORDER, C_GAPS, C_LOST, C_SESSIONS = (
    COUNTER_INDEX[n] for n in ("duplicates", "reordered", "gaps", "lost_cycles", "sessions")
)
C_DRAINED, C_HOLDS, C_CLAMPS, C_SLOW, C_TRACE_DROP, C_INTERNAL = (
    COUNTER_INDEX[n] for n in ("drained", "holds", "clamps", "slow_service", "trace_dropped", "internal_errors")
)
C_UNSURE, C_NOT_TAKEN, C_AFTER_REPLY = (COUNTER_INDEX[n] for n in ("unsure", "not_taken", "after_reply_errors"))
