"""What a lockstep cycle of the experiment costs, by how many gratings are read and how.

    python -m bench.bench_lockstep [--points 40]

Each row is one experiment session (gateway.sim.experiment_session.run_session: the
emulated controller in lockstep at 12 ms, the twin, a real gateway, E201 emulators on ptys
read by the real drivers) playing the same short point list (small moves around HOME, mode
"none"). Side by side in one run: no gratings (the floor: RSI, twin and loop only); three
and six gratings with held reads (the cell answers one read per device per cycle,
sim_devices.e201_lockstep: what the experiment runs); and the baseline before that, the
drivers polling freely at 2 kHz while the cell waits for two fresh reads (or one) per
cycle. Per row: wall ms per cycle while the controller cycled (start-up and shut-down
excluded) and the part of it virtual time was held for the devices (the sensor barrier).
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

#: (row name, grating joints, E201 poll Hz, fresh reads awaited per cycle, reads held per cycle)
ROWS = (
    ("no gratings (baseline)", (), 2000.0, 2, True),
    ("3 gratings, held reads", (1, 2, 3), 2000.0, 2, True),
    ("6 gratings, held reads", (1, 2, 3, 4, 5, 6), 2000.0, 2, True),
    ("3 gratings, 2 kHz, 2 reads", (1, 2, 3), 2000.0, 2, False),
    ("6 gratings, 2 kHz, 2 reads", (1, 2, 3, 4, 5, 6), 2000.0, 2, False),
    ("3 gratings, 2 kHz, 1 read", (1, 2, 3), 2000.0, 1, False),
)


def _points(n: int) -> tuple[tuple[float, ...], ...]:
    from gateway.sim.experiment_session import HOME_DEG

    points = []
    for k in range(n):
        q = list(HOME_DEG)
        q[0] += 0.5 * k  # short PTP moves: the cycles are mostly dwell and arrival, as at a pose
        q[1] += 0.3 * (k % 5)
        q[3] += 0.2 * (k % 3)
        points.append(tuple(q))
    return tuple(points)


def run_row(name: str, joints: tuple[int, ...], poll_hz: float, reads: int, held: bool, n_points: int,
            out: Path) -> dict[str, Any]:
    from gateway.sim.experiment_session import SessionSpec, run_session

    points = _points(n_points)
    spec = SessionSpec(name=name, out_dir=str(out), budget_path=None, seed=1, points_deg=points,
                       point_names=tuple(f"P{k:03d}" for k in range(n_points)), run_kinds=("sampling",) * n_points,
                       grating_paths={j: "e201-pty" for j in joints}, mode="none", e201_poll_hz=poll_hz,
                       sensor_sync_reads=reads, hold_e201_reads=held)
    result = run_session(spec)
    cycles = max(1, result.cycles)
    return {"row": name, "gratings": len(joints), "poll_hz": poll_hz, "fresh_reads_per_cycle": reads,
            "reads_held": held,
            "cycles": result.cycles, "late": result.late, "faulty": result.faulty,
            "startup_s": round(result.startup_s, 2), "wall_ms_per_cycle": round(1e3 * result.cycling_s / cycles, 3),
            "sensor_barrier_ms_per_cycle": round(1e3 * result.sensor_sync_wait_s / cycles, 3),
            "completed": result.completed,
            "loadavg_1min_after": round(os.getloadavg()[0], 2)}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--points", type=int, default=40, help="points per session (default 40)")
    args = parser.parse_args()
    rows = []
    started = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="hilgw-bench-lockstep-") as tmp:
        for k, (name, joints, poll_hz, reads, held) in enumerate(ROWS):
            rows.append(run_row(name, joints, poll_hz, reads, held, args.points, Path(tmp) / f"row{k}"))
            print(f"  {name}: {rows[-1]['wall_ms_per_cycle']:.2f} ms/cycle", flush=True)
    baseline = rows[0]["wall_ms_per_cycle"]
    for row in rows:
        row["vs_baseline"] = round(row["wall_ms_per_cycle"] / baseline, 2) if baseline else None
    path = write_result("lockstep", {"machine": machine(), "points_per_session": args.points,
                                     "seconds": round(time.monotonic() - started, 1), "rows": rows})
    print(f"{'session':<30}{'ms/cycle':>10}{'x base':>8}{'barrier ms':>12}{'late':>6}{'load':>6}")
    for row in rows:
        print(f"{row['row']:<30}{row['wall_ms_per_cycle']:>10.2f}{row['vs_baseline']:>8}"
              f"{row['sensor_barrier_ms_per_cycle']:>12.2f}{row['late']:>6}"
              f"{row['loadavg_1min_after']:>6}")
    print(f"written to {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
