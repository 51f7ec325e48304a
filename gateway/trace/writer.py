"""The trace writer: drains the shared-memory ring into CSV segments with JSON sidecars.

Meant to run in its own process (`run_writer`), so CSV formatting and disk I/O never hold the
loop's GIL. `TraceWriter` is the same machinery for use in-process (tests, tools).

Guarantees and how they are kept:
- One row per record, one header row of field names first (units are name suffixes and in the
  sidecar), so every segment opens in pandas, PlotJuggler and Excel as it is. A `time_s`
  column (wall-clock seconds of recv_ns, from the segment's clock anchor) comes first: the
  time axis those tools expect.
- Rows are formatted into one buffer and written with os.write only as whole rows, at least
  every `flush_ms` while records arrive; nothing else buffers them, so a SIGKILL of the writer
  loses only the rows drained since the last flush. Records still in the ring survive it: the
  ring belongs to the loop, and the next writer resumes from the published read index.
- A new segment appears under its final name only with its header complete (written to a hidden
  temporary file, then renamed), and its sidecar is written before that (atomically, by rename).
- Partial last line: a short write (disk full, file size limit) is cut back to the last whole
  row with ftruncate and counted. The one case no user-space code can exclude is a SIGKILL that
  lands inside a write() spanning several pages: Linux may stop such a write at a page boundary.
  The window is microseconds per flush; `repair_partial_rows` (run by every writer start) trims
  such a line, and the readers in gateway.trace.read skip it.
- fsync of segment, sidecar and directory at rotation and at stop.
- Disk full / unwritable: errors are counted, rows of a failed flush are dropped and counted
  (`records_lost`), the ring keeps being drained (so the loop never waits and never sees the
  problem), and opening/writing is retried every `retry_s`. Nothing raises out of `poll`.
- Flight recorder: the last `flight_recorder_s` of records stay in memory; on the first FAULT
  record after a non-FAULT one they are dumped to `flight-<UTC time>.csv` plus sidecar.
- Retention (`[trace] keep_gb` / `keep_days`, gateway.trace.retention): whole segments with their
  sidecars are deleted oldest first, never the active one, at start and after each rotation (never
  per flush); counted (`segments_pruned`, `bytes_pruned`, `prune_errors`), one log line a pass.

Why one module past 500 lines: every guarantee above is a property of one write path (buffer,
segment, sidecar, repair, flight recorder); split, the invariants between them would cross
module boundaries.
"""

from __future__ import annotations

from gateway.ipc.stop_flag import StopFlag  # noqa: F401  (re-exported: part of this module's API)

import collections
import json
import logging
import math
import os
import signal
import time
from dataclasses import asdict, is_dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Mapping, Sequence

from gateway import __version__
from gateway.trace.catalog import FLIGHT_PREFIX, SEGMENT_PREFIX  # noqa: F401  (re-exported)
from gateway.trace.retention import Retention
from gateway.trace.ring import TraceRing
from gateway.trace.schema import TraceSchema, as_schema

if TYPE_CHECKING:  # the writer process needs only the values, not the config loader
    from gateway.config import TraceConfig

FORMAT_NAME = "hil-gateway cycle trace"
FORMAT_VERSION = 1
BYTES_PER_MB = 1_000_000
TIME_SOURCE = "recv_ns"
TIME_FIELD = {
    "name": "time_s",
    "code": "d",
    "type": "f64",
    "unit": "s",
    "description": "wall-clock time of recv_ns, UTC seconds since 1970, from the sidecar's "
    "clock_anchor (written by the trace writer, not part of the record)",
}


def utc_stamp(wall_ns: int) -> str:
    """Sortable UTC label with milliseconds, e.g. 20261213T074500.123Z."""
    seconds, rest = divmod(wall_ns, 1_000_000_000)
    return time.strftime("%Y%m%dT%H%M%S", time.gmtime(seconds)) + f".{rest // 1_000_000:03d}Z"


