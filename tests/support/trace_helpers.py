"""Shared helpers for the trace tests: records whose every field is derived from their seq."""

from __future__ import annotations

import csv
import time
from pathlib import Path

from gateway.config import TraceConfig
from gateway.trace.ring import TraceRing
from gateway.trace.schema import TraceSchema, cycle_schema

SCHEMA: TraceSchema = cycle_schema([1, 2, 3])
ARMED, FAULT = 1, 4
_INT_RANGE = {"B": 256, "H": 1 << 16, "I": 1 << 32, "Q": 1 << 64, "b": 128, "h": 1 << 15, "i": 1 << 31, "q": 1 << 62}


def make_record(seq: int, state: int = ARMED, schema: TraceSchema = SCHEMA, recv_ns: int | None = None) -> list:
    """A record in which each field is a distinct function of seq, so any torn copy is detectable."""
    values: list = []
    for k, item in enumerate(schema.fields):
        if item.name == "seq":
            values.append(seq)
        elif item.name == "state":
            values.append(state)
        elif item.name == "recv_ns" and recv_ns is not None:
            values.append(recv_ns)
        elif item.is_float:
            values.append(seq + k / 64.0)  # exact in binary: round trips through repr
        else:
            values.append((seq * 7919 + k) % _INT_RANGE[item.code])
    return values


def check_record(record, schema: TraceSchema = SCHEMA) -> int:
    """Assert a record is exactly what make_record(seq) gave (ignoring state/recv_ns); return its seq."""
    seq = int(record[schema.index("seq")])
    expected = make_record(
        seq, int(record[schema.index("state")]), schema, recv_ns=int(record[schema.index("recv_ns")])
    )
    assert list(record) == expected, f"record seq {seq} is corrupted"
    return seq


def config(directory: Path, **overrides) -> TraceConfig:
    values = {
        "enabled": True,
        "dir": str(directory),
        "flush_ms": 50.0,
        "segment_s": 600.0,
        "segment_mb": 256.0,
        "flight_recorder_s": 1.0,
    }
    values.update(overrides)
    return TraceConfig(**values)


def read_csv_strict(path: Path) -> list[list[str]]:
    """Rows of a CSV (header first); asserts it ends with a newline and every row is complete."""
    data = path.read_bytes()
    assert data.endswith(b"\n"), f"{path.name} ends with a partial line"
    with open(path, newline="") as handle:
        rows = list(csv.reader(handle))
    width = len(rows[0])
    bad = [k for k, row in enumerate(rows) if len(row) != width]
    assert not bad, f"{path.name}: rows {bad[:5]} have the wrong number of cells"
    return rows


def produce(ring_name: str, stop, period_s: float, limit: int = 1 << 62) -> None:
    """Child process: push paced records (recv_ns = now) until stop is set or `limit` records."""
    ring = TraceRing.attach(ring_name)
    next_ns = time.monotonic_ns()
    period_ns = int(period_s * 1e9)
    seq = 0
    try:
        while not stop.is_set() and seq < limit:
            ring.push(*make_record(seq, recv_ns=time.monotonic_ns()))
            seq += 1
            next_ns += period_ns
            delay = next_ns - time.monotonic_ns()
            if delay > 0:
                time.sleep(delay / 1e9)
    finally:
        ring.close()


class FakeClock:
    """A monotonic clock the test advances by hand (ns)."""

    def __init__(self) -> None:
        self.now_ns = 1_000_000_000

    def __call__(self) -> int:
        return self.now_ns

    def advance_ms(self, ms: float) -> None:
        self.now_ns += int(ms * 1e6)


HEADER = ["time_s", *SCHEMA.names]  # the writer puts a wall-clock seconds column first


def segment_seqs(path: Path) -> list[int]:
    """Seqs of a segment/dump, checking header, every record's content and the time column."""
    import json

    rows = read_csv_strict(path)
    assert rows[0] == HEADER, f"{path.name}: unexpected header"
    anchor = json.loads(path.with_suffix(".json").read_text())["clock_anchor"]
    offset_ns = anchor["wall_time_ns"] - anchor["monotonic_ns"]
    recv = SCHEMA.index("recv_ns")
    seqs = []
    for row in rows[1:]:
        values = [float(c) if f.is_float else int(c) for c, f in zip(row[1:], SCHEMA.fields)]
        assert float(row[0]) == (values[recv] + offset_ns) / 1e9
        seqs.append(check_record(values))
    return seqs
