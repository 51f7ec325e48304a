"""The trace writer in-process with a hand-driven clock: flush deadline, rotation, sidecars,
write errors (path under a regular file, file size limit), flight recorder."""

from __future__ import annotations

import json
import multiprocessing
import resource
import signal
from pathlib import Path

import pytest

from gateway import __version__
from gateway.trace.read import read_trace, trace_info
from gateway.trace.ring import TraceRing
from gateway.trace.writer import TraceWriter
from tests.support.trace_helpers import (
    ARMED,
    FAULT,
    SCHEMA,
    FakeClock,
    config,
    make_record,
    read_csv_strict,
    segment_seqs,
)

FORK = multiprocessing.get_context("fork")


@pytest.fixture
def ring():
    created = TraceRing.create(None, SCHEMA, 256)
    yield created
    created.close()


def segments(directory: Path, prefix: str = "trace-") -> list[Path]:
    return sorted(directory.glob(prefix + "*.csv"))


def on_disk_seqs(directory: Path, prefix: str = "trace-") -> list[int]:
    seqs = []
    for path in segments(directory, prefix):
        seqs += segment_seqs(path)
    return seqs


def push(ring: TraceRing, seqs, state: int = ARMED) -> None:
    for seq in seqs:
        assert ring.push(*make_record(seq, state))


def test_rows_reach_the_disk_within_flush_ms(ring, tmp_path):
    clock = FakeClock()
    writer = TraceWriter(ring, config(tmp_path, flush_ms=50.0), {"config_sha256": "ab12"}, clock_ns=clock)
    push(ring, range(10))
    writer.poll()
    assert on_disk_seqs(tmp_path) == []  # drained, not yet due
    assert writer.status()["records_pending"] == 10
    clock.advance_ms(49.9)
    writer.poll()
    assert on_disk_seqs(tmp_path) == []
    clock.advance_ms(0.1)
    push(ring, range(10, 15))
    writer.poll()  # 50 ms since the last flush: everything drained so far is written
    assert on_disk_seqs(tmp_path) == list(range(15))
    push(ring, range(15, 20))
    clock.advance_ms(20)
    writer.poll()
    assert len(on_disk_seqs(tmp_path)) == 15
    clock.advance_ms(30)
    writer.poll()
    assert on_disk_seqs(tmp_path) == list(range(20))
    writer.close()
    assert writer.status()["records_written"] == 20 and writer.status()["write_errors"] == 0


def test_rotation_by_time_with_sidecars_at_open_and_close(ring, tmp_path):
    clock = FakeClock()
    writer = TraceWriter(
        ring, config(tmp_path, flush_ms=10.0, segment_s=1.0), {"config_sha256": "ab12"}, clock_ns=clock
    )
    seq = 0
    opened_sidecar = None
    for step in range(25):  # 25 x 100 ms = 2.5 s: three segments
        push(ring, range(seq, seq + 5))
        seq += 5
        clock.advance_ms(100)
        writer.poll()
        if step == 0:  # written when the segment opened, before any rotation or stop
            opened_sidecar = json.loads(segments(tmp_path)[0].with_suffix(".json").read_text())
    writer.close()
    files = segments(tmp_path)
    assert len(files) == 3
    assert files == sorted(files, key=lambda p: p.stat().st_mtime_ns)
    assert opened_sidecar["closed"] is False and opened_sidecar["records"] == 0
    assert opened_sidecar["software_version"] == __version__
    assert opened_sidecar["meta"] == {"config_sha256": "ab12"}
    anchor = opened_sidecar["clock_anchor"]
    assert anchor["monotonic_ns"] > 0 and anchor["wall_time_ns"] > 1.7e18 and 0 <= anchor["uncertainty_ns"] < 1e9
    assert [f["name"] for f in opened_sidecar["fields"]] == ["time_s", *SCHEMA.names]
    assert opened_sidecar["time_column"] == "time_s"
    assert opened_sidecar["fields"][1 + SCHEMA.index("j2.angle_deg")]["unit"] == "deg"
    total = 0
    for path in files:
        sidecar = json.loads(path.with_suffix(".json").read_text())
        rows = read_csv_strict(path)[1:]
        assert sidecar["closed"] is True and sidecar["file"] == path.name
        assert sidecar["records"] == len(rows)
        assert sidecar["first_seq"] == int(rows[0][1]) and sidecar["last_seq"] == int(rows[-1][1])
        assert sidecar["ring"]["dropped_total"] == 0
        total += len(rows)
    assert total == 125 and on_disk_seqs(tmp_path) == list(range(125))
    # opened at the first flush (t = 0.1 s), rotated at the first poll 1 s later, after its flush
    assert [len(read_csv_strict(p)) - 1 for p in files] == [55, 55, 15]


