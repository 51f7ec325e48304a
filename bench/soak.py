"""Soak: the whole gateway at 4 ms wall clock on the emulated cell for a long time.

    python -m bench.soak --minutes 60

The emulated controller plays a point sequence in a loop; the gateway (armed, mode
"feedback", three gratings on E201 pty / CiA 406 through the CAN hub / Modbus TCP)
compensates each point. Every `--sample-s` it records the controller's late/faulty counts,
the RSS of every gateway process, the trace directory's size and the loop's counters.
Writes bench/results/soak.json and bench/results/soak.png.

The controller's Timeout is set out of reach (`--timeout-count`) so one run measures the whole
duration; the late count is reported instead (the cell's real Timeout is 100).
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path
from typing import Any

from bench.cell_run import CellRun, LoopingProgram, POINTS_DEG, rss_kib
from control.robot_description import KR210_HOME_DEG
from bench.common import RESULTS_DIR, write_result
from gateway.loop.states import GatewayState
from gateway.trace.read import trace_info


def directory_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def sample(run: CellRun, started: float) -> dict[str, Any]:
    stats = run.controller.stats
    status = run.gateway.read_status()
    counters = dict(status.counters) if status is not None else {}
    return {
        "t_s": round(time.monotonic() - started, 1),
        "loadavg_1min": round(os.getloadavg()[0], 2),  # the machine is shared: context for the late count
        "cycles": stats.cycles,
        "late": stats.late,
        "faulty": stats.faulty,
        "stopped": stats.stopped,
        "rss_kib": {role: rss_kib(pid) for role, pid in run.pids().items()},
        "trace_bytes": directory_bytes(run.trace_dir),
        "trace_dropped": counters.get("trace_dropped"),
        "slow_service": counters.get("slow_service"),
        "holds": counters.get("holds"),
        "replies": counters.get("replies"),
        "state": status.state if status is not None else None,
        "points_done": len([r for r in run.program.results if r.measured_s is not None]),
        "points_timed_out": len([r for r in run.program.results if r.timed_out and r.measured_s is not None]),
    }


def soak(minutes: float, sample_s: float, timeout_count: int, auto_reset: bool = True) -> dict[str, Any]:
    program = LoopingProgram(POINTS_DEG, KR210_HOME_DEG)
    run = CellRun(cycle_ms=4, lockstep=False, program=program, timeout_count=timeout_count)
    samples: list[dict[str, Any]] = []
    with run:
        started = time.monotonic()
        run.controller.start(None)
        end = started + minutes * 60.0
        resets = 0
        while time.monotonic() < end and not run.controller.stats.stopped:
            time.sleep(min(sample_s, max(0.0, end - time.monotonic())))
            samples.append(sample(run, started))
            if auto_reset and samples[-1]["state"] == GatewayState.FAULT:
                run.gateway.reset_and_arm()  # as an operator would, so compensation goes on
                resets += 1
            samples[-1]["resets"] = resets
            print(
                f"soak t={samples[-1]['t_s']:.0f}s late={samples[-1]['late']} "
                f"rss={samples[-1]['rss_kib']} trace={samples[-1]['trace_bytes']}",
                flush=True,
            )
        run.controller.stop()
        stats = run.controller.stats
        duration_s = time.monotonic() - started
        host_restarts = run.gateway.host_restarts
        messages = list(run.messages)
    info = trace_info(run.trace_dir)
    run.cleanup()
    first, last = samples[0], samples[-1]
    rss_growth = {
        role: (last["rss_kib"].get(role) or 0) - (first["rss_kib"].get(role) or 0) for role in first["rss_kib"]
    }
    return {
        "duration_s": round(duration_s, 1),
        "cycle_ms": 4,
        "paths": run.paths,
        "cycles": stats.cycles,
        "late": stats.late,
        "faulty": stats.faulty,
        "stale_replies": stats.stale_replies,
        "send_overruns": stats.send_overruns,
        "max_send_lateness_us": round(stats.max_send_lateness_us),
        "stopped": stats.stopped,
        "stop_reason": stats.stop_reason.value if stats.stop_reason else None,
        "late_per_hour": round(stats.late / duration_s * 3600.0, 1),
        "loadavg_1min_mean": round(sum(s["loadavg_1min"] for s in samples) / len(samples), 2),
        "loadavg_1min_max": max(s["loadavg_1min"] for s in samples),
        "cpus": os.cpu_count(),
        "laps": program.laps,
        "points_done": last["points_done"],
        "points_timed_out": last["points_timed_out"],
        "rss_first_kib": first["rss_kib"],
        "rss_last_kib": last["rss_kib"],
        "rss_growth_kib": rss_growth,
        "rss_growth_after_first_minute_kib": _growth_after(samples, 60.0),
        "trace": {
            "records": info["records"],
            "dropped": info["dropped"],
            "missing_records": info["missing_records"],
            "partial_rows": info["partial_rows"],
            "segments": len(info["segments"]),
            "bytes": last["trace_bytes"],
            "bytes_per_hour": round(last["trace_bytes"] / duration_s * 3600.0),
        },
        "host_restarts": host_restarts,
        "fault_resets": resets,
        "samples_in_fault": sum(1 for s in samples if s["state"] == GatewayState.FAULT),
        "supervisor_messages": messages[-20:],
        "note": "supervisor RSS includes the emulated cell (controller, emulators), which run in that process",
        "samples": samples,
    }


def _growth_after(samples: list[dict[str, Any]], warmup_s: float) -> dict[str, int]:
    base = next((s for s in samples if s["t_s"] >= warmup_s), samples[0])
    last = samples[-1]
    return {role: (last["rss_kib"].get(role) or 0) - (base["rss_kib"].get(role) or 0) for role in base["rss_kib"]}


def plot(result: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    samples = result["samples"]
    t_min = [s["t_s"] / 60.0 for s in samples]
    fig, axes = plt.subplots(4, 1, figsize=(9, 11), sharex=True)
    for role in samples[0]["rss_kib"]:
        axes[0].plot(t_min, [(s["rss_kib"].get(role) or 0) / 1024.0 for s in samples], label=role)
    axes[0].set_ylabel("RSS (MiB)")
    axes[0].legend(fontsize=7)
    axes[1].plot(t_min, [s["late"] for s in samples], label="late replies (controller)")
    axes[1].plot(t_min, [s["slow_service"] or 0 for s in samples], label="slow service > 2 ms (loop)")
    axes[1].plot(t_min, [s["trace_dropped"] or 0 for s in samples], label="trace records dropped")
    axes[1].set_ylabel("count (cumulative)")
    load_axis = axes[1].twinx()
    load_axis.plot(t_min, [s["loadavg_1min"] for s in samples], color="grey", linestyle=":", label="load avg 1 min")
    load_axis.set_ylabel("machine load (1 min)")
    axes[1].legend(fontsize=7)
    axes[2].plot(t_min, [s["trace_bytes"] / 1e6 for s in samples])
    axes[2].set_ylabel("trace dir (MB)")
    # Compensating to the end: points keep settling; a FAULT shows as a shaded sample.
    settled = [s["points_done"] - s["points_timed_out"] for s in samples]
    axes[3].plot(t_min, settled, label="points settled (Settled before the timeout)")
    axes[3].plot(t_min, [s["points_timed_out"] for s in samples], label="points timed out waiting for Settled")
    for s, t in zip(samples, t_min):
        if s["state"] == GatewayState.FAULT:
            axes[3].axvspan(t - result.get("sample_s", 10.0) / 60.0, t, color="red", alpha=0.2, linewidth=0)
    axes[3].set_ylabel("points (cumulative)")
    axes[3].set_xlabel("minutes (red: gateway in FAULT at a sample)")
    axes[3].legend(fontsize=7)
    fig.suptitle(f"soak: {result['duration_s'] / 60:.1f} min at 4 ms, {result['cycles']} cycles, {result['late']} late")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=60.0)
    parser.add_argument("--sample-s", type=float, default=10.0)
    parser.add_argument("--timeout-count", type=int, default=10_000_000)
    parser.add_argument("--no-reset", action="store_true", help="leave a latched FAULT alone (default: RESET it)")
    parser.add_argument("--plot-only", metavar="SOAK_JSON", help="redraw soak.png from an earlier run's soak.json")
    args = parser.parse_args(argv)
    if args.plot_only:
        import json

        plot(json.loads(Path(args.plot_only).read_text(encoding="utf-8")), RESULTS_DIR / "soak.png")
        print(f"wrote {RESULTS_DIR / 'soak.png'}")
        return 0
    result = soak(args.minutes, args.sample_s, args.timeout_count, auto_reset=not args.no_reset)
    result["sample_s"] = args.sample_s
    path = write_result("soak", result)
    plot(result, RESULTS_DIR / "soak.png")
    summary = {k: v for k, v in result.items() if k not in ("samples", "supervisor_messages")}
    print(summary)
    print(f"wrote {path} and {RESULTS_DIR / 'soak.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
