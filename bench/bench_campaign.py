"""Benchmark of the campaign baselines on synthetic perturbed-robot data (no twin needed).

    python -m bench.bench_campaign [--seeds 1,2,3,4,5] [--quick] [--theta-per-axis]

Per seed: a SyntheticCell (control.campaign_synthetic: budget-sized geometry and SMR errors,
tracker 3.5 m away in its own frame, repeatability and tracker noise) measured at the
paper's protocol: 30 registration, 200 sample and 100 validation poses in the 500 x 1000 x
800 mm box, A/B/C within +/-15 deg, each set visited in random order from HOME. The
tracker frame is registered by a rigid best fit of the registration points, then given the
budget's [registration] residual (0.25 mm, 0.008 deg per axis, 1 sigma) as a real frame
construction has. Two scenarios:

- geometry: joint-placement errors only (what the LM model describes exactly);
- geometry_twist_lost_motion: plus A2/A3 gravity twist (0.01 deg) and the budget's lost
  motion (approach-direction dependent, 60 % of half the backlash), which no geometric
  model and no joint-angle-only Kriging can represent.

Conditions (error norm at the 100 validation points, mm): none, calibration (LM, 27
parameters), calibration_kriging (LM + Kriging on its residuals), kriging (joint angles,
the paper's error similarity), kriging_edges (samples include the box corners/edges),
kriging_approach (approach direction of all six joints as extra inputs). Kriging settings:
[kriging] of the budget (linear trend, theta in [1e-3, 1e2], 30 starts), one shared theta.
Writes bench/results/campaign.json and prints the table (mean over seeds, average and worst
max). Fit times are given as wall clock and as this process's CPU time (the machine is shared:
wall clock grows with the load, CPU time much less).
"""

from __future__ import annotations

import os
import sys

if "--default-blas-threads" not in sys.argv:
    os.environ.setdefault(
        "OPENBLAS_NUM_THREADS", "1"
    )  # a 200 x 200 Cholesky is much slower with threads on 2 shared cores

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from bench.common import write_result  # noqa: E402
from control.error_model_fit import KrigingSettings, fit_error_model, kriging_inputs, validate
from control.joint_table_fit import CalibratedErrorModel, geometric_calibration
from control.pose_plan import approach_directions, plan_poses
from control.registration import RigidTransform, error_stats, measurement_errors, register_frames
from control.campaign_synthetic import SyntheticCell  # noqa: E402
from control.kinematics import Robot  # noqa: E402
from control.robot_description import KR210_HOME_DEG, kr210_r2700_extra_description, x_normal_tool  # noqa: E402
from control.rotations import rpy_to_matrix  # noqa: E402

BOX = dict(
    box_center_mm=[1900.0, 0.0, 1000.0],
    box_size_mm=[500.0, 1000.0, 800.0],
    nominal_abc_deg=[0.0, 70.0, 0.0],
    abc_halfrange_deg=15.0,
)
N_REGISTRATION, N_SAMPLES, N_VALIDATION = 30, 200, 100
REGISTRATION_RESIDUAL = (0.25, 0.008)  # [registration] residual_trans_mm, residual_rot_deg
CONDITIONS = ("none", "calibration", "calibration_kriging", "kriging", "kriging_edges", "kriging_approach")
SCENARIOS = {"geometry": False, "geometry_twist_lost_motion": True}


def run_seed(nominal: Robot, seed: int, non_geometric: bool, settings: KrigingSettings) -> dict:
    rng = np.random.default_rng(1000 + seed)
    cell = SyntheticCell.draw(nominal.description, seed, non_geometric=non_geometric)
    home = np.asarray(KR210_HOME_DEG)

    def visit(n: int, coverage: str = "random"):
        plan = plan_poses(nominal, n, rng=rng, coverage=coverage, **BOX)
        q = plan.q_deg[rng.permutation(n)]
        approach = approach_directions(q, home)
        return q, approach, cell.measure(q, approach, rng)

    q_r, _, m_r = visit(N_REGISTRATION)
    registration = register_frames(nominal.fk_batch(q_r)[0], m_r)
    residual = RigidTransform(
        rpy_to_matrix(rng.normal(0, REGISTRATION_RESIDUAL[1], 3)), rng.normal(0, REGISTRATION_RESIDUAL[0], 3)
    )
    to_base = RigidTransform.from_matrix(residual.matrix @ registration.transform.matrix)
    q_s, a_s, m_s = visit(N_SAMPLES)
    q_e, a_e, m_e = visit(N_SAMPLES, "edges")
    q_v, a_v, m_v = visit(N_VALIDATION)
    base_s, base_e, base_v = to_base.apply(m_s), to_base.apply(m_e), to_base.apply(m_v)
    e_s = measurement_errors(nominal, q_s, base_s)
    e_e = measurement_errors(nominal, q_e, base_e)
    e_v = measurement_errors(nominal, q_v, base_v)

    out: dict = {"registration_rms_mm": registration.rms_mm, "fit_s": {}, "fit_cpu_s": {}}
    clock = _Clock(out)
    errors: dict[str, np.ndarray] = {"none": validate(None, q_v, e_v).residual_norm_mm}

    with clock("kriging"):
        kriging = fit_error_model(q_s, e_s, settings)
    errors["kriging"] = validate(kriging, q_v, e_v).residual_norm_mm

    with clock("kriging_edges"):
        kriging_edges = fit_error_model(q_e, e_e, settings)
    errors["kriging_edges"] = validate(kriging_edges, q_v, e_v).residual_norm_mm

    approach_settings = KrigingSettings(**{**settings.__dict__, "approach_joints": (1, 2, 3, 4, 5, 6)})
    with clock("kriging_approach"):
        kriging_approach = fit_error_model(q_s, e_s, approach_settings, approach=a_s)
    errors["kriging_approach"] = validate(
        kriging_approach, q_v, e_v, inputs=kriging_inputs(q_v, a_v, approach_settings.approach_joints)
    ).residual_norm_mm

    with clock("calibration"):
        calibration = geometric_calibration(nominal, q_s, base_s)
    out["calibration_parameters"] = len(calibration.parameter_names)
    out["calibration_sample_residual_mean_mm"] = calibration.stats["mean_mm"]
    errors["calibration"] = validate(CalibratedErrorModel(nominal, calibration), q_v, e_v).residual_norm_mm

    with clock("calibration_kriging", add="calibration"):
        residual_model = fit_error_model(q_s, calibration.residual_mm, settings)
    errors["calibration_kriging"] = validate(
        CalibratedErrorModel(nominal, calibration, residual_model), q_v, e_v
    ).residual_norm_mm

    out["conditions"] = {key: {k: v for k, v in error_stats(errors[key]).items() if k != "n"} for key in CONDITIONS}
    return out