def test_rotation_by_size(ring, tmp_path):
    clock = FakeClock()
    writer = TraceWriter(ring, config(tmp_path, flush_ms=10.0, segment_mb=0.004), clock_ns=clock)
    for start in range(0, 200, 10):
        push(ring, range(start, start + 10))
        clock.advance_ms(10)
        writer.poll()
    writer.close()
    files = segments(tmp_path)
    assert len(files) > 3
    for path in files[:-1]:
        assert path.stat().st_size >= 4000  # rotated only once over the limit, at a flush boundary
    assert on_disk_seqs(tmp_path) == list(range(200))


def test_dropped_records_reach_the_sidecar_and_trace_info(tmp_path):
    ring = TraceRing.create(None, SCHEMA, 8)
    try:
        clock = FakeClock()
        writer = TraceWriter(ring, config(tmp_path, flush_ms=10.0), clock_ns=clock)
        accepted = [seq for seq in range(20) if ring.push(*make_record(seq))]  # 8 in, 12 dropped
        clock.advance_ms(10)
        writer.poll()
        push(ring, range(20, 25))
        writer.close()
        assert accepted == list(range(8))
        sidecar = json.loads(segments(tmp_path)[0].with_suffix(".json").read_text())
        assert sidecar["ring"]["dropped_total"] == 12
        info = trace_info(tmp_path)
        assert info["records"] == 13 and info["gaps"] == [{"after_seq": 7, "missing": 12}]
        assert info["missing_records"] == 12 and info["dropped"] == 12
    finally:
        ring.close()


def test_unwritable_directory_counts_errors_keeps_draining_then_recovers(ring, tmp_path):
    blocker = tmp_path / "not-a-dir"
    blocker.write_text("a regular file where the trace directory's parent should be")
    directory = blocker / "traces"  # ENOTDIR even for root
    clock = FakeClock()
    writer = TraceWriter(ring, config(directory, flush_ms=10.0), clock_ns=clock, retry_s=1.0)
    seq = 0
    for _ in range(30):  # 30 x 50 ms; 40 records per poll, 6000 in all through a 256-slot ring
        for _ in range(40):
            assert ring.push(*make_record(seq))  # the producer never sees the problem
            seq += 1
        clock.advance_ms(50)
        writer.poll()
    status = writer.status()
    assert status["write_errors"] >= 2 and "Not a directory" in status["last_error"]
    assert status["records_lost"] == status["records_drained"] == seq and status["records_written"] == 0
    assert ring.dropped == 0 and ring.consumer_stats()["write_errors"] == status["write_errors"]
    # the disk comes back: after the retry interval the writer opens a segment and goes on
    blocker.unlink()
    blocker.mkdir()
    first_written = None
    for _ in range(30):
        for _ in range(40):
            assert ring.push(*make_record(seq))
            seq += 1
        clock.advance_ms(50)
        writer.poll()
        if first_written is None and writer.status()["records_written"]:
            first_written = seq - writer.status()["records_written"]
    writer.close()
    seqs = on_disk_seqs(directory)
    assert seqs == list(range(seqs[0], seq)) and seqs[0] == first_written
    final = writer.status()
    assert final["records_written"] + final["records_lost"] == seq == final["records_drained"]


def _writer_under_file_size_limit(directory: str, limit_bytes: int, results) -> None:
    ring = TraceRing.create(None, SCHEMA, 512)  # before the limit: it applies to shared memory too
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # get EFBIG instead of being killed
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit_bytes, resource.RLIM_INFINITY))
    clock = FakeClock()
    writer = TraceWriter(ring, config(Path(directory), flush_ms=10.0), clock_ns=clock, retry_s=0.05)
    pushed = 0
    for _ in range(40):
        for _ in range(37):
            pushed += ring.push(*make_record(pushed))
        clock.advance_ms(20)
        writer.poll()
    writer.close()
    results.put((pushed, writer.status()))
    ring.close()


