"""Benchmark of the digital twin: its error figures over seeds and the cost of one plant cycle.

    python -m bench.bench_twin [--seeds 1-5] [--quick]

Writes bench/results/twin.json and prints a table. Quasi-static twin (sim.twin_check),
the paper's protocol with the shipped budget: no compensation, Kriging only, gratings A1-A3 +
Kriging, gratings A1-A6 + Kriging; docs/twin.md gives the reference model's figures
(0.581 / 0.165 / 0.072 / 0.039 mm mean over 10 seeds). --quick: no Kriging conditions.
"""

from __future__ import annotations

import os
import sys

if "--default-blas-threads" not in sys.argv:
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy: see bench_control

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from bench.common import write_result  # noqa: E402
from sim_devices.budget import load_budget  # noqa: E402
from sim_devices.twin import KR210Twin  # noqa: E402
from sim.twin_check import parse_seeds, run_check, run_compensated  # noqa: E402
from sim_devices.twin_plant import TwinAxisPlant  # noqa: E402

REFERENCE = {  # quasi-static reference model of the budget (docs/twin.md), 10 seeds: mean, max
    "none": (0.581, 1.01),
    "similarity": (0.165, 0.363),
    "feedback_kriging": (0.072, 0.183),
    "feedback_kriging_6": (0.039, 0.123),
}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", default="1-5")
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--default-blas-threads", action="store_true")
    args = parser.parse_args()
    budget = load_budget()
    seeds = parse_seeds(args.seeds)
    conditions = {"none": lambda s: run_check(budget, s)}
    if not args.quick:
        conditions.update(
            {
                "similarity": lambda s: run_compensated(budget, s),
                "feedback_kriging": lambda s: run_compensated(budget, s, (1, 2, 3)),
                "feedback_kriging_6": lambda s: run_compensated(budget, s, (1, 2, 3, 4, 5, 6)),
            }
        )
    results: dict[str, object] = {"budget": budget.source, "seeds": seeds, "conditions": {}}
    print(f"{'condition':<20} {'mean':>7} {'max':>7}   per seed (mean)            reference mean / max")
    for name, run in conditions.items():
        start = time.monotonic()
        rows = [run(seed).summary() for seed in seeds]
        means, maxes = [r["mean_mm"] for r in rows], [r["max_mm"] for r in rows]
        results["conditions"][name] = {  # type: ignore[index]
            "per_seed": rows,
            "mean_mm": float(np.mean(means)),
            "max_mm": float(np.mean(maxes)),
            "runtime_s": round(time.monotonic() - start, 2),
            "reference_mean_max_mm": REFERENCE[name],
        }
        per_seed = " ".join(f"{m:.3f}" for m in means)
        print(
            f"{name:<20} {np.mean(means):7.3f} {np.mean(maxes):7.3f}   {per_seed:<26} "
            f"{REFERENCE[name][0]} / {REFERENCE[name][1]}"
        )

    twin = KR210Twin(budget, seed=seeds[0])
    plant = TwinAxisPlant(twin)
    target = np.array([5.0, -70.0, 100.0, -3.0, 50.0, 4.0])
    n = 2000
    start_ns = time.perf_counter_ns()
    for _ in range(n):
        plant.step(target, 0.012)
    step_us = (time.perf_counter_ns() - start_ns) / n / 1e3
    start_ns = time.perf_counter_ns()
    for _ in range(n):
        plant.smr_base_mm()
    smr_us = (time.perf_counter_ns() - start_ns) / n / 1e3
    results["plant_step_us"] = round(step_us, 1)
    results["smr_truth_us"] = round(smr_us, 1)
    print(f"plant step {step_us:.1f} us, SMR truth {smr_us:.1f} us")
    path = write_result("twin", results)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