def clock_anchor() -> dict[str, Any]:
    """time.monotonic_ns() and time.time_ns() taken together (the pair brackets the wall read)."""
    before = time.monotonic_ns()
    wall = time.time_ns()
    after = time.monotonic_ns()
    return {
        "monotonic_ns": (before + after) // 2,
        "wall_time_ns": wall,
        "uncertainty_ns": after - before,
        "wall_time_utc": utc_stamp(wall),
    }


def _fsync_dir(directory: Path) -> None:
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        written = os.write(fd, view)
        view = view[written:]


def write_json_atomic(path: Path, document: Mapping[str, Any], sync: bool = True) -> None:
    """Replace `path` by a complete JSON document (tmp file + rename: never a half file)."""
    tmp = path.with_name("." + path.name + ".tmp")
    data = (json.dumps(document, indent=2) + "\n").encode("utf-8")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    try:
        _write_all(fd, data)
        if sync:
            os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)


def repair_partial_rows(directory: str | Path) -> list[Path]:
    """Trim a trailing partial line from trace/flight CSVs, drop stale temp files; returns what changed."""
    directory = Path(directory)
    changed: list[Path] = []
    if not directory.is_dir():
        return changed
    for path in sorted(directory.iterdir()):
        name = path.name
        try:
            if name.startswith(".") and name.endswith(".tmp"):
                path.unlink()
                changed.append(path)
                continue
            if not (name.endswith(".csv") and (name.startswith(SEGMENT_PREFIX) or name.startswith(FLIGHT_PREFIX))):
                continue
            size = path.stat().st_size
            if size == 0:
                continue
            with open(path, "rb+") as handle:
                tail_start = max(0, size - 65536)
                handle.seek(tail_start)
                tail = handle.read()
                if tail.endswith(b"\n"):
                    continue
                cut = tail.rfind(b"\n")
                while cut < 0 and tail_start > 0:  # a line longer than the window: search further back
                    tail_start = max(0, tail_start - 65536)
                    handle.seek(tail_start)
                    cut = handle.read(65536).rfind(b"\n")
                handle.truncate(tail_start + cut + 1 if cut >= 0 else 0)
            changed.append(path)
        except OSError:
            continue  # a file we cannot fix stays as it is; the readers skip a partial last row
    return changed


class _Segment:
    """An open CSV segment: its fd and what its sidecar reports."""

    def __init__(
        self, path: Path, fd: int, opened_ns: int, anchor: dict[str, Any], dropped_at_open: int, header_bytes: int
    ) -> None:
        self.path = path
        self.sidecar = path.with_suffix(".json")
        self.fd = fd
        self.opened_ns = opened_ns
        self.anchor = anchor
        self.dropped_at_open = dropped_at_open
        self.bytes = header_bytes
        self.records = 0
        self.records_lost = 0
        self.write_errors = 0
        self.first_seq: int | None = None
        self.last_seq: int | None = None
        self.first_time_s: float | None = None  # wall-clock UTC seconds of the first/last record
        self.last_time_s: float | None = None