def test_disk_full_short_write_is_cut_back_to_whole_rows(tmp_path):
    results = FORK.Queue()
    child = FORK.Process(target=_writer_under_file_size_limit, args=(str(tmp_path), 60_000, results))
    child.start()
    child.join(20)
    pushed, status = results.get(timeout=1)
    assert child.exitcode == 0
    assert status["write_errors"] > 0 and "too large" in status["last_error"]
    seqs = on_disk_seqs(tmp_path)  # strict: ends with a newline, every row complete
    assert len(seqs) == status["records_written"] > 0
    assert status["records_written"] + status["records_lost"] == pushed == 40 * 37
    assert segments(tmp_path)[0].stat().st_size <= 60_000
    sidecar = json.loads(segments(tmp_path)[0].with_suffix(".json").read_text())
    assert sidecar["write_errors"] > 0 and sidecar["records_lost_to_write_errors"] == status["records_lost"]


def test_flight_recorder_dumps_the_last_seconds_on_fault(ring, tmp_path):
    clock = FakeClock()
    # 0.2 s at 4 ms per cycle = 50 records kept
    writer = TraceWriter(
        ring,
        config(tmp_path, flush_ms=10.0, flight_recorder_s=0.2),
        cycle_ms=4.0,
        fault_state_code=FAULT,
        clock_ns=clock,
    )
    push(ring, range(0, 200))
    writer.poll()
    push(ring, range(200, 230))
    push(ring, range(230, 240), FAULT)  # the first FAULT record is 230
    writer.poll()
    push(ring, range(240, 250), ARMED)
    push(ring, range(250, 253), FAULT)  # re-armed, faulted again: a second dump
    clock.advance_ms(10)
    writer.poll()
    writer.close()
    dumps = segments(tmp_path, "flight-")
    assert len(dumps) == 2 and writer.status()["flight_dumps"] == [str(p) for p in dumps]
    assert on_disk_seqs(tmp_path) == list(range(253))  # the dumps do not disturb the segments
    first = read_trace(dumps[0])
    assert list(first["seq"]) == list(range(181, 231))
    assert list(first["state"][-1:]) == [FAULT] and set(first["state"][:-1]) == {ARMED}
    second = read_trace(dumps[1])
    assert list(second["seq"]) == list(range(201, 251))
    sidecar = json.loads(dumps[0].with_suffix(".json").read_text())
    assert sidecar["kind"] == "flight" and sidecar["trigger"] == {"seq": 230, "state": FAULT}
    assert sidecar["records"] == 50 and sidecar["first_seq"] == 181 and sidecar["closed"] is True
    assert trace_info(tmp_path)["flight_dumps"] == [p.name for p in dumps]


def test_no_flight_dump_without_a_prior_non_fault_record(ring, tmp_path):
    writer = TraceWriter(ring, config(tmp_path, flight_recorder_s=0.2), fault_state_code=FAULT)
    push(ring, range(10), FAULT)  # a writer started while the gateway is already in FAULT
    writer.poll()
    writer.close()
    assert segments(tmp_path, "flight-") == [] and len(on_disk_seqs(tmp_path)) == 10


def test_a_removed_trace_directory_is_noticed_and_recreated(ring, tmp_path):
    import shutil

    directory = tmp_path / "traces"
    clock = FakeClock()
    writer = TraceWriter(ring, config(directory, flush_ms=10.0), clock_ns=clock)
    push(ring, range(10))
    clock.advance_ms(10)
    writer.poll()
    shutil.rmtree(directory)  # an operator "cleaning up" while the gateway runs
    push(ring, range(10, 20))
    clock.advance_ms(10)
    writer.poll()  # written into the unlinked file: noticed, counted as lost, segment closed
    push(ring, range(20, 30))
    clock.advance_ms(10)
    writer.poll()  # a new segment in a recreated directory
    writer.close()
    status = writer.status()
    assert status["records_lost"] == 10 and status["records_written"] == 20 and status["write_errors"] >= 1
    assert "removed" in status["last_error"]
    assert on_disk_seqs(directory) == list(range(20, 30))


def test_run_writer_refuses_a_ring_with_another_schema(ring, tmp_path):
    from gateway.trace.schema import cycle_schema
    from gateway.trace.writer import StopFlag, run_writer

    with pytest.raises(ValueError, match="different schema"):
        run_writer(ring.name, cycle_schema([1]).to_json(), config(tmp_path), {}, StopFlag())
