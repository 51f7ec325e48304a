"""Trace retention and the sidecar index on a long trace: a prune pass and `hilgw trace info` over
N segments (default 2000: 2000 x 600 s segments are two weeks of RSI at 4 ms).

The directory is made with the real file format: one segment written by a TraceWriter (the
gateway's cycle record, three grating joints), cloned N times with consecutive names, seq ranges
and times (each CSV holds --rows rows; a real one holds up to 150 000, which changes the unlink
time but not what is read). Files are in the page cache (written just before), as at a rotation.

Measured (median and max wall time of --repeat runs, and the median CPU time, which a machine
shared with other jobs inflates less):
- prune_cold_nothing: Retention.prune() with a fresh instance (every sidecar read), nothing over;
- prune_warm_nothing: the same instance again (sidecar end times cached): the pass at rotation;
- prune_cold_half: a fresh instance on a fresh directory, keep_gb = half: N/2 units deleted;
- info_in_process: gateway.trace.info.sidecar_info(DIR);
- info_cli: `python -m cli trace info DIR` as a process (interpreter start included), and --json;
- window_select / window_read: --from -60 (the last minute) chosen from the sidecars, and read.

    python -m bench.bench_trace_retention [--segments 2000] [--rows 20] [--repeat 5]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench.common import write_result
from gateway.config import TraceConfig
from gateway.trace import info, window
from gateway.trace.retention import Retention
from gateway.trace.ring import TraceRing
from gateway.trace.schema import cycle_schema
from gateway.trace.writer import TraceWriter, utc_stamp

SEGMENT_S = 600.0
CYCLE_S = 0.004


def _template(directory: Path, rows: int) -> tuple[bytes, dict]:
    """One real segment: its CSV bytes and its sidecar."""
    schema = cycle_schema([1, 2, 3])
    ring = TraceRing.create(None, schema, 1024)
    try:
        writer = TraceWriter(ring, TraceConfig(True, str(directory), 250.0, SEGMENT_S, 256.0, 0.0), {"bench": 1})
        record = schema.blank_record()
        seq_index, recv_index = schema.index("seq"), schema.index("recv_ns")
        for seq in range(rows):
            record[seq_index], record[recv_index] = seq, 1_000_000_000 + int(seq * CYCLE_S * 1e9)
            ring.push(*record)
        writer.poll()
        writer.close()
        csv_path = Path(writer.segments[0])
        data, sidecar = csv_path.read_bytes(), json.loads(csv_path.with_suffix(".json").read_text())
        csv_path.unlink()
        csv_path.with_suffix(".json").unlink()
        return data, sidecar
    finally:
        ring.close()


def build(directory: Path, segments: int, data: bytes, sidecar: dict) -> int:
    """`segments` clones ending now, one per SEGMENT_S, their rows spread over it (time_s column
    rewritten to match the sidecar); returns the directory's bytes."""
    directory.mkdir(parents=True, exist_ok=True)
    records = int(SEGMENT_S / CYCLE_S)
    header, *rows = data.decode("ascii").splitlines()
    step_s = SEGMENT_S / len(rows)
    tails = [row.split(",", 1)[1] for row in rows]
    start_s = time.time() - segments * SEGMENT_S
    total = 0
    for k in range(segments):
        first_s = start_s + k * SEGMENT_S
        csv_data = "".join([header, "\n"] + [f"{first_s + i * step_s!r},{tail}\n" for i, tail in enumerate(tails)])
        name = f"trace-{utc_stamp(int(first_s * 1e9))}-{k + 1:04d}"
        doc = dict(sidecar)
        doc.update(
            file=name + ".csv",
            records=records,
            first_seq=k * records,
            last_seq=(k + 1) * records - 1,
            first_time_s=first_s,
            last_time_s=first_s + (len(rows) - 1) * step_s,
            closed_wall_utc=utc_stamp(int((first_s + SEGMENT_S) * 1e9)),
        )
        (directory / (name + ".csv")).write_text(csv_data)
        text = json.dumps(doc, indent=2) + "\n"
        (directory / (name + ".json")).write_text(text)
        total += len(csv_data) + len(text)
    return total


