"""Cycle trace costs: the loop's push into the shared-memory ring vs a bare struct.pack_into.

Rows (all with the gateway's cycle record for three grating joints, ~56 fields):
- baseline: `Struct.pack_into` into a plain bytearray (the floor for any fixed-record trace);
- push: `TraceRing.push(*values)` with a tuple, and from a pre-allocated list the loop updates
  in place (the recommended pattern); push into a full ring (the drop path);
- consumer side: drain per record and CSV formatting per row (in the writer process).
Per-call times are taken with perf_counter_ns around each call (includes ~50-100 ns of timer
overhead, reported as `timer_overhead`); `mean_us` comes from an untimed loop.

    python -m bench.bench_trace [--records 200000]
"""

from __future__ import annotations

import argparse
import gc
import struct
import time

import numpy as np

from bench.common import percentiles_us, write_result
from gateway.trace_ring import TraceRing
from gateway.trace_schema import cycle_schema


def _values(schema) -> list:
    return [float(k) * 0.125 if f.is_float else k for k, f in enumerate(schema.fields)]


def _per_call(fn, count: int, between=None, every: int = 1000) -> dict:
    clock = time.perf_counter_ns
    samples = np.empty(count, dtype=np.int64)
    for k in range(count):
        if between is not None and k % every == 0:
            between()
        start = clock()
        fn()
        samples[k] = clock() - start
    return percentiles_us(samples)


def _mean_us(fn, count: int, between=None, every: int = 1000) -> float:
    total = 0
    done = 0
    while done < count:
        if between is not None:
            between()
        n = min(every, count - done)
        start = time.perf_counter_ns()
        for _ in range(n):
            fn()
        total += time.perf_counter_ns() - start
        done += n
    return round(total / count / 1e3, 3)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--records", type=int, default=200_000)
    args = parser.parse_args()
    count = args.records
    schema = cycle_schema([1, 2, 3])
    values = _values(schema)
    values_tuple = tuple(values)
    packer = schema.struct
    plain = bytearray(schema.size * 1024)
    offsets = [k * schema.size for k in range(1024)]
    state = {"k": 0}

    def baseline() -> None:
        k = state["k"] = (state["k"] + 1) & 1023
        packer.pack_into(plain, offsets[k], *values_tuple)

    ring = TraceRing.create(None, schema, 4096)
    results: dict = {"schema": {"fields": len(schema), "record_bytes": schema.size}}
    try:
        drain = lambda: ring.drain()  # noqa: E731  (between timed batches; not timed)

        def push_tuple() -> None:
            ring.push(*values_tuple)

        record = list(values)
        angle, recv = schema.index("j1.angle_deg"), schema.index("recv_ns")

        def push_list() -> None:  # what the loop does: update a few slots, then push
            record[0] += 1
            record[recv] = 123456789
            record[angle] = 1.5
            ring.push(*record)

        gc.collect()
        gc.disable()
        clock = time.perf_counter_ns
        overhead = np.array([-(clock() - clock()) for _ in range(10000)], dtype=np.int64)
        results["timer_overhead"] = percentiles_us(-overhead)
        for name, fn, between in (("baseline_pack_into_bytearray", baseline, None),
                                  ("push_tuple", push_tuple, drain),
                                  ("push_from_list", push_list, drain)):
            fn()
            results[name] = {**_per_call(fn, count, between), "mean_us": _mean_us(fn, count, between)}
        while ring.push(*values_tuple):
            pass
        results["push_when_full_drop"] = {**_per_call(push_tuple, count // 4),
                                          "mean_us": _mean_us(push_tuple, count // 4)}
        ring.drain()

        batch = 1000
        drain_ns = []
        rows_ns = []
        fmt = schema.csv_row_format()
        for _ in range(max(1, count // batch // 4)):
            for _ in range(batch):
                ring.push(*values_tuple)
            start = clock()
            records = ring.drain(batch)
            drain_ns.append((clock() - start) / batch)
            start = clock()
            text = "".join([fmt % r for r in records])
            rows_ns.append((clock() - start) / batch)
        results["drain_per_record"] = percentiles_us(np.array(drain_ns))
        results["csv_format_per_row"] = percentiles_us(np.array(rows_ns))
        results["csv_row_bytes"] = round(len(text) / batch, 1)
        gc.enable()
        results["counters"] = ring.counters()
    finally:
        ring.close()
    base, push = results["baseline_pack_into_bytearray"]["mean_us"], results["push_from_list"]["mean_us"]
    results["ratio_push_from_list_vs_baseline_mean"] = round(push / base, 2) if base else None
    path = write_result("trace", results)
    for key in ("baseline_pack_into_bytearray", "push_tuple", "push_from_list", "push_when_full_drop"):
        r = results[key]
        print(f"{key:30s} mean {r['mean_us']:6.3f} us  p50 {r['p50_us']:6.1f}  p99 {r['p99_us']:6.1f}  "
              f"p99.9 {r['p99_9_us']:6.1f}  max {r['max_us']:8.1f} us")
    print(f"drain per record p50 {results['drain_per_record']['p50_us']} us, "
          f"CSV format per row p50 {results['csv_format_per_row']['p50_us']} us ({results['csv_row_bytes']} B)")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
