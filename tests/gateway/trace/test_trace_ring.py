"""The shared-memory SPSC trace ring: order, wrap, drops, counters, torn indexes, two processes."""

from __future__ import annotations

import multiprocessing
import struct
import time

import pytest

from gateway.trace import ring as trace_ring
from gateway.trace.ring import RingError, TraceRing
from tests.support.trace_helpers import SCHEMA, check_record, make_record

FORK = multiprocessing.get_context("fork")


@pytest.fixture
def ring():
    created = TraceRing.create(None, SCHEMA, 16)
    yield created
    created.close()


def test_push_drain_in_order_across_wrap(ring):
    consumer = TraceRing.attach(ring.name)
    try:
        taken = []
        for seq in range(100):
            assert ring.push(*make_record(seq))
            if seq % 7 == 6:  # drain in odd-sized batches so reads straddle the wrap
                taken += consumer.drain(9)
        taken += consumer.drain()
        assert [check_record(r) for r in taken] == list(range(100))
        assert ring.counters() == {
            "pushed": 100,
            "accepted": 100,
            "dropped": 0,
            "drained": 100,
            "pending": 0,
            "capacity": 16,
        }
    finally:
        consumer.close()


def test_full_ring_drops_and_counts_without_blocking(ring):
    results = [ring.push(*make_record(seq)) for seq in range(40)]
    assert results == [True] * 16 + [False] * 24
    assert (ring.pushed, ring.accepted, ring.dropped) == (40, 16, 24)
    records = ring.drain(10)
    assert [check_record(r) for r in records] == list(range(10))
    # room for 10 again: the next 10 go in, the 11th is dropped
    results = [ring.push(*make_record(seq)) for seq in range(40, 51)]
    assert results == [True] * 10 + [False]
    assert [check_record(r) for r in ring.drain()] == list(range(10, 16)) + list(range(40, 50))
    assert ring.counters()["dropped"] == 25


def test_attach_reads_schema_and_counters_from_the_segment(ring):
    for seq in range(20):
        ring.push(*make_record(seq))
    other = TraceRing.attach(ring.name)
    try:
        assert other.schema == SCHEMA and other.capacity == 16
        assert (other.pushed, other.accepted, other.dropped) == (20, 16, 4)
        other.drain(3)
        assert ring.drained == 3
        other.publish_consumer_stats(records_written=3, write_errors=2)
        stats = ring.consumer_stats()
        assert stats["records_written"] == 3 and stats["write_errors"] == 2
        status = ring.status()
        assert status["writer_heartbeat_age_s"] is None and status["pending"] == 13
        assert status["writer"] == {"records_written": 3, "records_lost": 0, "write_errors": 2, "flight_dumps": 0}
        other.heartbeat()
        assert 0 <= ring.status()["writer_heartbeat_age_s"] < 60
    finally:
        other.close()
    # a non-owner close leaves the segment in place
    again = TraceRing.attach(ring.name)
    assert again.capacity == 16 and again.accepted == 16
    again.close()


def test_attach_errors_name_the_segment():
    with pytest.raises(RingError, match="no trace ring named 'hilgw-no-such-ring'"):
        TraceRing.attach("hilgw-no-such-ring")
    from multiprocessing import shared_memory

    shm = shared_memory.SharedMemory(create=True, size=4096)
    try:
        with pytest.raises(RingError, match="not a trace ring"):
            TraceRing.attach(shm.name)
    finally:
        shm.close()
        shm.unlink()


def test_wrong_value_count_raises(ring):
    with pytest.raises(struct.error):
        ring.push(1, 2, 3)
    assert ring.accepted == 0


def test_torn_write_index_is_never_trusted(ring):
    consumer = TraceRing.attach(ring.name)
    try:
        for seq in range(4):
            ring.push(*make_record(seq))
        assert consumer.available() == 4
        words = ring._words
        # the producer is "in the middle" of publishing 9: copy A updated, copy B not yet
        words[trace_ring._WRITE_A] = 9
        assert consumer.available() == 4  # falls back to the last consistent value
        assert [check_record(r) for r in consumer.drain()] == [0, 1, 2, 3]
        words[trace_ring._WRITE_A] = 4
    finally:
        consumer.close()


def test_torn_read_index_makes_the_producer_conservative(ring):
    for seq in range(16):
        ring.push(*make_record(seq))
    consumer = TraceRing.attach(ring.name)
    try:
        words = ring._words
        words[trace_ring._READ_A] = 16  # a torn/in-progress read index: copy B still says 0
        assert not ring.push(*make_record(16))  # treats the ring as still full: no slot overwritten
        words[trace_ring._READ_A] = 0
        assert [check_record(r) for r in consumer.drain()] == list(range(16))
    finally:
        consumer.close()


def _producer(name: str, count: int, results) -> None:
    ring = TraceRing.attach(name)
    accepted = 0
    for seq in range(count):
        accepted += ring.push(*make_record(seq))
    ring.close()
    results.put(accepted)


@pytest.mark.slow
def test_concurrent_producer_process_nothing_corrupted_counts_exact():
    count = 60_000
    ring = TraceRing.create(None, SCHEMA, 64)
    results = FORK.Queue()
    child = FORK.Process(target=_producer, args=(ring.name, count, results))
    try:
        child.start()
        taken = []
        rounds = 0
        while child.is_alive() or ring.available():
            batch = ring.drain(48)
            taken += batch
            rounds += 1
            if rounds % 50 == 0:
                time.sleep(0.001)  # stall now and then so the ring also fills and drops
        child.join(10)
        accepted = results.get(timeout=10)
        taken += ring.drain()
        seqs = [check_record(r) for r in taken]
        assert seqs == sorted(set(seqs))  # strictly increasing: order kept, nothing read twice
        assert len(taken) == accepted == ring.accepted
        assert ring.pushed == count == len(taken) + ring.dropped
        assert ring.dropped == count - len(set(seqs))
    finally:
        if child.is_alive():
            child.kill()
        ring.close()


def test_create_refuses_an_existing_name(ring):
    with pytest.raises(RingError, match="exists already"):
        TraceRing.create(ring.name, SCHEMA, 8)


def test_blank_record_fills_in_place_and_pushes(ring):
    record = SCHEMA.blank_record()
    angle, seq = SCHEMA.index("j2.angle_deg"), SCHEMA.index("seq")
    record[seq], record[angle] = 41, -12.25
    assert ring.push(*record)
    (taken,) = ring.drain()
    assert taken[seq] == 41 and taken[angle] == -12.25 and sum(taken) == 41 - 12.25
