"""SIGKILL of the writer process and of the producer process mid-run (real processes).

After each kill every CSV left behind must parse completely with the csv module (no partial
row), every sidecar must be valid JSON, and the records on disk must be exactly the expected
sequence. The loss bound after a writer kill is checked loosely (scheduling on a shared
machine); the exact flush deadline is checked with a hand-driven clock in test_trace_writer.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import signal
from pathlib import Path

import pytest

from gateway.trace.read import trace_info
from gateway.trace.ring import TraceRing
from gateway.trace.writer import StopFlag, run_writer
from tests.support.waiting import wait_for
from tests.support.trace_helpers import FAULT, SCHEMA, config, make_record, produce, segment_seqs

FORK = multiprocessing.get_context("fork")
FLUSH_MS = 20.0
POLL_S = 0.005
PERIOD_S = 0.001  # the producer runs at 1 kHz (a 4 ms loop would make the test 4x longer)


def start_writer(ring: TraceRing, directory: Path, stop) -> multiprocessing.Process:
    process = FORK.Process(
        target=run_writer,
        args=(
            ring.name,
            SCHEMA.to_json(),
            config(directory, flush_ms=FLUSH_MS, segment_s=0.25),
            {"config_sha256": "kill-test"},
            stop,
        ),
        kwargs={"cycle_ms": 1.0, "fault_state_code": FAULT, "poll_s": POLL_S},
    )
    process.start()
    return process


def check_directory(directory: Path) -> list[int]:
    """Every file parses completely; returns the seqs on disk in segment order."""
    seqs: list[int] = []
    for path in sorted(directory.iterdir()):
        if path.name.startswith(".") and path.name.endswith(".tmp"):
            # Killed while opening a segment (header written, not yet renamed) or replacing a
            # sidecar: no record is in it, and the next start removes it (repair_partial_rows).
            assert path.read_text().count("\n") <= 1 or path.name.endswith(".json.tmp"), path.name
        elif path.suffix == ".json":
            json.loads(path.read_text())
        elif path.name.startswith("trace-"):
            seqs += segment_seqs(path)
        else:
            assert path.suffix == ".csv", f"unexpected file left behind: {path.name}"
    return seqs


@pytest.fixture
def ring():
    created = TraceRing.create(None, SCHEMA, 1 << 16)
    yield created
    created.close()


@pytest.mark.slow
def test_sigkill_of_the_writer_loses_at_most_the_unflushed_rows(ring, tmp_path):
    stop_producer, stop_writer = StopFlag(FORK), StopFlag(FORK)
    producer = FORK.Process(target=produce, args=(ring.name, stop_producer, PERIOD_S))
    producer.start()
    writer = start_writer(ring, tmp_path, stop_writer)
    second = None
    try:
        wait_for(lambda: ring.consumer_stats()["records_written"] >= 600)  # > 2 segments in
        os.kill(writer.pid, signal.SIGKILL)
        writer.join(5)
        taken_by_killed_writer = ring.drained
        seqs = check_directory(tmp_path)  # what the killed writer left, before anyone repairs it
        assert len(list(tmp_path.glob("trace-*.csv"))) >= 2
        assert seqs == list(range(len(seqs)))
        lost = taken_by_killed_writer - len(seqs)
        assert 0 <= lost <= (FLUSH_MS / 1000 + POLL_S + 0.5) / PERIOD_S  # loose: see module docstring
        killed_segment = sorted(tmp_path.glob("trace-*.json"))[-1]
        assert json.loads(killed_segment.read_text())["closed"] is False

        # the supervisor restarts the writer: it resumes where the killed one had drained to
        second = start_writer(ring, tmp_path, stop_writer)
        done = ring.consumer_stats()["records_written"]
        wait_for(lambda: ring.consumer_stats()["records_written"] > done + 100)
        stop_producer.set()
        producer.join(5)
        stop_writer.set()
        second.join(10)
        assert second.exitcode == 0
        final = check_directory(tmp_path)
        assert ring.dropped == 0
        assert final == seqs + list(range(taken_by_killed_writer, ring.accepted))
        info = trace_info(tmp_path)
        assert info["missing_records"] == lost and info["records"] == len(final)
    finally:
        for process in (producer, writer, second):
            if process is not None and process.is_alive():
                process.kill()


@pytest.mark.slow
def test_sigkill_of_the_producer_loses_nothing_published(ring, tmp_path):
    stop_producer, stop_writer = StopFlag(FORK), StopFlag(FORK)
    producer = FORK.Process(target=produce, args=(ring.name, stop_producer, PERIOD_S))
    producer.start()
    writer = start_writer(ring, tmp_path, stop_writer)
    try:
        wait_for(lambda: ring.consumer_stats()["records_written"] >= 400)
        os.kill(producer.pid, signal.SIGKILL)
        producer.join(5)
        published = ring.accepted
        seqs = check_directory(tmp_path)  # readable while the writer is still running
        assert seqs == list(range(len(seqs)))
        stop_writer.set()
        writer.join(10)
        assert writer.exitcode == 0
        final = check_directory(tmp_path)
        assert final == list(range(published)) and ring.dropped == 0
        sidecars = [json.loads(p.read_text()) for p in sorted(tmp_path.glob("trace-*.json"))]
        assert all(s["closed"] for s in sidecars)
        assert sum(s["records"] for s in sidecars) == published
        assert ring.consumer_stats()["records_written"] == published
    finally:
        for process in (producer, writer):
            if process.is_alive():
                process.kill()


@pytest.mark.slow
def test_sigterm_stops_a_spawned_writer_cleanly(ring, tmp_path):
    from gateway.trace.writer import start_writer_process

    process, flag = start_writer_process(
        ring, config(tmp_path, flush_ms=FLUSH_MS), {"config_sha256": "t"}, cycle_ms=4.0, fault_state_code=FAULT
    )
    try:
        for seq in range(300):
            assert ring.push(*make_record(seq))
        wait_for(lambda: ring.consumer_stats()["heartbeat_ns"] > 0)  # the writer is up
        process.terminate()  # SIGTERM: drain, flush, fsync, final sidecar
        process.join(10)
        assert process.exitcode == 0 and not flag.is_set()
        assert check_directory(tmp_path) == list(range(300))
        sidecar = json.loads(sorted(tmp_path.glob("trace-*.json"))[-1].read_text())
        assert sidecar["closed"] is True and sidecar["meta"] == {"config_sha256": "t"}
    finally:
        if process.is_alive():
            process.kill()
