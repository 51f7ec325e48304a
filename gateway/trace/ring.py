"""A single-producer single-consumer ring of fixed-size trace records in shared memory.

The loop (producer) packs one record per cycle straight into a slot and never waits: when the
ring is full the record is dropped and counted. The trace writer (consumer, another process)
drains whole batches. The schema travels inside the segment, so `attach(name)` needs nothing else.

Layout (all counters are 8-byte aligned u64):

    0    magic, layout version, record size, slot stride, capacity, schema JSON length
    64   producer line: write index (copy A), dropped (A), write index (B), dropped (B)
    128  consumer line: read index (A), (B), then writer statistics, each as (A, B)
    512  schema JSON (UTF-8), padded to 64
    ...  capacity slots of `stride` bytes

Publication order: the producer packs the slot, then stores the new write index; the consumer
copies the slots out, then stores the new read index. A stale index is always safe (the consumer
sees fewer records, the producer less space). This relies on stores becoming visible in program
order, which x86-64 (TSO) guarantees; Python has no memory fence for weaker CPUs.

Torn reads: an 8-byte aligned store is a single instruction on x86-64, but nothing in Python
promises that. So every counter is stored twice (A then B) and read in the opposite order
(B then A); a value is accepted only when both reads agree, else the reader keeps the last value
it accepted (never ahead of the truth). If one of the two reads was torn, the accepted value
equals the other, untorn read: a value that was really published (A and B are each stored only
after the slot). Only two torn reads that happen to agree could slip through.
"""

from __future__ import annotations

import struct
import time
from multiprocessing import shared_memory

from gateway.ipc.shm import attach_untracked
from typing import Any

from gateway.trace.schema import TraceSchema, as_schema

MAGIC = int.from_bytes(b"HILTRACE", "little")
LAYOUT_VERSION = 1
HEADER_BYTES = 512
_HEADER = struct.Struct("<QIIIIQI")  # magic, version, record size, stride, reserved, capacity, schema length

# u64 positions in the header (index into a memoryview cast to 'Q').
_WRITE_A, _DROPPED_A, _WRITE_B, _DROPPED_B = 8, 9, 10, 11
_READ_A, _READ_B = 16, 17
#: The trace retention's counters (gateway.trace.retention): published like the others, shown apart.
RETENTION_STATS = ("segments_pruned", "bytes_pruned", "prune_errors")
CONSUMER_STATS = ("records_written", "records_lost", "write_errors", "flight_dumps", "heartbeat_ns", *RETENTION_STATS)
_STATS_BASE = 18  # each stat has two copies: _STATS_BASE + 2 * k (A) and + 1 (B)
_MAX_CONSISTENT_TRIES = 4
assert _STATS_BASE + 2 * len(CONSUMER_STATS) <= HEADER_BYTES // 8, "writer statistics overflow the header"


class RingError(RuntimeError):
    """The shared-memory segment is missing, not a trace ring, or inconsistent."""


def _round_up(value: int, multiple: int) -> int:
    return (value + multiple - 1) // multiple * multiple


