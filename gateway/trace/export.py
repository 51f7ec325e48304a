"""`hilgw trace export`: a cycle trace as one Parquet file or one ASAM MDF 4 (MF4) file.

Both formats are optional extras (the gateway itself needs neither): pyarrow for Parquet,
asammdf for MF4. They are imported only when an export runs, and a missing one is a clear
error naming the package and the pip command (`MissingExtra`).

What is kept:
* Parquet: every CSV column with its exact type (u64 stays uint64, floats are the doubles
  the CSV holds), each field's unit and description as field metadata, and the first
  segment's sidecar (format, clock anchor, config hash...) as schema metadata `hilgw.sidecar`.
* MF4 (version 4.10): one channel group, master channel = seconds since the first record
  (from the monotonic `recv_ns`), the file's start time = the wall-clock time of that record;
  every field a channel with its unit and description. `time_s` is left out: it is the
  master channel again in wall-clock form.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import sys
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from gateway.trace import window
from gateway.trace.read import TraceReadError, read_sidecar

#: format -> (module to import, pip package with the tested pin)
EXTRAS: dict[str, tuple[str, str]] = {
    "parquet": ("pyarrow", "pyarrow==26.0.1"),
    "mf4": ("asammdf", "asammdf==8.8.28"),
}
SIDECAR_KEY = b"hilgw.sidecar"


class MissingExtra(RuntimeError):
    """An export format's optional package is not installed; the message says how to install it."""


def _require(format_name: str) -> Any:
    import importlib

    module_name, requirement = EXTRAS[format_name]
    try:
        return importlib.import_module(module_name)
    except ImportError as exc:
        raise MissingExtra(
            f"--format {format_name} needs the optional package {module_name!r}, which is not "
            f"installed ({exc}); install it with: pip install '{requirement}' "
            f"(or the gateway's extra: pip install 'hil-gateway[export]')"
        ) from exc


def _field_info(sidecar: Mapping[str, Any]) -> dict[str, dict[str, str]]:
    return {f["name"]: f for f in sidecar.get("fields", []) if isinstance(f, dict) and "name" in f}


def export_parquet(trace: Mapping[str, np.ndarray], sidecar: Mapping[str, Any], out_path: str | Path) -> Path:
    """Write the columns to one Parquet file (zstd), with units and the sidecar as metadata."""
    _require("parquet")
    import pyarrow as pa
    import pyarrow.parquet as pq

    info = _field_info(sidecar)
    fields, arrays = [], []
    for name, values in trace.items():
        meta = {
            b"unit": info.get(name, {}).get("unit", "s" if name == "time_s" else "").encode(),
            b"description": info.get(name, {}).get("description", "").encode(),
        }
        array = pa.array(values)
        fields.append(pa.field(name, array.type, nullable=False, metadata=meta))
        arrays.append(array)
    schema = pa.schema(fields, metadata={SIDECAR_KEY: json.dumps(sidecar).encode()})
    out = Path(out_path)
    pq.write_table(pa.Table.from_arrays(arrays, schema=schema), out, compression="zstd")
    return out


def export_mf4(trace: Mapping[str, np.ndarray], sidecar: Mapping[str, Any], out_path: str | Path) -> Path:
    """Write the columns to one MF4 file: master = s since the first record, start time = its wall time."""
    _require("mf4")
    from asammdf import MDF, Signal

    recv = trace["recv_ns"].astype(np.int64)
    timestamps = (recv - recv[0]) / 1e9 if len(recv) else np.zeros(0)
    info = _field_info(sidecar)
    signals = [
        Signal(
            np.ascontiguousarray(values),
            timestamps,
            name=name,
            unit=info.get(name, {}).get("unit", ""),
            comment=info.get(name, {}).get("description", ""),
        )
        for name, values in trace.items()
        if name != "time_s"
    ]
    mdf = MDF(version="4.10")
    start = _wall_start(trace, sidecar)
    if start is not None:
        mdf.header.start_time = start
    mdf.append(
        signals,
        acq_name="hilgw cycle trace",
        comment=f"hil-gateway cycle trace, software {sidecar.get('software_version', '?')}, "
        f"cycle {sidecar.get('cycle_ms', '?')} ms, config sha256 "
        f"{(sidecar.get('meta') or {}).get('config_sha256', '?')}",
    )
    out = Path(out_path)
    mdf.save(out, overwrite=True)
    mdf.close()
    return out


def _wall_start(trace: Mapping[str, np.ndarray], sidecar: Mapping[str, Any]) -> dt.datetime | None:
    """Wall-clock time of the first record: the writer's time_s column, else the clock anchor."""
    if "time_s" in trace and len(trace["time_s"]):
        return dt.datetime.fromtimestamp(float(trace["time_s"][0]), tz=dt.timezone.utc)
    anchor = sidecar.get("clock_anchor") or {}
    if len(trace["recv_ns"]) and "wall_time_ns" in anchor and "monotonic_ns" in anchor:
        wall_ns = anchor["wall_time_ns"] + int(trace["recv_ns"][0]) - anchor["monotonic_ns"]
        return dt.datetime.fromtimestamp(wall_ns / 1e9, tz=dt.timezone.utc)
    return None


EXPORTERS = {"parquet": export_parquet, "mf4": export_mf4}


def export_trace(
    path: str | Path,
    format_name: str,
    out_path: str | Path,
    time_from: str | None = None,
    time_to: str | None = None,
) -> Path:
    """Read a trace directory (or one segment) and write it in `format_name` ('parquet' or 'mf4').

    `time_from`/`time_to`: the --from/--to window (gateway.trace.window); the metadata sidecar
    is that of the first segment exported.
    """
    if format_name not in EXPORTERS:
        raise ValueError(f"format {format_name!r}: expected one of {', '.join(EXPORTERS)}")
    path = Path(path)
    if time_from is not None or time_to is not None:
        window.select(path, time_from, time_to)  # a bad window is told first (sidecars only: fast)
    _require(format_name)  # before reading a long trace
    trace, files = window.read_window(path, time_from, time_to)
    if not len(trace.get("recv_ns", ())):
        raise TraceReadError(f"{path}: no records to export")
    sidecar = (read_sidecar(files[0]) if files else None) or {}
    return EXPORTERS[format_name](trace, sidecar, out_path)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """`hilgw trace export DIR --format parquet|mf4 --out FILE`."""
    parser.description = (
        "Export a cycle trace to one Parquet file (pandas, Polars, DuckDB, Spark) or one "
        "ASAM MDF 4 file (asammdf, CANape, other MDF viewers). Optional extras: "
        + ", ".join(f"{fmt} needs {req}" for fmt, (_m, req) in EXTRAS.items())
        + "."
    )
    parser.add_argument("directory", help="trace directory (or one trace-*.csv segment)")
    window.add_arguments(parser)
    parser.add_argument("--format", required=True, choices=sorted(EXPORTERS), help="output format")
    parser.add_argument("--out", required=True, metavar="FILE", help="output file (.parquet / .mf4)")


def run(args: argparse.Namespace) -> int:
    """Exit 0 written, 1 missing extra, 2 bad input."""
    try:
        out = export_trace(args.directory, args.format, args.out, args.time_from, args.time_to)
    except MissingExtra as exc:
        print(f"trace export: {exc}", file=sys.stderr)
        return 1
    except (TraceReadError, ValueError, OSError) as exc:
        print(f"trace export: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {out} ({out.stat().st_size // 1024} KB, {args.format})")
    return 0