class _Clock:
    """Context manager factory: wall-clock and process CPU seconds of a block into out."""

    def __init__(self, out: dict) -> None:
        self.out = out

    def __call__(self, key: str, add: str | None = None) -> "_Clock":
        self.key, self.add = key, add
        return self

    def __enter__(self) -> None:
        self.t0, self.c0 = time.perf_counter(), time.process_time()

    def __exit__(self, *exc) -> None:
        wall, cpu = time.perf_counter() - self.t0, time.process_time() - self.c0
        if self.add:  # LM + residual Kriging: include the LM fit
            wall += self.out["fit_s"][self.add]
            cpu += self.out["fit_cpu_s"][self.add]
        self.out["fit_s"][self.key], self.out["fit_cpu_s"][self.key] = wall, cpu


def summarise(per_seed: dict[int, dict]) -> dict:
    summary = {}
    for key in CONDITIONS:
        rows = [r["conditions"][key] for r in per_seed.values()]
        summary[key] = {
            "mean_mm": float(np.mean([r["mean_mm"] for r in rows])),
            "max_mm_avg": float(np.mean([r["max_mm"] for r in rows])),
            "max_mm_worst": float(np.max([r["max_mm"] for r in rows])),
            "p95_mm": float(np.mean([r["p95_mm"] for r in rows])),
            "mean_mm_range": [float(np.min([r["mean_mm"] for r in rows])), float(np.max([r["mean_mm"] for r in rows]))],
        }
        fits = [r["fit_s"][key] for r in per_seed.values() if key in r["fit_s"]]
        if fits:
            summary[key]["fit_s_avg"] = float(np.mean(fits))
            summary[key]["fit_cpu_s_avg"] = float(np.mean([r["fit_cpu_s"][key] for r in per_seed.values()]))
    return summary


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", default="1,2,3,4,5", help="comma-separated seeds (default 1..5)")
    parser.add_argument(
        "--quick", action="store_true", help="5 optimiser starts instead of 30 (faster, for a smoke run)"
    )
    parser.add_argument(
        "--theta-per-axis", action="store_true", help="one Kriging theta per axis instead of a shared one"
    )
    parser.add_argument("--default-blas-threads", action="store_true", help="leave OPENBLAS_NUM_THREADS alone")
    args = parser.parse_args()
    seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    settings = KrigingSettings(n_starts=5 if args.quick else 30, shared_theta=not args.theta_per_axis)
    nominal = Robot(kr210_r2700_extra_description(x_normal_tool((100.0, 50.0, 300.0))))
    result: dict = {
        "protocol": {
            "registration": N_REGISTRATION,
            "samples": N_SAMPLES,
            "validation": N_VALIDATION,
            **BOX,
            "registration_residual_sigma": {"trans_mm": REGISTRATION_RESIDUAL[0], "rot_deg": REGISTRATION_RESIDUAL[1]},
        },
        "kriging_settings": {**settings.__dict__},
        "seeds": seeds,
        "scenarios": {},
    }
    started = time.perf_counter()
    for scenario, non_geometric in SCENARIOS.items():
        per_seed = {}
        for seed in seeds:
            t0 = time.perf_counter()
            per_seed[seed] = run_seed(nominal, seed, non_geometric, settings)
            print(
                f"{scenario} seed {seed}: "
                + ", ".join(
                    f"{k} {v['mean_mm']:.3f}/{v['max_mm']:.3f}" for k, v in per_seed[seed]["conditions"].items()
                )
                + f"  ({time.perf_counter() - t0:.1f} s)",
                flush=True,
            )
        result["scenarios"][scenario] = {
            "summary": summarise(per_seed),
            "per_seed": {str(k): v for k, v in per_seed.items()},
        }
    result["runtime_s"] = time.perf_counter() - started
    path = write_result("campaign", result)
    for scenario, data in result["scenarios"].items():
        print(f"\n{scenario} (seeds {seeds}; mm over {N_VALIDATION} validation points)")
        print(f"{'condition':>22} {'mean':>7} {'max avg':>8} {'max worst':>9} {'p95':>7} {'fit s':>7} {'cpu s':>7}")
        for key, s in data["summary"].items():
            fit = f"{s['fit_s_avg']:7.2f} {s['fit_cpu_s_avg']:7.2f}" if "fit_s_avg" in s else f"{'-':>7} {'-':>7}"
            print(
                f"{key:>22} {s['mean_mm']:7.3f} {s['max_mm_avg']:8.3f} "
                f"{s['max_mm_worst']:9.3f} {s['p95_mm']:7.3f} {fit}"
            )
    print(f"\nwrote {path} ({result['runtime_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
