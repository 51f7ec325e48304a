"""Reading traces back: typed columns, multi-segment order, partial rows, trace info, CLI entry."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest

from gateway.trace.read import TraceReadError, add_arguments, read_trace, run, trace_info
from gateway.trace.ring import TraceRing
from gateway.trace.writer import TraceWriter, repair_partial_rows
from tests.support.trace_helpers import SCHEMA, FakeClock, config, make_record


@pytest.fixture
def trace_dir(tmp_path):
    """Three segments of 40 records (seq 0..119, except 50..59 dropped), recv_ns 4 ms apart."""
    ring = TraceRing.create(None, SCHEMA, 64)
    clock = FakeClock()
    writer = TraceWriter(
        ring, config(tmp_path, flush_ms=10.0, segment_s=0.15), {"config_sha256": "cafe"}, clock_ns=clock
    )
    for seq in range(120):
        if 50 <= seq < 60:
            continue  # what the writer sees when the ring dropped these
        assert ring.push(*make_record(seq, recv_ns=1_000_000_000 + seq * 4_000_000))
        if seq % 10 == 9:
            clock.advance_ms(40)
            writer.poll()
    writer.close()
    ring.close()
    return tmp_path


def test_read_trace_gives_typed_exact_columns(trace_dir):
    data = read_trace(trace_dir)
    assert list(data) == ["time_s", *SCHEMA.names]
    assert data["time_s"].dtype == np.float64 and 1.7e9 < data["time_s"][0] < 2.2e9
    assert np.diff(data["time_s"][:40]) == pytest.approx(0.004, abs=1e-6)  # recv_ns 4 ms apart
    expected_seqs = [s for s in range(120) if not 50 <= s < 60]
    assert data["seq"].dtype == np.uint64 and list(data["seq"]) == expected_seqs
    assert data["state"].dtype == np.uint8 and data["j3.angle_deg"].dtype == np.float64
    k = SCHEMA.index("j3.angle_deg")
    np.testing.assert_array_equal(data["j3.angle_deg"], np.array(expected_seqs) + k / 64.0)
    k = SCHEMA.index("ipoc")
    assert int(data["ipoc"][-1]) == (119 * 7919 + k) % (1 << 64)
    one = read_trace(sorted(trace_dir.glob("trace-*.csv"))[0])
    assert list(one["seq"]) == list(range(len(one["seq"])))


def test_trace_info_reports_segments_duration_and_gaps(trace_dir):
    info = trace_info(trace_dir)
    assert info["records"] == 110 and len(info["segments"]) >= 2
    assert info["gaps"] == [{"after_seq": 49, "missing": 10}] and info["missing_records"] == 10
    assert info["duration_s"] == pytest.approx(119 * 0.004)
    assert info["sequence_restarts"] == 0 and info["partial_rows"] == 0
    assert all(s["closed"] and s["has_sidecar"] for s in info["segments"])
    assert info["segments"][0]["first_seq"] == 0 and info["segments"][-1]["last_seq"] == 119


def test_partial_last_row_is_skipped_counted_and_repaired(trace_dir):
    last = sorted(trace_dir.glob("trace-*.csv"))[-1]
    with open(last, "ab") as handle:
        handle.write(b"120,5,1000,20")  # what a kill in the middle of a write could leave
    assert trace_info(trace_dir)["partial_rows"] == 1
    assert len(read_trace(trace_dir)["seq"]) == 110
    size_before = last.stat().st_size
    assert repair_partial_rows(trace_dir) == [last]
    assert last.stat().st_size == size_before - len(b"120,5,1000,20")
    assert last.read_bytes().endswith(b"\n") and trace_info(trace_dir)["partial_rows"] == 0


def test_read_without_sidecar_infers_types(trace_dir):
    for sidecar in trace_dir.glob("*.json"):
        sidecar.unlink()
    data = read_trace(trace_dir)
    assert data["seq"].dtype == np.int64 and data["aipos.a1_deg"].dtype == np.float64
    assert len(data["seq"]) == 110


def test_errors_name_the_path(tmp_path):
    with pytest.raises(TraceReadError, match="no trace-"):
        read_trace(tmp_path)
    with pytest.raises(TraceReadError, match="not a directory"):
        trace_info(tmp_path / "missing")
    bad = tmp_path / "trace-x.csv"
    bad.write_text("seq,x_deg\n1,abc\n")
    with pytest.raises(TraceReadError, match="column 'x_deg'"):
        read_trace(bad)


def test_cli_entry_points(trace_dir, capsys):
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    assert run(parser.parse_args([str(trace_dir), "--json"])) == 0
    assert json.loads(capsys.readouterr().out)["missing_records"] == 10
    assert run(parser.parse_args([str(trace_dir)])) == 0
    out = capsys.readouterr().out
    assert "110 records" in out and "gap after seq 49: 10 missing" in out
    assert run(parser.parse_args([str(trace_dir / "nope")])) == 2