class TraceWriter:
    """Drains a TraceRing to CSV segments; call `poll()` regularly and `close()` at the end.

    `cycle_ms` sizes the flight recorder; `fault_state_code` (the state field's FAULT value)
    enables it. `clock_ns` is the monotonic clock for flush and rotation deadlines. `log` gets
    the one line of each retention pass (default: the `hilgw.trace` logger at INFO).
    """

    def __init__(
        self,
        ring: TraceRing,
        config: TraceConfig,
        sidecar_meta: Mapping[str, Any] | None = None,
        *,
        directory: str | Path | None = None,
        cycle_ms: float = 4.0,
        fault_state_code: int | None = None,
        state_field: str = "state",
        seq_field: str = "seq",
        time_column: bool = True,
        retry_s: float = 1.0,
        max_batch: int = 8192,
        clock_ns: Callable[[], int] = time.monotonic_ns,
        log: Callable[[str], None] | None = None,
    ) -> None:
        if cycle_ms <= 0:
            raise ValueError(f"cycle_ms = {cycle_ms!r}: expected a cycle time > 0 ms")
        self.ring = ring
        self.schema: TraceSchema = ring.schema
        self.config = config
        self.meta = dict(sidecar_meta or {})
        self.directory = Path(directory if directory is not None else config.dir)
        self._clock = clock_ns
        self._flush_ns = int(config.flush_ms * 1e6)
        self._segment_ns = int(config.segment_s * 1e9)
        self._segment_bytes = int(config.segment_mb * BYTES_PER_MB)
        self._retry_ns = int(retry_s * 1e9)
        self._max_batch = max_batch
        self._row_format = self.schema.csv_row_format()
        names = self.schema.names
        # A wall-clock seconds column first, computed from recv_ns with the segment's anchor:
        # the time axis PlotJuggler and Excel want (monotonic ns mean nothing to them).
        self._time_index = names.index(TIME_SOURCE) if time_column and TIME_SOURCE in names else None
        if self._time_index is not None and TIME_FIELD["name"] in names:
            raise ValueError(
                f"schema field {TIME_FIELD['name']!r} collides with the writer's time column "
                "(rename it or pass time_column=False)"
            )
        self._fields = [item.to_dict() for item in self.schema.fields]
        header = self.schema.csv_header()
        if self._time_index is not None:
            self._fields.insert(0, TIME_FIELD)
            header = TIME_FIELD["name"] + "," + header
        self._header = header.encode("ascii")
        self._anchor = clock_anchor()  # used for the rows of the next segment to open
        self._seq_index = names.index(seq_field) if seq_field in names else None
        self._recv_index = names.index(TIME_SOURCE) if TIME_SOURCE in names else None
        self._state_index = names.index(state_field) if state_field in names else None
        if fault_state_code is not None and self._state_index is None:
            raise ValueError(f"fault_state_code given but the schema has no field {state_field!r}")
        self._fault_code = fault_state_code
        self._last_state: int | None = None
        flight_records = math.ceil(config.flight_recorder_s * 1000.0 / cycle_ms) if fault_state_code is not None else 0
        self._flight: collections.deque[tuple] | None = (
            collections.deque(maxlen=flight_records) if flight_records > 0 else None
        )
        self.cycle_ms = cycle_ms

        self._pending: list[str] = []
        self._pending_first_seq: int | None = None
        self._pending_last_seq: int | None = None
        self._pending_first_time_s: float | None = None
        self._pending_last_time_s: float | None = None
        self._last_flush_ns = clock_ns()
        self._segment: _Segment | None = None
        self._next_open_ns = 0
        self._next_write_ns = 0
        self._segment_counter = 0
        # Ring drops are attributed to the segment during (or before) which they happened.
        self._dropped_mark = ring.dropped
        self._closed = False
        # Totals over the writer's life.
        self.records_drained = 0
        self.records_written = 0
        self.records_lost = 0
        self.write_errors = 0
        self.last_error: str | None = None
        self.segments: list[str] = []
        self.flight_dumps: list[str] = []
        self.segments_pruned = 0
        self.bytes_pruned = 0
        self.prune_errors = 0
        self.last_prune: dict[str, Any] | None = None
        self._log = log if log is not None else logging.getLogger("hilgw.trace").info
        self._retention = Retention(
            self.directory, getattr(config, "keep_gb", None), getattr(config, "keep_days", None)
        )
        repair_partial_rows(self.directory)
        self.prune("start")

    # -- the regular work -----------------------------------------------------------------------

    def poll(self) -> int:
        """Drain what the ring holds, flush if due, rotate if due. Returns records drained. Never raises OSError."""
        drained = 0
        while True:
            records = self.ring.drain(self._max_batch)
            if not records:
                break
            drained += len(records)
            self._take(records)
            if len(records) < self._max_batch:
                break
        now = self._clock()
        if self._pending and now - self._last_flush_ns >= self._flush_ns:
            self.flush()
        if self._segment is not None and (
            now - self._segment.opened_ns >= self._segment_ns or self._segment.bytes >= self._segment_bytes
        ):
            self.rotate()
        self._publish()
        return drained

    def _take(self, records: list[tuple]) -> None:
        self.records_drained += len(records)
        if self._seq_index is not None:
            if self._pending_first_seq is None:
                self._pending_first_seq = records[0][self._seq_index]
            self._pending_last_seq = records[-1][self._seq_index]
        if self._recv_index is not None:  # the time_s values of the first and last row
            offset_ns = self._anchor["wall_time_ns"] - self._anchor["monotonic_ns"]
            if self._pending_first_time_s is None:
                self._pending_first_time_s = (records[0][self._recv_index] + offset_ns) / 1e9
            self._pending_last_time_s = (records[-1][self._recv_index] + offset_ns) / 1e9
        self._pending.extend(self._format_rows(records, self._anchor))
        if self._flight is None or self._state_index is None or self._fault_code is None:
            if self._flight is not None:
                self._flight.extend(records)
            return
        state_index, fault, flight = self._state_index, self._fault_code, self._flight
        last = self._last_state
        for record in records:
            state = record[state_index]
            flight.append(record)
            if state == fault and last is not None and last != fault:
                self._dump_flight(record)
            last = state
        self._last_state = last

    def _format_rows(self, records: Sequence[tuple], anchor: Mapping[str, int]) -> list[str]:
        fmt = self._row_format
        k = self._time_index
        if k is None:
            return [fmt % record for record in records]
        offset_ns = anchor["wall_time_ns"] - anchor["monotonic_ns"]
        return [f"{(record[k] + offset_ns) / 1e9!r}," + fmt % record for record in records]

    def flush(self) -> None:
        """Write the pending rows (whole rows, one write) to the current segment."""
        self._last_flush_ns = self._clock()
        if not self._pending:
            return
        rows = self._pending
        first_seq, last_seq = self._pending_first_seq, self._pending_last_seq
        first_time_s, last_time_s = self._pending_first_time_s, self._pending_last_time_s
        self._pending = []
        self._pending_first_seq = self._pending_last_seq = None
        self._pending_first_time_s = self._pending_last_time_s = None
        now = self._last_flush_ns
        if self._segment is None and not self._open_segment(now):
            self.records_lost += len(rows)
            return
        segment = self._segment
        assert segment is not None
        if now < self._next_write_ns:  # backing off after an error: drop, keep the loop's ring moving
            self.records_lost += len(rows)
            segment.records_lost += len(rows)
            return
        data = "".join(rows).encode("ascii")
        try:
            _write_all(segment.fd, data)
        except OSError as exc:
            self._write_failed(segment, exc, len(rows), now)
            return
        try:
            removed = os.fstat(segment.fd).st_nlink == 0
        except OSError:
            removed = False
        if removed:  # someone deleted the segment (or its directory): these rows went nowhere
            self._error(f"writing {segment.path}", OSError(0, "the segment file was removed; starting a new one"))
            self.records_lost += len(rows)
            self._segment = None
            os.close(segment.fd)  # no sidecar update: there is no segment left to describe
            return
        segment.bytes += len(data)
        segment.records += len(rows)
        self.records_written += len(rows)
        if first_seq is not None:
            if segment.first_seq is None:
                segment.first_seq = first_seq
            segment.last_seq = last_seq
        if first_time_s is not None:
            if segment.first_time_s is None:
                segment.first_time_s = first_time_s
            segment.last_time_s = last_time_s

    def _write_failed(self, segment: _Segment, exc: OSError, rows: int, now: int) -> None:
        self._error(f"writing {segment.path}", exc)
        segment.write_errors += 1
        segment.records_lost += rows
        self.records_lost += rows
        self._next_write_ns = now + self._retry_ns
        try:  # cut a short write back to the last whole row so the file still opens as it is
            os.ftruncate(segment.fd, segment.bytes)
        except OSError as trunc_exc:
            self._error(f"truncating {segment.path} to {segment.bytes} bytes", trunc_exc)

    def _error(self, what: str, exc: OSError) -> None:
        self.write_errors += 1
        self.last_error = f"{what}: {exc.strerror or exc}"

    # -- segments -------------------------------------------------------------------------------

    def _new_path(self, prefix: str, wall_ns: int) -> Path:
        self._segment_counter += 1
        return self.directory / f"{prefix}{utc_stamp(wall_ns)}-{self._segment_counter:04d}.csv"

    def _open_segment(self, now: int) -> bool:
        if now < self._next_open_ns:
            return False
        anchor = self._anchor  # the one the pending rows' time column was computed with
        path = self._new_path(SEGMENT_PREFIX, time.time_ns())
        tmp = path.with_name("." + path.name + ".tmp")
        fd = -1
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            # O_APPEND: after a failed write is cut back with ftruncate, the next one lands at the end.
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_APPEND, 0o644)
            _write_all(fd, self._header)
            segment = _Segment(path, fd, now, anchor, self._dropped_mark, len(self._header))
            write_json_atomic(segment.sidecar, self._sidecar(segment, closed=False))
            os.replace(tmp, path)
        except OSError as exc:
            self._error(f"opening a segment in {self.directory}", exc)
            self._next_open_ns = now + self._retry_ns
            if fd >= 0:
                os.close(fd)
                try:
                    tmp.unlink()
                except OSError:
                    pass
            return False
        self._segment = segment
        self._next_write_ns = 0
        self.segments.append(str(path))
        return True

    def _close_segment(self) -> None:
        segment = self._segment
        if segment is None:
            return
        self._segment = None
        self._dropped_mark = self.ring.dropped  # later drops belong to the next segment
        self._anchor = clock_anchor()  # fresh for the next segment: wall time may have been slewed
        try:
            os.fsync(segment.fd)
        except OSError as exc:
            self._error(f"fsync of {segment.path}", exc)
        try:
            os.close(segment.fd)
        except OSError as exc:
            self._error(f"closing {segment.path}", exc)
        try:
            write_json_atomic(segment.sidecar, self._sidecar(segment, closed=True))
            _fsync_dir(self.directory)
        except OSError as exc:
            self._error(f"writing {segment.sidecar}", exc)

    def rotate(self) -> None:
        """Flush, fsync and close the current segment (the next flush opens a new one), then prune."""
        self.flush()
        self._close_segment()
        self.prune("rotation")

    def prune(self, reason: str = "request") -> None:
        """One retention pass (nothing without keep_gb/keep_days); counts, logs one line, never raises."""
        if not self._retention.enabled:
            return
        active = self._segment.path if self._segment is not None else None
        try:
            result = self._retention.prune(active)
        except Exception as exc:  # noqa: BLE001  the writer must keep draining whatever retention hits
            self.prune_errors += 1
            self.last_error = f"trace retention: {exc!r}"
            self._log(f"trace retention at {reason} failed: {exc!r}")
            return
        self.segments_pruned += result.segments_pruned
        self.bytes_pruned += result.bytes_pruned
        self.prune_errors += result.errors
        if result.last_error:
            self.last_error = f"trace retention: {result.last_error}"
        self.last_prune = {
            "reason": reason,
            "segments_pruned": result.segments_pruned,
            "bytes_pruned": result.bytes_pruned,
            "errors": result.errors,
            "kept_segments": result.kept_segments,
            "kept_bytes": result.kept_bytes,
            "elapsed_s": round(result.elapsed_s, 6),
        }
        self._log(result.summary(reason, self._retention.keep_gb, self._retention.keep_days))

    def close(self) -> None:
        """Drain everything left, flush, fsync, final sidecar."""
        if self._closed:
            return
        while self.ring.available() > 0:
            records = self.ring.drain(self._max_batch)
            if not records:
                break
            self._take(records)
        self.flush()
        self._close_segment()
        self._closed = True
        self._publish()

    # -- sidecars ------------------------------------------------------------------------------

    def _sidecar(self, segment: _Segment, closed: bool, kind: str = "segment") -> dict[str, Any]:
        dropped = self.ring.dropped
        return {
            "format": FORMAT_NAME,
            "format_version": FORMAT_VERSION,
            "kind": kind,
            "file": segment.path.name,
            "software_version": __version__,
            "meta": self.meta,
            "trace_config": asdict(self.config) if is_dataclass(self.config) else dict(vars(self.config)),
            "cycle_ms": self.cycle_ms,
            "clock_anchor": segment.anchor,
            "closed": closed,
            "closed_wall_utc": utc_stamp(time.time_ns()) if closed else None,
            "records": segment.records,
            "first_seq": segment.first_seq,
            "last_seq": segment.last_seq,
            "first_time_s": segment.first_time_s,
            "last_time_s": segment.last_time_s,
            "bytes": segment.bytes,
            "records_lost_to_write_errors": segment.records_lost,
            "write_errors": segment.write_errors,
            "ring": {
                "name": self.ring.name,
                "capacity": self.ring.capacity,
                "dropped_total": dropped,
                "dropped_at_open": segment.dropped_at_open,
                "dropped_during_segment": dropped - segment.dropped_at_open,
            },
            "time_column": TIME_FIELD["name"] if self._time_index is not None else None,
            "fields": self._fields,
        }

    # -- flight recorder ----------------------------------------------------------------------

    def _dump_flight(self, trigger: tuple) -> None:
        assert self._flight is not None
        records = list(self._flight)
        anchor = self._anchor
        path = self._new_path(FLIGHT_PREFIX, time.time_ns())
        segment = _Segment(path, -1, self._clock(), anchor, self.ring.dropped, len(self._header))
        segment.records = len(records)
        if self._seq_index is not None:
            segment.first_seq, segment.last_seq = records[0][self._seq_index], records[-1][self._seq_index]
        if self._recv_index is not None:
            offset_ns = anchor["wall_time_ns"] - anchor["monotonic_ns"]
            segment.first_time_s = (records[0][self._recv_index] + offset_ns) / 1e9
            segment.last_time_s = (records[-1][self._recv_index] + offset_ns) / 1e9
        data = self._header + "".join(self._format_rows(records, anchor)).encode("ascii")
        segment.bytes = len(data)
        tmp = path.with_name("." + path.name + ".tmp")
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
            try:
                _write_all(fd, data)
                os.fsync(fd)
            finally:
                os.close(fd)
            os.replace(tmp, path)  # appears complete or not at all
            sidecar = self._sidecar(segment, closed=True, kind="flight")
            sidecar["trigger"] = {
                "seq": trigger[self._seq_index] if self._seq_index is not None else None,
                "state": self._fault_code,
            }
            write_json_atomic(segment.sidecar, sidecar)
            _fsync_dir(self.directory)
        except OSError as exc:
            self._error(f"writing flight recorder dump {path}", exc)
            try:
                tmp.unlink()
            except OSError:
                pass
            return
        self.flight_dumps.append(str(path))

    # -- status -------------------------------------------------------------------------------

    def _publish(self) -> None:
        self.ring.publish_consumer_stats(
            records_written=self.records_written,
            records_lost=self.records_lost,
            write_errors=self.write_errors,
            flight_dumps=len(self.flight_dumps),
            segments_pruned=self.segments_pruned,
            bytes_pruned=self.bytes_pruned,
            prune_errors=self.prune_errors,
            heartbeat_ns=time.monotonic_ns(),
        )

    def status(self) -> dict[str, Any]:
        """What the writer did so far (for the gateway's status and the sidecar)."""
        return {
            "directory": str(self.directory),
            "segment": str(self._segment.path) if self._segment else None,
            "segments": len(self.segments),
            "records_drained": self.records_drained,
            "records_written": self.records_written,
            "records_pending": len(self._pending),
            "records_lost": self.records_lost,
            "write_errors": self.write_errors,
            "last_error": self.last_error,
            "writing": self._segment is not None and self._clock() >= self._next_write_ns,
            "ring": self.ring.counters(),
            "flight_dumps": list(self.flight_dumps),
            "segments_pruned": self.segments_pruned,
            "bytes_pruned": self.bytes_pruned,
            "prune_errors": self.prune_errors,
            "last_prune": self.last_prune,
            "closed": self._closed,
        }