def _stats_ms(samples_s: list[float], cpu_s: list[float] | None = None) -> dict[str, float]:
    out = {
        "median_ms": round(statistics.median(samples_s) * 1000, 2),
        "max_ms": round(max(samples_s) * 1000, 2),
        "n": len(samples_s),
    }
    if cpu_s:
        out["cpu_median_ms"] = round(statistics.median(cpu_s) * 1000, 2)
    return out


def _cpu_s() -> float:
    """CPU seconds of this process and its finished children: on a shared machine the wall time
    includes waiting for a core, the CPU time does not."""
    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def _timed(fn, repeat: int) -> tuple[dict[str, float], object]:
    samples, cpu, value = [], [], None
    for _ in range(repeat):
        cpu_started, started = _cpu_s(), time.perf_counter()
        value = fn()
        samples.append(time.perf_counter() - started)
        cpu.append(_cpu_s() - cpu_started)
    return _stats_ms(samples, cpu), value


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--segments", type=int, default=2000)
    parser.add_argument("--rows", type=int, default=20, help="rows in each cloned CSV")
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()
    root = Path(tempfile.mkdtemp(prefix="hilgw-bench-retention-"))
    try:
        data, sidecar = _template(root / "template", args.rows)
        directory = root / "traces"
        total_bytes = build(directory, args.segments, data, sidecar)
        huge_gb = total_bytes * 10 / 1e9

        cold, _ = _timed(lambda: Retention(directory, huge_gb, None).prune(), args.repeat)
        warm_retention = Retention(directory, huge_gb, None)
        warm_retention.prune()
        warm, _ = _timed(warm_retention.prune, args.repeat)

        half_samples, half_cpu, pruned = [], [], 0
        for k in range(args.repeat):
            fresh = root / f"half-{k}"
            build(fresh, args.segments, data, sidecar)
            retention = Retention(fresh, total_bytes / 2 / 1e9, None)
            cpu_started, started = _cpu_s(), time.perf_counter()
            pass_result = retention.prune()
            half_samples.append(time.perf_counter() - started)
            half_cpu.append(_cpu_s() - cpu_started)
            pruned = pass_result.segments_pruned
            shutil.rmtree(fresh)

        in_process, summary = _timed(lambda: info.sidecar_info(directory), args.repeat)
        env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parent.parent))
        command = [sys.executable, "-m", "cli", "trace", "info", str(directory)]
        cli_text, _ = _timed(lambda: subprocess.run(command, env=env, capture_output=True, check=True), args.repeat)
        cli_json, _ = _timed(
            lambda: subprocess.run([*command, "--json"], env=env, capture_output=True, check=True), args.repeat
        )
        startup, _ = _timed(
            lambda: subprocess.run([sys.executable, "-m", "cli", "--version"], env=env, capture_output=True),
            args.repeat,
        )
        select, selection = _timed(lambda: window.select(directory, "-60", None), args.repeat)
        segments_chosen = len(selection.files)  # type: ignore[attr-defined]
        read, _ = _timed(lambda: window.read_window(directory, "-60", None), args.repeat)
        result = {
            "segments": args.segments,
            "rows_per_csv": args.rows,
            "sidecar_bytes": len((json.dumps(sidecar, indent=2) + "\n").encode()),
            "directory_bytes": total_bytes,
            "prune_cold_nothing": cold,
            "prune_warm_nothing": warm,
            "prune_cold_half": {**_stats_ms(half_samples, half_cpu), "segments_pruned": pruned},
            "info_in_process": {**in_process, "segments_listed": len(summary["segments"])},  # type: ignore[index]
            "info_cli_text": cli_text,
            "info_cli_json": cli_json,
            "cli_startup_version_only": startup,
            "window_select_last_minute": {**select, "segments_chosen": segments_chosen},
            "window_read_last_minute": read,
        }
        path = write_result("bench_trace_retention", result)
        print(json.dumps(result, indent=2))
        print(f"wrote {path}")
        return 0
    finally:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    raise SystemExit(main())
