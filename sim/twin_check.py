"""Self-check of the twin: its uncompensated error under the paper's protocol, quasi-statically.

Per seed: a fresh twin, random poses in the [protocol] box (KUKA A, B, C of the SMR frame
within +/- abc_halfrange_deg of nominal_abc_deg, IK on the nominal robot), visited in random
order (so each joint's approach direction is random). The tracker frame is registered as
[registration] says: a rigid best fit of nominal vs measured SMR positions on n_points poses
measured in the same mode, then the budget's construction residual. The error of a
validation pose is the norm of (registered measurement - nominal SMR position).

    python -m sim.twin_check --seeds 1-5 [--budget FILE] [--gratings 1,2,3] [--kriging]

--kriging adds the paper's compensation (run_compensated: Kriging fitted on n_samples
registered sample errors, validation poses commanded through the error mapping). This is
not the experiment (no RSI, no per-cycle loop): it checks that the twin is as wrong, and as
correctable, as the quasi-static reference of this budget says it should be (docs/twin.md).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from typing import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from control.joints import checked_joint_number, joint_index
from control.robot_description import KR210_HOME_DEG
from sim_devices.budget import ErrorBudget, load_budget
from sim_devices.tracker import EmulatedTracker
from sim_devices.twin import ErrorSources, KR210Twin, QuasiStaticSession


def box_poses(twin: KR210Twin, n: int, rng: np.random.Generator, max_tries: int = 50) -> NDArray[np.float64]:
    """n random reachable poses (joint angles, deg) of the [protocol] box and orientations."""
    p = twin.budget.protocol
    centre, size = np.asarray(p.box_center_mm), np.asarray(p.box_size_mm)
    seed_q = twin.nominal.ik(centre, abc_deg=p.nominal_abc_deg, q_seed_deg=(0.0, -60.0, 100.0, 0.0, 50.0, 0.0))
    if not seed_q.success:
        raise RuntimeError(f"the box centre {centre.tolist()} is not reachable: {seed_q.reason}")
    poses = []
    while len(poses) < n:
        for _ in range(max_tries):
            position = centre + (rng.uniform(size=3) - 0.5) * size
            abc = np.asarray(p.nominal_abc_deg) + rng.uniform(-1.0, 1.0, 3) * p.abc_halfrange_deg
            result = twin.nominal.ik(position, abc_deg=abc, q_seed_deg=seed_q.q_deg)
            if result.success:
                poses.append(result.q_deg)
                break
        else:
            raise RuntimeError(
                f"no reachable pose in {max_tries} tries (box {centre.tolist()} +/- {(size / 2).tolist()})"
            )
    return np.array(poses)


def rigid_best_fit(source_mm: ArrayLike, target_mm: ArrayLike) -> NDArray[np.float64]:
    """4x4 rigid T minimising sum |T source - target|^2 (Kabsch / Horn)."""
    src, dst = np.asarray(source_mm, float), np.asarray(target_mm, float)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or src.shape[0] < 3:
        raise ValueError(f"need two m x 3 point sets (m >= 3) of the same shape, got {src.shape} and {dst.shape}")
    cs, cd = src.mean(axis=0), dst.mean(axis=0)
    u, _, vt = np.linalg.svd((src - cs).T @ (dst - cd))
    d = np.sign(np.linalg.det(vt.T @ u.T))
    rotation = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    out = np.eye(4)
    out[:3, :3] = rotation
    out[:3, 3] = cd - rotation @ cs
    return out


def _apply(transform: NDArray[np.float64], points: NDArray[np.float64]) -> NDArray[np.float64]:
    return points @ transform[:3, :3].T + transform[:3, 3]


@dataclass(frozen=True)
class CheckResult:
    seed: int
    errors_mm: NDArray[np.float64]  # registered, per validation point
    ideal_errors_mm: NDArray[np.float64]  # rigid best fit over the validation points themselves (NaN: n/a)

    def summary(self) -> dict[str, float]:
        e, i = self.errors_mm, self.ideal_errors_mm
        return {
            "seed": self.seed,
            "mean_mm": float(e.mean()),
            "max_mm": float(e.max()),
            "min_mm": float(e.min()),
            "ideal_fit_mean_mm": float(i.mean()),
            "ideal_fit_max_mm": float(i.max()),
        }


def run_check(
    budget: ErrorBudget, seed: int, feedback_joints: Sequence[int] = (), sources: ErrorSources = ErrorSources()
) -> CheckResult:
    """Registration poses, then validation poses, on one quasi-static twin (see module doc)."""
    twin = KR210Twin(budget, seed=seed, sources=sources)
    rng = twin.budget.rng("protocol_poses")
    reg = twin.budget.registration
    calibrations = twin.calibrate_gratings(feedback_joints) if feedback_joints else None
    session = QuasiStaticSession(twin, KR210_HOME_DEG)
    tracker = EmulatedTracker(twin)

    def visit(poses: NDArray[np.float64], run: str, joints: Sequence[int] = feedback_joints) -> NDArray[np.float64]:
        twin.set_run(run)
        for q in poses:
            pose = session.move_to(q, joints, calibrations=calibrations)
            tracker.measure(pose.smr_base_mm)
        return tracker.positions_mm()[-len(poses) :]

    reg_poses = box_poses(twin, reg.n_points, rng)
    val_poses = box_poses(twin, budget.protocol.n_validation, rng)
    nominal_reg = twin.nominal.fk_batch(reg_poses)[0]
    nominal_val = twin.nominal.fk_batch(val_poses)[0]
    # per_mode: the frame is built in the mode it is used in; otherwise open loop.
    measured_reg = visit(reg_poses, "sampling", feedback_joints if reg.per_mode else ())
    frame = twin.registration_frame(rigid_best_fit(nominal_reg, measured_reg))
    measured_val = visit(val_poses, "validation")
    registered = _apply(np.linalg.inv(frame), measured_val)
    errors = np.linalg.norm(registered - nominal_val, axis=1)
    ideal = _apply(np.linalg.inv(rigid_best_fit(nominal_val, measured_val)), measured_val)
    return CheckResult(seed, errors, np.linalg.norm(ideal - nominal_val, axis=1))


def run_compensated(
    budget: ErrorBudget, seed: int, feedback_joints: Sequence[int] = (), kriging_starts: int | None = None
) -> CheckResult:
    """The paper's pipeline on the quasi-static twin: registration (same mode), n_samples
    sample poses -> universal Kriging of the registered error in joint space ([kriging]),
    then each validation pose commanded with the paper's error mapping (least squares on
    A1-A3 with the nominal Jacobian; with gratings, their targets move the same way).
    A reference for the experiment, not the experiment: no RSI, no per-cycle loop."""
    from control.kriging import Kriging  # the compensation's own code, only here

    twin = KR210Twin(budget, seed=seed)
    rng = twin.budget.rng("protocol_poses")
    p, k = twin.budget.protocol, twin.budget.kriging
    calibrations = twin.calibrate_gratings(feedback_joints) if feedback_joints else None
    session = QuasiStaticSession(twin, KR210_HOME_DEG)
    tracker = EmulatedTracker(twin)

    def visit(
        q: NDArray[np.float64], target: NDArray[np.float64] | None = None, joints: Sequence[int] = feedback_joints
    ) -> NDArray[np.float64]:
        goal = q if target is None else target
        targets = {j: float(goal[joint_index(j)]) for j in joints}
        pose = session.move_to(goal, joints, grating_target_deg=targets, calibrations=calibrations)
        return np.asarray(tracker.measure(pose.smr_base_mm).xyz_mm)

    reg_poses = box_poses(twin, twin.budget.registration.n_points, rng)
    sample_poses = box_poses(twin, p.n_samples, rng)
    val_poses = box_poses(twin, p.n_validation, rng)
    twin.set_run("sampling")
    reg_joints = feedback_joints if twin.budget.registration.per_mode else ()
    measured_reg = np.array([visit(q, joints=reg_joints) for q in reg_poses])
    frame_inv = np.linalg.inv(
        twin.registration_frame(rigid_best_fit(twin.nominal.fk_batch(reg_poses)[0], measured_reg))
    )
    measured = np.array([visit(q) for q in sample_poses])
    errors = _apply(frame_inv, measured) - twin.nominal.fk_batch(sample_poses)[0]
    model = Kriging(regression=k.trend, theta_bounds=k.theta_bounds, n_starts=kriging_starts or k.n_starts, seed=0)
    model.fit(sample_poses, errors)
    twin.set_run("validation")
    out = []
    for q in val_poses:
        jacobian = twin.nominal.position_jacobian(q)[:, :3]
        dq = np.zeros(6)
        dq[:3] = np.linalg.lstsq(jacobian, -model.predict(q), rcond=None)[0]
        p_base = _apply(frame_inv, visit(q, q + dq)[None, :])[0]
        out.append(np.linalg.norm(p_base - twin.nominal.fk(q)[0]))
    result = np.array(out)
    return CheckResult(seed, result, np.full_like(result, np.nan))  # no registration-free figure


def parse_seeds(text: str) -> list[int]:
    """Seeds from a list like '1-5' or '1,3,7'."""
    out: list[int] = []
    for part in text.split(","):
        if "-" in part:
            lo, hi = (int(v) for v in part.split("-", 1))
            out.extend(range(lo, hi + 1))
        elif part.strip():
            out.append(int(part))
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--budget", default=None, help="budget TOML (default: the shipped one)")
    parser.add_argument("--seeds", default="1-5", help="seeds, e.g. 1-5 or 1,3,7 (default 1-5)")
    parser.add_argument("--gratings", default="", help="joints held by gratings, e.g. 1,2,3 (default: none)")
    parser.add_argument(
        "--kriging",
        action="store_true",
        help="compensate with Kriging as the paper does (sampling, fit, corrected validation)",
    )
    parser.add_argument(
        "--kriging-starts", type=int, default=None, help="optimiser starts (default [kriging] n_starts)"
    )
    parser.add_argument("--json", action="store_true", help="print the figures as JSON")


def run(args: argparse.Namespace) -> int:
    try:  # typed 1-based (A1..A6): 0 or 7 is refused, not shifted to a neighbouring axis
        joints = tuple(checked_joint_number(int(j)) for j in args.gratings.split(",") if j.strip())
    except ValueError as exc:
        print(f"hilgw sim twin-check: --gratings {args.gratings!r}: {exc}", file=sys.stderr)
        return 2
    budget = load_budget(args.budget)
    start = time.monotonic()
    if args.kriging:
        rows = [
            run_compensated(budget, seed, joints, args.kriging_starts).summary() for seed in parse_seeds(args.seeds)
        ]
    else:
        rows = [run_check(budget, seed, joints).summary() for seed in parse_seeds(args.seeds)]
    if args.json:
        print(json.dumps(rows, indent=2))
    else:
        mode = f"gratings A{',A'.join(map(str, joints))}" if joints else "no gratings"
        mode += ", Kriging" if args.kriging else ", no Kriging"
        print(f"{mode}, budget {budget.source}; mm over {budget.protocol.n_validation} validation points")
        print(f"{'seed':>4} {'mean':>7} {'max':>7} {'min':>7} {'ideal-fit mean':>15}")
        for r in rows:
            ideal = "-" if np.isnan(r["ideal_fit_mean_mm"]) else f"{r['ideal_fit_mean_mm']:.3f}"
            print(f"{r['seed']:>4} {r['mean_mm']:7.3f} {r['max_mm']:7.3f} {r['min_mm']:7.3f} {ideal:>15}")
        means = [r["mean_mm"] for r in rows]
        maxes = [r["max_mm"] for r in rows]
        print(
            f"over seeds: mean {np.mean(means):.3f} ({min(means):.3f}-{max(means):.3f}), "
            f"max {np.mean(maxes):.3f} ({min(maxes):.3f}-{max(maxes):.3f}); {time.monotonic() - start:.1f} s"
        )
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sim.twin_check", description=__doc__.split("\n\n")[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
