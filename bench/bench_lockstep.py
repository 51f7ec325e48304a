"""What a lockstep cycle of the experiment costs, by how many gratings are read and how.

    python -m bench.bench_lockstep [--points 40]

Each row is one experiment session (sim.experiment_session.run_session: the
emulated controller in lockstep at 12 ms, the twin, a real gateway, E201 emulators on ptys
read by the real drivers) playing the same short point list (small moves around HOME, mode
"none"). Side by side in one run: no gratings (the floor: RSI, twin and loop only); three
and six gratings with held reads (the cell answers one read per device per cycle,
sim_devices.e201_lockstep: what the experiment runs); and the baseline before that, the
drivers polling freely at 2 kHz while the cell waits for two fresh reads (or one) per
cycle. Newer rows: the six E201 drivers in one host process, and the session pinned to one
CPU (as the experiment runs them). Per row: wall ms per cycle while the controller cycled
(start-up and shut-down excluded), the part of it virtual time was held for the devices
(the sensor barrier), and the machine's busy CPU per cycle between the first and the last
point (all processes: the experiment is bound by it when two sessions share two cores).
The machine is usually shared: each row records the load average. Writes
bench/results/lockstep.json.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path
from typing import Any

from bench.common import machine, write_result

#: (row name, grating joints, E201 poll Hz, fresh reads awaited per cycle, reads held per
#: cycle, E201 driver host ("": one process per adapter), pinned to one CPU)
ROWS = (
    ("no gratings (baseline)", (), 2000.0, 2, True, "", False),
    ("3 gratings, held reads", (1, 2, 3), 2000.0, 2, True, "", False),
    ("6 gratings, held reads", (1, 2, 3, 4, 5, 6), 2000.0, 2, True, "", False),
    ("6 gratings, held, one host", (1, 2, 3, 4, 5, 6), 2000.0, 2, True, "e201-adapters", False),
    ("6 gratings, held, one host, pinned", (1, 2, 3, 4, 5, 6), 2000.0, 2, True, "e201-adapters", True),
    ("3 gratings, held, one host, pinned", (1, 2, 3), 2000.0, 2, True, "e201-adapters", True),
    ("no gratings, pinned", (), 2000.0, 2, True, "", True),
    ("3 gratings, 2 kHz, 2 reads", (1, 2, 3), 2000.0, 2, False, "", False),
    ("6 gratings, 2 kHz, 2 reads", (1, 2, 3, 4, 5, 6), 2000.0, 2, False, "", False),
    ("3 gratings, 2 kHz, 1 read", (1, 2, 3), 2000.0, 1, False, "", False),
)


def _busy_ticks() -> int:
    """CPU time the whole machine spent busy (all CPUs, clock ticks; /proc/stat)."""
    with open("/proc/stat") as stat:
        values = [int(v) for v in stat.readline().split()[1:]]
    return sum(values) - values[3] - values[4]  # minus idle and iowait


def _points(n: int) -> tuple[tuple[float, ...], ...]:
    from control.robot_description import KR210_HOME_DEG

    points = []
    for k in range(n):
        q = list(KR210_HOME_DEG)
        q[0] += 0.5 * k  # short PTP moves: the cycles are mostly dwell and arrival, as at a pose
        q[1] += 0.3 * (k % 5)
        q[3] += 0.2 * (k % 3)
        points.append(tuple(q))
    return tuple(points)


def run_row(
    name: str,
    joints: tuple[int, ...],
    poll_hz: float,
    reads: int,
    held: bool,
    n_points: int,
    out: Path,
    host: str = "",
    pinned: bool = False,
) -> dict[str, Any]:
    from sim.experiment_session import SessionSpec, run_session

    points = _points(n_points)
    cpus = (min(os.sched_getaffinity(0)),) if pinned else ()
    spec = SessionSpec(
        name=name,
        out_dir=str(out),
        budget_path=None,
        seed=1,
        points_deg=points,
        point_names=tuple(f"P{k:03d}" for k in range(n_points)),
        run_kinds=("sampling",) * n_points,
        grating_paths={j: "e201-pty" for j in joints},
        mode="none",
        e201_poll_hz=poll_hz,
        sensor_sync_reads=reads,
        hold_e201_reads=held,
        e201_host=host,
        cpus=cpus,
    )
    marks: dict[int, int] = {}

    def progress(done: int) -> None:  # busy CPU of the machine between the first and the last point
        if done in (1, n_points):
            marks[done] = _busy_ticks()

    result = run_session(spec, progress)
    cycles = max(1, result.cycles)
    between = (result.measure_ipoc[-1] - result.measure_ipoc[0]) if len(result.measure_ipoc) > 1 else 0
    cpu_ms = (
        1e3 * (marks[n_points] - marks[1]) / os.sysconf("SC_CLK_TCK") / between
        if between > 0 and len(marks) == 2
        else None
    )
    return {
        "row": name,
        "gratings": len(joints),
        "poll_hz": poll_hz,
        "fresh_reads_per_cycle": reads,
        "reads_held": held,
        "e201_host": host or "per adapter",
        "pinned_cpus": list(cpus),
        "cycles": result.cycles,
        "late": result.late,
        "faulty": result.faulty,
        "startup_s": round(result.startup_s, 2),
        "wall_ms_per_cycle": round(1e3 * result.cycling_s / cycles, 3),
        "machine_cpu_ms_per_cycle": None if cpu_ms is None else round(cpu_ms, 3),
        "sensor_barrier_ms_per_cycle": round(1e3 * result.sensor_sync_wait_s / cycles, 3),
        "completed": result.completed,
        "loadavg_1min_after": round(os.getloadavg()[0], 2),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--points", type=int, default=40, help="points per session (default 40)")
    args = parser.parse_args()
    rows = []
    started = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="hilgw-bench-lockstep-") as tmp:
        for k, (name, joints, poll_hz, reads, held, host, pinned) in enumerate(ROWS):
            rows.append(run_row(name, joints, poll_hz, reads, held, args.points, Path(tmp) / f"row{k}", host, pinned))
            print(f"  {name}: {rows[-1]['wall_ms_per_cycle']:.2f} ms/cycle", flush=True)
    baseline = rows[0]["wall_ms_per_cycle"]
    for row in rows:
        row["vs_baseline"] = round(row["wall_ms_per_cycle"] / baseline, 2) if baseline else None
    path = write_result(
        "lockstep",
        {
            "machine": machine(),
            "points_per_session": args.points,
            "seconds": round(time.monotonic() - started, 1),
            "rows": rows,
        },
    )
    print(f"{'session':<38}{'ms/cycle':>10}{'x base':>8}{'CPU ms':>8}{'barrier ms':>12}{'late':>6}{'load':>6}")
    for row in rows:
        cpu = row["machine_cpu_ms_per_cycle"]
        print(
            f"{row['row']:<38}{row['wall_ms_per_cycle']:>10.2f}{row['vs_baseline']:>8}"
            f"{'-' if cpu is None else f'{cpu:.2f}':>8}{row['sensor_barrier_ms_per_cycle']:>12.2f}{row['late']:>6}"
            f"{row['loadavg_1min_after']:>6}"
        )
    print(f"written to {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