def run_writer(
    ring_name: str,
    schema_json_or_fields: str | TraceSchema | Sequence[Any] | None,
    trace_config: TraceConfig,
    sidecar_meta: Mapping[str, Any] | None,
    stop_event: Any,
    *,
    directory: str | Path | None = None,
    cycle_ms: float = 4.0,
    fault_state_code: int | None = None,
    poll_s: float | None = None,
) -> dict[str, Any]:
    """Writer process main: attach the ring, drain it until `stop_event.is_set()` or SIGTERM.

    `stop_event` is anything with `is_set()`; only that is called (never `wait()`, see StopFlag,
    the recommended kind).

    `schema_json_or_fields`, when given, must equal the ring's own schema (a guard against
    attaching the wrong ring). Returns the final status. Ignores SIGINT (the supervisor stops it
    through `stop_event` after the loop, so a Ctrl-C does not cut the trace before the loop ends).
    """
    ring = TraceRing.attach(ring_name)
    try:
        if schema_json_or_fields is not None and as_schema(schema_json_or_fields) != ring.schema:
            raise ValueError(f"trace ring {ring_name!r} holds a different schema than the writer was given")
        terminated = []
        try:
            signal.signal(signal.SIGINT, signal.SIG_IGN)
            signal.signal(signal.SIGTERM, lambda *_: terminated.append(True))
            from gateway.ops.procutil import die_with_parent, drop_capabilities

            die_with_parent(signal.SIGTERM)  # a SIGKILLed supervisor still gets its trace flushed
            drop_capabilities()  # its own process: it writes files, it needs none of the loop's
        except ValueError:
            pass  # not the main thread (in-process use): the stop event is enough
        writer = TraceWriter(
            ring,
            trace_config,
            sidecar_meta,
            directory=directory,
            cycle_ms=cycle_ms,
            fault_state_code=fault_state_code,
            log=lambda line: print(f"hilgw: {line}", flush=True),  # the supervisor's stdout (journal)
        )
        # Poll a few times per flush interval: records reach the disk within flush_ms + poll_s.
        interval = poll_s if poll_s is not None else min(trace_config.flush_ms / 5000.0, 0.02)
        try:
            while not terminated and not stop_event.is_set():
                writer.poll()
                time.sleep(interval)
        finally:
            writer.close()
        return writer.status()
    finally:
        ring.close()


def start_writer_process(
    ring: TraceRing,
    trace_config: TraceConfig,
    sidecar_meta: Mapping[str, Any] | None,
    *,
    directory: str | Path | None = None,
    cycle_ms: float = 4.0,
    fault_state_code: int | None = None,
    start_method: str = "spawn",
) -> tuple[Any, StopFlag]:
    """Start `run_writer` on `ring` in a new process; returns (process, stop flag).

    Stop it with `flag.set()` then `process.join()` (or SIGTERM): it drains, flushes, fsyncs.
    `spawn` (default) starts a clean interpreter that inherits no threads or locks of the caller.
    """
    import multiprocessing

    context = multiprocessing.get_context(start_method)
    flag = StopFlag(context)
    process = context.Process(
        target=run_writer,
        name="hilgw-trace-writer",
        daemon=False,
        args=(ring.name, ring.schema.to_json(), trace_config, dict(sidecar_meta or {}), flag),
        kwargs={
            "directory": None if directory is None else str(directory),
            "cycle_ms": cycle_ms,
            "fault_state_code": fault_state_code,
        },
    )
    process.start()
    return process, flag
