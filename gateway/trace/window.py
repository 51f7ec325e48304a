"""`--from` / `--to` of `hilgw trace plot` and `hilgw trace export`: a time window of a trace.

Syntax of either bound (documented in docs/trace.md):
* a UTC time in ISO 8601: `2026-12-21T16:00:00Z`, `2026-12-21 16:00:05.250`, `20261221T160000Z`
  (the writer's file-name stamp); without a zone it is UTC, with one (`+01:00`) it is converted;
* seconds relative to the trace: `+30` is 30 s after its first record, `-60` is 60 s before its
  last record (`--from -60`: the last minute); a suffix s, m (minutes) or h may follow (`-5m`).
Both bounds are inclusive; a missing one is the trace's start or end.

Segments are chosen from their sidecars (gateway.trace.catalog) before any CSV is read: a
segment whose first..last record time lies outside the window is not opened. The rows of the
chosen segments are then cut by their `time_s` (or recv_ns and the sidecar's clock anchor).
"""

from __future__ import annotations

import argparse
import datetime as dt
import re
from dataclasses import dataclass
from pathlib import Path
import numpy as np

from gateway.trace.catalog import SEGMENT_PREFIX, SegmentInfo, catalog, format_utc
from gateway.trace.read import TraceReadError, read_trace, segment_files

_RELATIVE = re.compile(r"^([+-])(\d+(?:\.\d*)?|\.\d+)\s*(s|m|h)?$")
_UNIT_S = {None: 1.0, "s": 1.0, "m": 60.0, "h": 3600.0}
SYNTAX = (
    "a UTC time like 2026-12-21T16:00:00Z (no zone = UTC), or seconds relative to the trace: "
    "+30 (30 s after its first record), -60 (60 s before its last record); suffix s, m or h allowed (-5m)"
)


class WindowError(TraceReadError):
    """A --from/--to value is malformed, or the window holds no record; the message names both."""


@dataclass(frozen=True)
class TimeBound:
    """One parsed bound: an absolute UTC time, or an offset from the trace's start (+) or end (-)."""

    option: str  # "--from" or "--to", for the messages
    text: str
    utc_s: float | None = None
    after_start_s: float | None = None
    before_end_s: float | None = None

    def resolve(self, start_s: float, end_s: float) -> float:
        if self.utc_s is not None:
            return self.utc_s
        if self.after_start_s is not None:
            return start_s + self.after_start_s
        assert self.before_end_s is not None
        return end_s - self.before_end_s


def parse_bound(option: str, text: str) -> TimeBound:
    """Parse one --from/--to value (see the module docstring); WindowError names option and value."""
    value = text.strip()
    relative = _RELATIVE.match(value)
    if relative:
        sign, number, unit = relative.groups()
        seconds = float(number) * _UNIT_S[unit]
        if sign == "+":
            return TimeBound(option, text, after_start_s=seconds)
        return TimeBound(option, text, before_end_s=seconds)
    try:
        moment = dt.datetime.fromisoformat(value)
    except ValueError:
        raise WindowError(f"{option} {text!r}: expected {SYNTAX}") from None
    if moment.tzinfo is None:
        moment = moment.replace(tzinfo=dt.timezone.utc)
    return TimeBound(option, text, utc_s=moment.timestamp())


@dataclass
class Selection:
    """The segments a window needs (oldest first) and the window in UTC seconds."""

    files: list[Path]
    from_s: float
    to_s: float
    trace_start_s: float
    trace_end_s: float
    segments_total: int

    def describe(self) -> str:
        return f"{format_utc(self.from_s)} .. {format_utc(self.to_s)} UTC"


def _overlaps(segment: SegmentInfo, from_s: float, to_s: float) -> bool:
    if segment.records == 0:
        return False
    if segment.first_time_s is None or segment.last_time_s is None:
        return True  # times unknown (no sidecar, no readable row): read it, its rows decide
    return segment.first_time_s <= to_s and segment.last_time_s >= from_s