class TraceRing:
    """One SPSC ring. Use `TraceRing.create` in the owner and `TraceRing.attach` elsewhere.

    Exactly one process pushes and exactly one drains; either may be the creator.
    """

    def __init__(self, shm: shared_memory.SharedMemory, owner: bool) -> None:
        self._shm = shm
        self._owner = owner
        magic, version, record_size, stride, _, capacity, schema_len = _HEADER.unpack_from(shm.buf, 0)
        if magic != MAGIC:
            raise RingError(f"shared memory {shm.name!r} is not a trace ring (magic {magic:#x})")
        if version != LAYOUT_VERSION:
            raise RingError(f"trace ring {shm.name!r}: layout version {version}, this code reads {LAYOUT_VERSION}")
        schema_json = bytes(shm.buf[HEADER_BYTES : HEADER_BYTES + schema_len]).decode("utf-8")
        self.schema: TraceSchema = TraceSchema.from_json(schema_json)
        if self.schema.size != record_size:
            raise RingError(
                f"trace ring {shm.name!r}: record size {record_size} does not match its schema ({self.schema.size})"
            )
        self.capacity: int = capacity
        self.stride: int = stride
        self._data_offset = _round_up(HEADER_BYTES + schema_len, 64)
        expected = self._data_offset + capacity * stride
        if shm.size < expected:
            raise RingError(f"trace ring {shm.name!r}: {shm.size} bytes, layout needs {expected}")
        self._buf = shm.buf
        self._header_view = shm.buf[:HEADER_BYTES]
        self._words = self._header_view.cast("Q")
        # The record plus pad bytes up to the stride: packs and unpacks whole slots in one call.
        self._slot_struct = struct.Struct(self.schema.format + f"{stride - record_size}x")
        self._pack_into = self._slot_struct.pack_into
        # Local views: each side owns one index; the other side's index is a cached, never-ahead copy.
        self._write = self._read_counter(_WRITE_A, _WRITE_B, 0)
        self._dropped = self._read_counter(_DROPPED_A, _DROPPED_B, 0)
        self._read = self._read_counter(_READ_A, _READ_B, 0)
        self._read_seen = self._read
        self._write_seen = self._write
        self._stats_seen = [0] * len(CONSUMER_STATS)
        self._push = self._build_push()
        self.push = self._push  # type: ignore[method-assign]

    # -- construction -------------------------------------------------------------------------

    @classmethod
    def create(cls, name: str | None, schema: TraceSchema | Any, capacity: int) -> "TraceRing":
        """Create a ring segment (name None = a unique generated name) for `capacity` records."""
        schema = as_schema(schema)
        if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity < 2:
            raise ValueError(f"trace ring capacity {capacity!r}: expected an integer >= 2")
        schema_json = schema.to_json().encode("utf-8")
        stride = _round_up(schema.size, 8)
        size = _round_up(HEADER_BYTES + len(schema_json), 64) + capacity * stride
        try:
            shm = shared_memory.SharedMemory(name, create=True, size=size)
        except FileExistsError:
            raise RingError(
                f"a shared memory segment named {name!r} exists already (another gateway running, "
                f"or a stale one: remove /dev/shm/{name})"
            ) from None
        # Touch every page now: a first-touch page fault inside push() costs microseconds.
        chunk = bytes(1 << 20)
        for start in range(0, size, len(chunk)):
            end = min(size, start + len(chunk))
            shm.buf[start:end] = chunk[: end - start]
        _HEADER.pack_into(shm.buf, 0, MAGIC, LAYOUT_VERSION, schema.size, stride, 0, capacity, len(schema_json))
        shm.buf[HEADER_BYTES : HEADER_BYTES + len(schema_json)] = schema_json
        try:
            return cls(shm, owner=True)
        except Exception:
            shm.close()
            shm.unlink()
            raise

    @classmethod
    def attach(cls, name: str) -> "TraceRing":
        """Attach to an existing ring by name (the schema is read from the segment)."""
        try:
            shm = attach_untracked(name)
        except FileNotFoundError:
            raise RingError(f"no trace ring named {name!r} (shared memory not found)") from None
        try:
            return cls(shm, owner=False)
        except Exception:
            shm.close()
            raise

    @property
    def name(self) -> str:
        return self._shm.name

    def close(self) -> None:
        """Unmap; the creator also removes the segment name."""
        if self._buf is None:
            return
        self._push = self.push = None  # type: ignore[assignment]  # drop the closure's views
        self._words.release()
        self._header_view.release()
        self._words = self._header_view = None  # type: ignore[assignment]
        self._buf = None  # type: ignore[assignment]
        self._shm.close()
        if self._owner:
            try:
                self._shm.unlink()
            except FileNotFoundError:
                pass

    def __enter__(self) -> "TraceRing":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- counters -----------------------------------------------------------------------------

    def _store(self, a: int, b: int, value: int) -> None:
        words = self._words
        words[a] = value
        words[b] = value

    def _read_counter(self, a: int, b: int, fallback: int) -> int:
        words = self._words
        for _ in range(_MAX_CONSISTENT_TRIES):
            second = words[b]
            first = words[a]
            if first == second:
                return first
        return fallback

    # -- producer -----------------------------------------------------------------------------

    def push(self, *values: Any) -> bool:
        """Pack one record into the next slot; False (and counted as dropped) when the ring is full.

        Never blocks. `values` in schema order; a wrong count or type raises struct.error.
        (The instance's `push` is a closure built by `_build_push`; this method documents it.)
        """
        return self._push(*values)

    def _build_push(self) -> Any:
        # Locals of a closure instead of attributes: fewer lookups on the loop's hot path,
        # which matters most when the loop sleeps between cycles and runs with cold caches.
        buf, words, pack_into = self._buf, self._words, self._pack_into
        capacity, stride, base = self.capacity, self.stride, self._data_offset
        end = base + capacity * stride
        write = self._write
        read_seen = self._read_seen
        dropped = self._dropped
        offset = base + (write % capacity) * stride
        read_counter = self._read_counter

        def push(*values: Any) -> bool:
            nonlocal write, read_seen, dropped, offset
            if write - read_seen >= capacity:
                read_seen = read_counter(_READ_A, _READ_B, read_seen)
                if write - read_seen >= capacity:
                    dropped += 1
                    words[_DROPPED_A] = dropped
                    words[_DROPPED_B] = dropped
                    return False
            pack_into(buf, offset, *values)
            write += 1
            words[_WRITE_A] = write  # publish only after the slot is complete
            words[_WRITE_B] = write
            offset += stride
            if offset == end:
                offset = base
            return True

        return push

    # -- consumer -----------------------------------------------------------------------------

    def available(self) -> int:
        """Records published and not yet drained (consumer side)."""
        self._write_seen = self._read_counter(_WRITE_A, _WRITE_B, self._write_seen)
        return self._write_seen - self._read

    def drain_bytes(self, max_records: int) -> tuple[int, bytes]:
        """Take up to `max_records` records as (count, packed bytes of count * stride)."""
        available = self.available()
        if available < 0 or available > self.capacity:
            raise RingError(
                f"trace ring {self.name!r}: write index {self._write_seen} and read index "
                f"{self._read} are inconsistent (capacity {self.capacity})"
            )
        count = min(available, max_records)
        if count <= 0:
            return 0, b""
        start = self._read % self.capacity
        first = min(count, self.capacity - start)
        base = self._data_offset
        stride = self.stride
        data = bytes(self._buf[base + start * stride : base + (start + first) * stride])
        if first < count:
            data += bytes(self._buf[base : base + (count - first) * stride])
        # Copied out: only now may the producer reuse these slots.
        self._read += count
        self._store(_READ_A, _READ_B, self._read)
        return count, data

    def drain(self, max_records: int = 1 << 30) -> list[tuple]:
        """Take up to `max_records` records as value tuples, oldest first."""
        count, data = self.drain_bytes(max_records)
        if not count:
            return []
        return list(self._slot_struct.iter_unpack(data))

    # -- counters readable by both sides -------------------------------------------------------

    @property
    def accepted(self) -> int:
        """Records written into the ring (published write index)."""
        self._write_seen = self._read_counter(_WRITE_A, _WRITE_B, self._write_seen)
        return self._write_seen

    @property
    def dropped(self) -> int:
        """Records refused because the ring was full."""
        self._dropped = self._read_counter(_DROPPED_A, _DROPPED_B, self._dropped)
        return self._dropped

    @property
    def pushed(self) -> int:
        """push() calls: accepted + dropped."""
        return self.accepted + self.dropped

    @property
    def drained(self) -> int:
        """Records the consumer has taken (published read index)."""
        self._read_seen = self._read_counter(_READ_A, _READ_B, self._read_seen)
        return self._read_seen

    def counters(self) -> dict[str, int]:
        accepted, dropped, drained = self.accepted, self.dropped, self.drained
        return {
            "pushed": accepted + dropped,
            "accepted": accepted,
            "dropped": dropped,
            "drained": drained,
            "pending": accepted - drained,
            "capacity": self.capacity,
        }

    # -- consumer statistics (the writer publishes its status here for the supervisor) ---------

    def publish_consumer_stats(self, **values: int) -> None:
        """Store writer statistics (names in CONSUMER_STATS, non-negative integers)."""
        for key, value in values.items():
            try:
                k = CONSUMER_STATS.index(key)
            except ValueError:
                raise KeyError(f"consumer stat {key!r}: expected one of {', '.join(CONSUMER_STATS)}") from None
            self._store(_STATS_BASE + 2 * k, _STATS_BASE + 2 * k + 1, int(value))

    def consumer_stats(self) -> dict[str, int]:
        """The writer's last published statistics (heartbeat_ns is its time.monotonic_ns())."""
        out = {}
        for k, key in enumerate(CONSUMER_STATS):
            value = self._read_counter(_STATS_BASE + 2 * k, _STATS_BASE + 2 * k + 1, self._stats_seen[k])
            self._stats_seen[k] = value
            out[key] = value
        return out

    def status(self) -> dict[str, Any]:
        """Ring counters plus the writer's published statistics (`writer`: the write path,
        `retention`: the pruning) and the age of its heartbeat (None before the first one):
        what the gateway's status shows about the trace."""
        out: dict[str, Any] = self.counters()
        stats = self.consumer_stats()
        heartbeat = stats.pop("heartbeat_ns")
        out["retention"] = {key: stats.pop(key) for key in RETENTION_STATS}
        out["writer"] = stats
        out["writer_heartbeat_age_s"] = (time.monotonic_ns() - heartbeat) / 1e9 if heartbeat else None
        return out

    def heartbeat(self) -> None:
        """Consumer: publish that it is alive now."""
        self.publish_consumer_stats(heartbeat_ns=time.monotonic_ns())
