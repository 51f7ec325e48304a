"""Shared-memory slots through which driver processes hand EncoderSamples to the loop.

Two slots per joint, the newest sample and the newest good one, one writer per joint, any
number of readers, no locks: a seqlock. The
writer makes the slot's sequence odd, writes the record, then makes it even again; a reader
copies the record between two reads of the sequence and retries when they differ or are odd.
A reader therefore never blocks and never sees a torn sample.
"""

from __future__ import annotations

import struct

from gateway.ipc.shm import SharedBlock

from control.joints import JOINT_NUMBERS, joint_index
from drivers.sample import SAMPLE_RECORD, EncoderSample, SampleFlags

N_SLOTS = len(JOINT_NUMBERS)
_SEQ = struct.Struct("<Q")
_SLOT_SIZE = 8 + EncoderSample.RECORD_SIZE  # sequence word + record (48 bytes, 8-aligned)
_MAX_RETRIES = 50
# Byte offset of each joint number's slots, computed once: the loop reads them every cycle, and
# a joint outside 1..6 is a KeyError instead of another joint's slot.
_NEWEST_OFFSET = {joint: joint_index(joint) * _SLOT_SIZE for joint in JOINT_NUMBERS}
_GOOD_OFFSET = {joint: (N_SLOTS + joint_index(joint)) * _SLOT_SIZE for joint in JOINT_NUMBERS}


class SampleBoard(SharedBlock):
    """Slots for joints 1..6 in one shared-memory block. Create once; attach from other processes."""

    SIZE = _SLOT_SIZE * 2 * N_SLOTS

    def publish(self, sample: EncoderSample) -> None:
        """Write `sample` as its joint's newest (joint 1..6), and as its newest good one when ok.

        One writer per joint.
        """
        self._write(_NEWEST_OFFSET[sample.joint], sample)
        if sample.ok:
            self._write(_GOOD_OFFSET[sample.joint], sample)

    def _write(self, offset: int, sample: EncoderSample) -> None:
        seq = _SEQ.unpack_from(self._buf, offset)[0]
        _SEQ.pack_into(self._buf, offset, seq + 1 | 1)  # odd: write in progress
        sample.pack_into(self._buf, offset + 8)
        _SEQ.pack_into(self._buf, offset, (seq | 1) + 1)  # even again: stable

    def read(self, joint: int) -> EncoderSample | None:
        """The joint's newest sample, or None if nothing was ever published (or it is being
        rewritten faster than it can be copied, which a healthy driver never does)."""
        return self._read(_NEWEST_OFFSET[joint])

    def read_good(self, joint: int) -> EncoderSample | None:
        """The joint's newest sample that was ok when published (None: never one)."""
        return self._read(_GOOD_OFFSET[joint])

    def read_fields(self, joint: int) -> tuple | None:
        """The newest sample as its raw record fields (raw_counts, position_mm, flags, joint,
        time_ns, seq): what the loop reads every cycle, without building objects."""
        return self._read_fields(_NEWEST_OFFSET[joint])

    def read_good_fields(self, joint: int) -> tuple | None:
        return self._read_fields(_GOOD_OFFSET[joint])

    def _read_fields(self, offset: int) -> tuple | None:
        buf = self._buf
        for _ in range(_MAX_RETRIES):
            before = _SEQ.unpack_from(buf, offset)[0]
            if before & 1:
                continue
            if before == 0:
                return None
            fields = SAMPLE_RECORD.unpack_from(buf, offset + 8)
            if _SEQ.unpack_from(buf, offset)[0] == before:
                return fields
        return None

    def _read(self, offset: int) -> EncoderSample | None:
        fields = self._read_fields(offset)
        if fields is None:
            return None
        raw, position_mm, flags, joint, time_ns, seq = fields
        return EncoderSample(raw, position_mm, SampleFlags(flags), time_ns, seq, joint)


_COUNTER_FIELDS = (
    "frames",
    "crc_errors",
    "malformed",
    "timeouts",
    "error_bits",
    "warning_bits",
    "reconnects",
    "seq_gaps",
    "internal_errors",
)
_COUNTERS = struct.Struct(f"<{len(_COUNTER_FIELDS)}Q")


_COUNTER_OFFSET = {joint: joint_index(joint) * _COUNTERS.size for joint in JOINT_NUMBERS}


class CounterBoard(SharedBlock):
    """Each joint's DriverCounters, published by its driver host for status and traces.

    Counters only grow and are read for display, so a plain copy is enough (no seqlock).
    """

    FIELDS = _COUNTER_FIELDS
    SIZE = _COUNTERS.size * N_SLOTS

    def publish(self, joint: int, counters: dict[str, int]) -> None:
        _COUNTERS.pack_into(self._buf, _COUNTER_OFFSET[joint], *(counters[f] for f in _COUNTER_FIELDS))

    def read(self, joint: int) -> dict[str, int]:
        values = _COUNTERS.unpack_from(self._buf, _COUNTER_OFFSET[joint])
        return dict(zip(_COUNTER_FIELDS, values))