def _window_text(from_text: str | None, to_text: str | None) -> str:
    return " ".join(f"{opt} {text!r}" for opt, text in (("--from", from_text), ("--to", to_text)) if text is not None)


def select(path: str | Path, from_text: str | None, to_text: str | None, prefix: str = SEGMENT_PREFIX) -> Selection:
    """The segments of `path` (directory or one CSV) that hold records inside the window."""
    path = Path(path)
    if not path.exists():
        raise TraceReadError(f"{path}: no such trace directory or file")
    bounds = [parse_bound("--from", from_text) if from_text is not None else None]
    bounds.append(parse_bound("--to", to_text) if to_text is not None else None)
    segments = catalog(path, prefix)
    if not segments:
        raise TraceReadError(f"{path}: no {prefix}*.csv segments")
    firsts = [s.first_time_s for s in segments if s.first_time_s is not None]
    lasts = [s.last_time_s for s in segments if s.last_time_s is not None]
    if not firsts or not lasts:
        raise WindowError(
            f"{_window_text(from_text, to_text)}: {path} has no record with a time (empty segments, "
            "or neither a time_s nor a recv_ns column)"
        )
    start_s, end_s = min(firsts), max(lasts)
    from_s = bounds[0].resolve(start_s, end_s) if bounds[0] else start_s
    to_s = bounds[1].resolve(start_s, end_s) if bounds[1] else end_s
    if from_s > to_s:
        raise WindowError(
            f"{_window_text(from_text, to_text)}: the window starts ({format_utc(from_s)} UTC) after it "
            f"ends ({format_utc(to_s)} UTC); the trace holds {format_utc(start_s)} .. {format_utc(end_s)} UTC"
        )
    chosen = [path / s.file if path.is_dir() else path for s in segments if _overlaps(s, from_s, to_s)]
    selection = Selection(chosen, from_s, to_s, start_s, end_s, len(segments))
    if not chosen:
        raise _empty(path, from_text, to_text, selection)
    return selection


def _empty(path: Path, from_text: str | None, to_text: str | None, selection: Selection) -> WindowError:
    return WindowError(
        f"{_window_text(from_text, to_text)}: no record of {path} in {selection.describe()}; the trace "
        f"holds {format_utc(selection.trace_start_s)} .. {format_utc(selection.trace_end_s)} UTC"
    )


def read_window(
    path: str | Path, from_text: str | None, to_text: str | None, prefix: str = SEGMENT_PREFIX
) -> tuple[dict[str, np.ndarray], list[Path]]:
    """The columns of the records inside the window, and the files they came from.

    Without either bound: every segment, as read_trace gives them.
    """
    path = Path(path)
    if from_text is None and to_text is None:
        trace = read_trace(path, prefix)
        return trace, ([path] if path.is_file() else segment_files(path, prefix))
    selection = select(path, from_text, to_text, prefix)
    trace = read_trace(path, prefix, files=selection.files, between_s=(selection.from_s, selection.to_s))
    if not len(next(iter(trace.values()), ())):
        raise _empty(path, from_text, to_text, selection)
    return trace, selection.files


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """--from / --to for a trace tool.

    argparse takes an argument that starts with '-' for an option unless it looks like a negative
    number; the parser is told that -5m and -1.5h are values too (with no option of that shape).
    """
    if hasattr(parser, "_negative_number_matcher"):
        parser._negative_number_matcher = re.compile(r"^-(\d+(\.\d*)?|\.\d+)\s*[smh]?$")
    parser.add_argument(
        "--from",
        dest="time_from",
        default=None,
        metavar="TIME",
        help="first record time: UTC ISO (2026-12-21T16:00:00Z) or +SECONDS after the trace's start "
        "or -SECONDS before its end (--from -60: the last minute; s/m/h suffix allowed)",
    )
    parser.add_argument(
        "--to", dest="time_to", default=None, metavar="TIME", help="last record time, same syntax as --from"
    )
