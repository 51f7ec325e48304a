"""Read trace CSV segments back: columns as numpy arrays, and a summary of a trace directory.

Pure stdlib csv + numpy, so it runs wherever the gateway does. A row with the wrong number of
cells (a partial last line, see gateway.trace.writer) is skipped and counted, never guessed at.
`add_arguments`/`run` implement `hilgw trace info DIR --scan` (every row read: partial rows and
every gap in the sequence); the fast `hilgw trace info` reads only the sidecars (gateway.trace.info).
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from gateway.trace.catalog import FLIGHT_PREFIX, SEGMENT_PREFIX, TIME_COLUMN, read_sidecar, ring_drops
from gateway.trace.schema import NUMPY_DTYPES


class TraceReadError(ValueError):
    """A trace file or directory cannot be read; the message names it."""


def segment_files(directory: str | Path, prefix: str = SEGMENT_PREFIX) -> list[Path]:
    """The CSV segments in a directory, oldest first (names sort by time)."""
    directory = Path(directory)
    if not directory.is_dir():
        raise TraceReadError(f"{directory}: not a directory")
    return sorted(p for p in directory.iterdir() if p.name.startswith(prefix) and p.suffix == ".csv")


def _read_rows(path: Path) -> tuple[list[str], list[list[str]], int]:
    try:
        with open(path, newline="", encoding="ascii") as handle:
            reader = csv.reader(handle)
            header = next(reader, None)
            if not header:
                raise TraceReadError(f"{path}: no header row")
            width = len(header)
            rows, partial = [], 0
            for row in reader:
                if len(row) == width:
                    rows.append(row)
                elif row:
                    partial += 1
    except (OSError, UnicodeDecodeError) as exc:
        raise TraceReadError(f"{path}: cannot read: {exc}") from exc
    return header, rows, partial


def _dtypes(header: list[str], sidecar: dict[str, Any] | None) -> dict[str, str]:
    if not sidecar:
        return {}
    codes = {f.get("name"): f.get("code") for f in sidecar.get("fields", [])}
    return {name: NUMPY_DTYPES[codes[name]] for name in header if codes.get(name) in NUMPY_DTYPES}


def _column(values: tuple[str, ...] | list[str], dtype: str | None, name: str, path: Path) -> np.ndarray:
    text = np.asarray(values, dtype=str)
    try:
        if dtype is not None:
            return text.astype(dtype)
        try:
            return text.astype(np.int64)
        except (ValueError, OverflowError):
            return text.astype(np.float64)
    except (ValueError, OverflowError) as exc:
        raise TraceReadError(f"{path}: column {name!r} is not numeric ({exc})") from exc


def _row_times_s(chunk: dict[str, np.ndarray], sidecar: dict[str, Any] | None, file: Path) -> np.ndarray:
    """Wall-clock UTC seconds of each row: the time_s column, else recv_ns with the clock anchor."""
    if TIME_COLUMN in chunk:
        return chunk[TIME_COLUMN].astype(np.float64)
    anchor = (sidecar or {}).get("clock_anchor") or {}
    if "recv_ns" in chunk and "wall_time_ns" in anchor and "monotonic_ns" in anchor:
        offset_ns = int(anchor["wall_time_ns"]) - int(anchor["monotonic_ns"])
        return (chunk["recv_ns"].astype(np.int64) + offset_ns) / 1e9
    raise TraceReadError(f"{file}: rows cannot be selected by time (no time_s column, no recv_ns with a clock anchor)")


def read_trace(
    path: str | Path,
    prefix: str = SEGMENT_PREFIX,
    *,
    files: Sequence[Path] | None = None,
    between_s: tuple[float, float] | None = None,
) -> dict[str, np.ndarray]:
    """All rows of one CSV file, or of every segment in a directory in time order, as columns.

    Column types come from the sidecar when there is one (u64 stays uint64), else int64 where
    every cell is an integer, float64 otherwise. All files must share one header. `files`: read
    only these (e.g. chosen by gateway.trace.window); `between_s` = (from, to) UTC seconds keeps
    the rows whose time lies inside, bounds included.
    """
    path = Path(path)
    if files is None:
        files = [path] if path.is_file() else segment_files(path, prefix)
    if not files:
        raise TraceReadError(f"{path}: no {prefix}*.csv segments")
    header: list[str] | None = None
    dtypes: dict[str, str] = {}
    chunks: list[dict[str, np.ndarray]] = []
    for file in files:
        file_header, rows, _ = _read_rows(file)
        sidecar = read_sidecar(file) if header is None or between_s is not None else None
        if header is None:
            header = file_header
            dtypes = _dtypes(header, sidecar)
        elif file_header != header:
            raise TraceReadError(f"{file}: header differs from {files[0].name}'s (a different schema)")
        if rows:
            columns = list(zip(*rows))
            chunk = {name: _column(columns[k], dtypes.get(name), name, file) for k, name in enumerate(header)}
            if between_s is not None:
                times = _row_times_s(chunk, sidecar, file)
                keep = (times >= between_s[0]) & (times <= between_s[1])
                chunk = {name: values[keep] for name, values in chunk.items()}
            chunks.append(chunk)
    assert header is not None
    if not chunks:
        return {name: np.zeros(0, dtype=dtypes.get(name, "float64")) for name in header}
    return {name: np.concatenate([chunk[name] for chunk in chunks]) for name in header}


def _segment_summary(path: Path) -> tuple[dict[str, Any], np.ndarray | None]:
    header, rows, partial = _read_rows(path)
    sidecar = read_sidecar(path)
    seq = recv = None
    if rows and "seq" in header:
        seq = np.array([int(r[header.index("seq")]) for r in rows], dtype=np.int64)
    if rows and "recv_ns" in header:
        k = header.index("recv_ns")
        recv = (int(rows[0][k]), int(rows[-1][k]))
    ring = (sidecar or {}).get("ring", {})
    summary = {
        "file": path.name,
        "records": len(rows),
        "partial_rows": partial,
        "first_seq": int(seq[0]) if seq is not None else None,
        "last_seq": int(seq[-1]) if seq is not None else None,
        "duration_s": round((recv[1] - recv[0]) / 1e9, 6) if recv else 0.0,
        "first_recv_ns": recv[0] if recv else None,
        "last_recv_ns": recv[1] if recv else None,
        "has_sidecar": sidecar is not None,
        "closed": bool(sidecar and sidecar.get("closed")),
        "dropped_during_segment": ring.get("dropped_during_segment"),
        "ring_name": ring.get("name"),
        "ring_dropped_total": ring.get("dropped_total"),
        "records_lost_to_write_errors": (sidecar or {}).get("records_lost_to_write_errors"),
        "software_version": (sidecar or {}).get("software_version"),
    }
    return summary, seq


def trace_info(directory: str | Path) -> dict[str, Any]:
    """Segments, record counts, duration, drops and gaps in the record sequence of a trace dir.

    A gap is a jump of the `seq` field by more than one (records the loop produced that are not
    on disk: dropped in the ring or lost to write errors); a jump backwards is a restart.
    """
    files = segment_files(directory)
    segments, seqs = [], []
    for file in files:
        summary, seq = _segment_summary(file)
        segments.append(summary)
        if seq is not None:
            seqs.append(seq)
    gaps: list[dict[str, int]] = []
    restarts = 0
    if seqs:
        seq = np.concatenate(seqs)
        steps = np.diff(seq)
        for k in np.flatnonzero(steps > 1):
            gaps.append({"after_seq": int(seq[k]), "missing": int(steps[k] - 1)})
        restarts = int(np.count_nonzero(steps <= 0))
    firsts = [s["first_recv_ns"] for s in segments if s["first_recv_ns"] is not None]
    lasts = [s["last_recv_ns"] for s in segments if s["last_recv_ns"] is not None]
    flights = segment_files(directory, FLIGHT_PREFIX)
    return {
        "directory": str(directory),
        "segments": segments,
        "records": sum(s["records"] for s in segments),
        "duration_s": round((max(lasts) - min(firsts)) / 1e9, 6) if firsts else 0.0,
        "dropped": ring_drops((s["ring_name"], s["ring_dropped_total"]) for s in segments),
        "lost_to_write_errors": sum(s["records_lost_to_write_errors"] or 0 for s in segments),
        "partial_rows": sum(s["partial_rows"] for s in segments),
        "gaps": gaps,
        "missing_records": sum(g["missing"] for g in gaps),
        "sequence_restarts": restarts,
        "flight_dumps": [p.name for p in flights],
    }


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """`hilgw trace info DIR --scan [--json]` (gateway.trace.info adds --scan and calls `run`)."""
    parser.add_argument("directory", help="trace directory (the [trace] dir of the cell file)")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")


def run(args: argparse.Namespace) -> int:
    try:
        info = trace_info(args.directory)
    except TraceReadError as exc:
        print(f"trace info: {exc}")
        return 2
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    print(
        f"{info['directory']}: {len(info['segments'])} segments, {info['records']} records, {info['duration_s']:.1f} s"
    )
    for s in info["segments"]:
        state = "closed" if s["closed"] else ("open/killed" if s["has_sidecar"] else "no sidecar")
        print(
            f"  {s['file']}: {s['records']} records, seq {s['first_seq']}..{s['last_seq']}, "
            f"{s['duration_s']:.1f} s, {state}" + (f", {s['partial_rows']} partial row(s)" if s["partial_rows"] else "")
        )
    print(
        f"dropped in ring: {info['dropped']}, lost to write errors: {info['lost_to_write_errors']}, "
        f"missing in sequence: {info['missing_records']} in {len(info['gaps'])} gap(s), "
        f"restarts: {info['sequence_restarts']}"
    )
    for g in info["gaps"][:20]:
        print(f"  gap after seq {g['after_seq']}: {g['missing']} missing")
    if info["flight_dumps"]:
        print("flight recorder dumps: " + ", ".join(info["flight_dumps"]))
    return 0
