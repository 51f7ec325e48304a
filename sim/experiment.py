"""`hilgw sim experiment`: the seed paper's experiment on the digital twin, through the real stack.

Every measurement comes from a session (sim.experiment_session): the emulated KUKA
controller plays a point program over RSI/UDP against a real gateway (loop, driver hosts,
trace writer), the gratings are read by the real drivers over emulated devices, the
emulated tracker writes the CSV a campaign imports. Between sessions this module does what
a commissioning engineer does with `hilgw campaign`: register the tracker frame, calibrate
the gratings from the traced readings, fit the Kriging models, and finally compare.

Sessions (one gateway start each; independent ones run in parallel, `--jobs`):

    open         mode none, no gratings: registration + sample + validation poses
    similarity   mode similarity (Kriging of open's sample errors), no gratings: validation
    calibration  mode none, gratings of --gratings read: each of those joints steps
                 calib_steps x 1 deg from the mastering pose
    calibration_w  the same for the other joints of the six-grating set (runs beside it)
    feedback_G   mode feedback (calibrated gratings G): registration + sample poses
    fk_G         mode feedback+kriging (Kriging of feedback_G's errors): validation

for G = --gratings (default A1-A3, the paper) and all six joints. The registration frame is
built in the mode it is used in (budget [registration] per_mode): open's for none and
similarity, feedback_G's for fk_G. Baselines computed from open's samples without another
run: Levenberg-Marquardt geometric calibration, and LM + Kriging of its residuals (their
rows give the residual a perfect execution of the predicted correction would leave).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Sequence, TextIO

import numpy as np

from control.error_model_fit import fit_error_model, validate
from control.joint_table_fit import CalibratedErrorModel, geometric_calibration
from control.pose_plan import approach_directions, plan_poses
from control.registration import Registration, RigidTransform, measurement_errors, register_frames
from control.grating_cal import calibrate_grating, save_calibrations
from control.joints import JOINT_NUMBERS, joint_index
from control.robot_description import KR210_HOME_DEG
from campaign.files import SHIPPED_BUDGET, load_campaign_settings, plan_table, write_plan_csv
from campaign.report import write_report
from sim.experiment_report import most_corrected_pose, print_table, session_summaries
from sim.experiment_schedule import (
    ExperimentError,
    SessionJob,
    SessionProgress,
    critical_path_order,
    run_sessions,
)
from sim.experiment_session import SessionResult, SessionSpec, grating_counts_at
from gateway.trace.read import read_trace

#: Device path of each grating joint: "e201" puts every grating on an E201 over a pty (one
#: USB-serial adapter per readhead); "mixed" spreads them over every path the product reads.
PATH_SETS = {
    "e201": {j: "e201-pty" for j in JOINT_NUMBERS},
    "e201-tcp": {j: "e201-tcp" for j in JOINT_NUMBERS},  # E201 behind a serial device server
    "mixed": {1: "e201-pty", 2: "cia406", 3: "modbus", 4: "biss-can", 5: "e201-tcp", 6: "e201-tcp"},
}
ALL_JOINTS = (1, 2, 3, 4, 5, 6)
PAPER_KP = 0.05  # the paper's PD gain per 12 ms cycle (the gateway's default)
#: Beyond the paper: the approach direction of joints as Kriging inputs (lost motion depends
#: on it). Without gratings all six joints; with gratings on A1-A3 (which take out their own
#: lost motion) the wrist joints.
APPROACH_CONDITIONS = {"similarity_approach": ALL_JOINTS, "feedback_kriging_approach": (4, 5, 6)}
CONDITION_ORDER = (
    "none",
    "similarity",
    "similarity_approach",
    "feedback_kriging",
    "feedback_kriging_approach",
    "feedback_kriging_6",
    "lm_calibration",
    "lm_kriging",
)


@dataclass
class ExperimentOptions:
    budget: str | None = None
    seed: int = 1
    samples: int | None = None  # None: the budget's [protocol] n_samples
    validation: int | None = None
    registration: int | None = None
    cycle_ms: int = 12
    gratings: tuple[int, ...] = (1, 2, 3)
    six: bool = True  # also run feedback_kriging with gratings on all six joints
    paths: str = "e201"
    realtime: bool = False
    jobs: int = 2
    calib_steps: int | None = None  # None: the budget's [gratings] calib_steps
    out: str = "experiment-out"
    kriging_starts: int | None = None
    baselines: bool = True
    approach: bool = True  # also the conditions with approach-direction inputs
    coverage: str = "edges"  # sample plan: "edges" puts a fifth of the samples on the box's corners and edges
    poll_hz: float = 2000.0  # the gateway's E201 poll rate
    sensor_sync_reads: int = 2  # lockstep: fresh device reads awaited per cycle (0: none)
    # PD gain kp (per 12 ms) of A4-A6 where they carry gratings. The paper's 0.05 is for
    # A1-A3; the wrists, with full backlash and little load, creep across it at kp e.
    wrist_kp: float = 0.15
    pin: bool = True  # each running session on its own CPU (as far as there are CPUs)


# --- planning ---------------------------------------------------------------------------------


def _plans(options: ExperimentOptions, settings: Any, robot: Any) -> dict[str, Any]:
    """Registration, sample and validation poses as `hilgw campaign plan` makes them."""
    protocol = settings.protocol
    rng = np.random.default_rng(options.seed)
    counts = {
        "registration": options.registration or settings.registration_points,
        "samples": options.samples or protocol["n_samples"],
        "validation": options.validation or protocol["n_validation"],
    }
    box = {key: protocol[key] for key in ("box_center_mm", "box_size_mm", "nominal_abc_deg", "abc_halfrange_deg")}
    plans = {}
    for set_name, prefix in (("registration", "R"), ("samples", "S"), ("validation", "V")):
        # Validation poses stay uniform in the box; with "edges" coverage the samples also reach
        # its corners, so that no validation pose needs the model to extrapolate.
        coverage = options.coverage if set_name == "samples" else "random"
        plan = plan_poses(robot, counts[set_name], rng=rng, coverage=coverage, **box)
        plans[set_name] = plan.reordered(rng.permutation(len(plan)), name_prefix=prefix)  # random approach sides
    return plans


def calibration_points(
    joints: Sequence[int], start_deg: Sequence[float], steps: int, step_deg: float
) -> tuple[list[tuple[float, ...]], list[str], list[int]]:
    """The paper's grating calibration: each joint alone steps `steps` x `step_deg` from the
    start pose (steps + 1 readings). Returns points, names and the joint of each point."""
    points, names, owners = [], [], []
    for joint in joints:
        for k in range(steps + 1):
            q = list(start_deg)
            q[joint_index(joint)] += k * step_deg
            points.append(tuple(q))
            names.append(f"C{joint}_{k:03d}")
            owners.append(joint)
    return points, names, owners


# --- the run ----------------------------------------------------------------------------------


class Experiment:
    """Plans, runs the sessions, analyses; `run()` returns the results document."""

    def __init__(self, options: ExperimentOptions, out: TextIO | None = None) -> None:
        from campaign.cli import nominal_robot
        from sim_devices.budget import load_budget
        from sim_devices.twin import KR210Twin

        if options.cycle_ms not in (4, 12):
            raise ExperimentError(f"--cycle-ms {options.cycle_ms}: RSI runs at 4 or 12 ms")
        bad = [j for j in options.gratings if j not in ALL_JOINTS]
        if bad or not options.gratings or len(set(options.gratings)) != len(options.gratings):
            raise ExperimentError(f"--gratings {options.gratings}: expected distinct joints from 1..6")
        if not options.wrist_kp >= 0:
            raise ExperimentError(f"--wrist-kp {options.wrist_kp}: expected a gain >= 0")
        if options.paths not in PATH_SETS:
            raise ExperimentError(f"--paths {options.paths!r}: expected one of {', '.join(PATH_SETS)}")
        self.options = options
        self.out = out if out is not None else sys.stdout  # looked up now: a caller may have replaced it
        self.budget_path = str(options.budget) if options.budget else str(SHIPPED_BUDGET)
        self.settings = load_campaign_settings(self.budget_path)
        self.budget = load_budget(self.budget_path, seed=options.seed)
        self.twin = KR210Twin(self.budget)  # the orchestrator's copy: registration residual only
        self.robot = nominal_robot(self.settings.smr_mm)
        self.kriging = self.settings.kriging
        if options.kriging_starts:
            self.kriging = replace(
                self.kriging,
                n_starts=options.kriging_starts,
                n_screen=max(self.kriging.n_screen, options.kriging_starts),
            )
        n_inputs = 6 + (max(len(j) for j in APPROACH_CONDITIONS.values()) if options.approach else 0)
        n_terms = {"constant": 1, "linear": 1 + n_inputs, "quadratic": (n_inputs + 1) * (n_inputs + 2) // 2}[
            self.kriging.trend
        ]
        n_samples = options.samples or self.settings.protocol["n_samples"]
        if n_samples < 2 * n_terms:
            raise ExperimentError(
                f"--samples {n_samples}: a {self.kriging.trend} Kriging on {n_inputs} inputs needs at "
                f"least {2 * n_terms} sample poses" + (" (--no-approach: 6 inputs)" if options.approach else "")
            )
        # Absolute: each session's cell file names the models and calibrations it uses, and a
        # cell file resolves relative paths against its own directory, not ours.
        self.out_dir = Path(options.out).resolve()
        self.plans = _plans(options, self.settings, self.robot)
        self.grating_sets = {"": tuple(sorted(options.gratings))}
        if options.six and tuple(sorted(options.gratings)) != ALL_JOINTS:
            self.grating_sets["_6"] = ALL_JOINTS
        self.frames: dict[str, Registration] = {}
        self.errors: dict[str, np.ndarray] = {}
        self.extra_rows: dict[str, dict[str, Any]] = {}
        self.calibrations: dict[str, Any] = {}
        self._calibration_owners: dict[str, list[int]] = {}  # per calibration session
        self._calibration_reports: dict[int, Any] = {}  # joint -> CalibrationReport
        self._calibration_lock = threading.Lock()  # two calibration sessions may be analysed at once
        self.fit_notes: dict[str, dict[str, Any]] = {}

    # -- sessions ---------------------------------------------------------------------------
    def _spec(self, name: str, sets: Sequence[str], kinds: Sequence[str], **kwargs: Any) -> SessionSpec:
        q = np.vstack([self.plans[s].q_deg for s in sets])
        names = [n for s in sets for n in self.plans[s].names]
        run_kinds = [k for s, k in zip(sets, kinds) for _ in range(len(self.plans[s]))]
        return self._make_spec(name, [tuple(map(float, row)) for row in q], names, run_kinds, **kwargs)

    def _make_spec(
        self, name: str, points: Sequence[Sequence[float]], names: Sequence[str], kinds: Sequence[str], **kwargs: Any
    ) -> SessionSpec:
        o = self.options
        wrist_gratings = any(j >= 4 for j in kwargs.get("grating_paths", {}))
        if wrist_gratings and "kp" not in kwargs:
            kwargs["kp"] = (PAPER_KP,) * 3 + (o.wrist_kp,) * 3
        return SessionSpec(
            name=name,
            out_dir=str(self.out_dir / "sessions" / name),
            budget_path=self.budget_path,
            seed=o.seed,
            points_deg=tuple(tuple(p) for p in points),
            point_names=tuple(names),
            run_kinds=tuple(kinds),
            tool_xyz_mm=self.settings.smr_mm,
            cycle_ms=o.cycle_ms,
            realtime=o.realtime,
            e201_poll_hz=o.poll_hz,
            sensor_sync_reads=o.sensor_sync_reads,
            **kwargs,
        )

    def _jobs(self) -> dict[str, SessionJob]:
        jobs: dict[str, SessionJob] = {}
        jobs["open"] = SessionJob(
            self._spec(
                "open", ("registration", "samples", "validation"), ("sampling", "sampling", "validation"), mode="none"
            )
        )
        jobs["similarity"] = SessionJob(
            self._spec(
                "similarity", ("validation",), ("validation",), mode="similarity", model_path="(fitted after open)"
            ),
            after=("open",),
            prepare=lambda: self._spec(
                "similarity",
                ("validation",),
                ("validation",),
                mode="similarity",
                model_path=str(self.out_dir / "model_similarity.npz"),
            ),
        )
        if self.options.approach:
            joints = APPROACH_CONDITIONS["similarity_approach"]
            jobs["similarity_a"] = SessionJob(
                self._spec("similarity_a", ("validation",), ("validation",), mode="similarity"),
                after=("open",),
                prepare=lambda: self._spec(
                    "similarity_a",
                    ("validation",),
                    ("validation",),
                    mode="similarity",
                    model_path=str(self.out_dir / "model_similarity_approach.npz"),
                    approach_joints=joints,
                ),
            )
        g = self.budget.gratings
        steps = self.options.calib_steps or g.calib_steps
        start = self.budget.compliance.mastering_pose_deg
        # The paper's calibration steps each joint alone from the mastering pose. The joints
        # of --gratings are calibrated in one session, the six-grating condition's other
        # joints in a second one that runs beside it; each reads only its own gratings.
        main = self.grating_sets[""]
        calibration_sets = {"calibration": main}
        extra = tuple(sorted(set().union(*self.grating_sets.values()) - set(main)))
        if extra:
            calibration_sets["calibration_w"] = extra
        for cal_name, cal_joints in calibration_sets.items():
            cal_points, cal_names, self._calibration_owners[cal_name] = calibration_points(
                cal_joints, start, steps, g.calib_step_deg
            )
            jobs[cal_name] = SessionJob(
                self._make_spec(
                    cal_name,
                    cal_points,
                    cal_names,
                    ["calibration"] * len(cal_points),
                    mode="none",
                    grating_paths=self._paths(cal_joints),
                    min_dwell_s=0.3,
                )
            )
        needs = {
            suffix: tuple(n for n, j in calibration_sets.items() if set(j) & set(joints))
            for suffix, joints in self.grating_sets.items()
        }
        for suffix, joints in self.grating_sets.items():
            tag = suffix or "_3"
            cal_file = str(self.out_dir / f"gratings{suffix}.json")
            model_file = str(self.out_dir / f"model_feedback_kriging{suffix}.npz")

            def feedback_spec(tag: str = tag, joints: tuple = joints, cal_file: str = cal_file) -> SessionSpec:
                return self._spec(
                    f"feedback{tag}",
                    ("registration", "samples"),
                    ("sampling", "sampling"),
                    mode="feedback",
                    grating_paths=self._paths(joints),
                    calibration_path=cal_file,
                )

            def fk_spec(
                tag: str = tag, joints: tuple = joints, cal_file: str = cal_file, model_file: str = model_file
            ) -> SessionSpec:
                return self._spec(
                    f"fk{tag}",
                    ("validation",),
                    ("validation",),
                    mode="feedback+kriging",
                    grating_paths=self._paths(joints),
                    calibration_path=cal_file,
                    model_path=model_file,
                )

            jobs[f"feedback{tag}"] = SessionJob(feedback_spec(), after=needs[suffix], prepare=feedback_spec)
            jobs[f"fk{tag}"] = SessionJob(fk_spec(), after=(f"feedback{tag}",), prepare=fk_spec)
            if self.options.approach and not suffix:
                joints_a = APPROACH_CONDITIONS["feedback_kriging_approach"]

                def fka_spec(joints: tuple = joints, cal_file: str = cal_file) -> SessionSpec:
                    return self._spec(
                        "fk_3a",
                        ("validation",),
                        ("validation",),
                        mode="feedback+kriging",
                        grating_paths=self._paths(joints),
                        calibration_path=cal_file,
                        model_path=str(self.out_dir / "model_feedback_kriging_approach.npz"),
                        approach_joints=joints_a,
                    )

                jobs["fk_3a"] = SessionJob(fka_spec(), after=("feedback_3",), prepare=fka_spec)
        return jobs

    def _paths(self, joints: Sequence[int]) -> dict[int, str]:
        return {j: PATH_SETS[self.options.paths][j] for j in joints}

    def run(self) -> dict[str, Any]:
        started = time.monotonic()
        if self.out_dir.exists():
            shutil.rmtree(self.out_dir / "sessions", ignore_errors=True)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        write_plan_csv(
            self.out_dir / "plan.csv",
            plan_table(
                self.plans,
                {
                    "tool_xyz_mm": list(self.settings.smr_mm),
                    "q_start_deg": list(KR210_HOME_DEG),
                    "seed": self.options.seed,
                    "settings_source": self.settings.source,
                    "coverage": self.options.coverage,
                },
            ),
        )
        jobs = self._jobs()
        order = critical_path_order(jobs)
        self._describe(jobs)
        progress = SessionProgress(self.out, {name: len(job.spec.points_deg) for name, job in jobs.items()})
        run_sessions(jobs, order, progress, self._after, max_running=self.options.jobs, pin=self.options.pin)
        return self._finish(jobs, time.monotonic() - started, progress)

    def _describe(self, jobs: dict[str, SessionJob]) -> None:
        o = self.options
        self.out.write(
            f"hilgw sim experiment: the paper's protocol on the KR210 twin (budget {self.budget_path}, seed {o.seed})\n"
        )
        self.out.write(
            f"  {len(self.plans['registration'])} registration, {len(self.plans['samples'])} sample, "
            f"{len(self.plans['validation'])} validation poses; RSI {o.cycle_ms} ms "
            f"{'wall clock' if o.realtime else 'lockstep'}; gratings "
            f"{' and '.join('A' + ',A'.join(map(str, j)) for j in self.grating_sets.values())} on "
            f"{o.paths} paths; {o.jobs} sessions at a time; output {self.out_dir}\n"
        )
        self.out.flush()

    # -- analysis between sessions ----------------------------------------------------------
    def _measured(self, result: SessionResult) -> np.ndarray:
        from campaign.files import read_tracker_csv

        points = read_tracker_csv(result.tracker_csv)
        if list(points.names) != list(result.point_names):
            raise ExperimentError(
                f"session {result.name}: tracker file {result.tracker_csv} has points "
                f"{len(points.names)}, the program measured {len(result.point_names)}"
            )
        return np.asarray(points.positions_mm, dtype=float)

    def _register(self, key: str, measured_tracker_mm: np.ndarray) -> Registration:
        """Best fit of the registration poses, then the twin's frame-construction residual
        ([registration] residual_*): what building a base frame from measurements gives."""
        nominal = self.robot.fk_batch(self.plans["registration"].q_deg)[0]
        fit = register_frames(nominal, measured_tracker_mm)
        tracker_from_base = self.twin.registration_frame(fit.transform.inverse().matrix)
        transform = RigidTransform.from_matrix(np.linalg.inv(tracker_from_base))
        residuals = transform.apply(measured_tracker_mm) - nominal
        norms = np.linalg.norm(residuals, axis=1)
        registration = Registration(
            transform, residuals, float(np.sqrt(np.mean(norms**2))), float(norms.max()), float(norms.mean()), len(norms)
        )
        self.frames[key] = registration
        return registration

    def _set_errors(self, registration: Registration, measured: np.ndarray, set_name: str) -> np.ndarray:
        return measurement_errors(self.robot, self.plans[set_name].q_deg, registration.apply(measured))

    def _sample_approach(self) -> np.ndarray:
        """Approach direction of every joint at each sample pose: the samples follow the
        registration poses in the same session, which starts at HOME."""
        q = np.vstack([self.plans["registration"].q_deg, self.plans["samples"].q_deg])
        return approach_directions(q, KR210_HOME_DEG)[len(self.plans["registration"]) :]

    def _fit(
        self, key: str, errors: np.ndarray, progress: SessionProgress, approach_joints: tuple[int, ...] = ()
    ) -> Path:
        t0 = time.perf_counter()
        settings = replace(self.kriging, approach_joints=approach_joints)
        model = fit_error_model(
            self.plans["samples"].q_deg, errors, settings, approach=self._sample_approach() if approach_joints else None
        )
        path = self.out_dir / f"model_{key}.npz"
        model.save(path)
        self.fit_notes[key] = {
            "fit_s": round(time.perf_counter() - t0, 2),
            "theta": np.asarray(model.theta).tolist(),
            "sample_error_mean_mm": float(np.linalg.norm(errors, axis=1).mean()),
        }
        progress.message(f"  fitted {path.name}: {len(errors)} samples in {self.fit_notes[key]['fit_s']} s")
        return path

    def _after(self, name: str, job: SessionJob, progress: SessionProgress) -> None:
        result = job.result
        assert result is not None
        n_reg, n_samples = len(self.plans["registration"]), len(self.plans["samples"])
        if name == "open":
            measured = self._measured(result)
            registration = self._register("open", measured[:n_reg])
            sample_errors = self._set_errors(registration, measured[n_reg : n_reg + n_samples], "samples")
            self.errors["none"] = np.linalg.norm(
                self._set_errors(registration, measured[n_reg + n_samples :], "validation"), axis=1
            )
            self._fit("similarity", sample_errors, progress)
            if self.options.approach:
                self._fit("similarity_approach", sample_errors, progress, APPROACH_CONDITIONS["similarity_approach"])
            if self.options.baselines:
                self._baselines(
                    registration.apply(measured[n_reg : n_reg + n_samples]),
                    self._set_errors(registration, measured[n_reg + n_samples :], "validation"),
                    progress,
                )
        elif name in ("similarity", "similarity_a"):
            key = "similarity" if name == "similarity" else "similarity_approach"
            self.errors[key] = np.linalg.norm(
                self._set_errors(self.frames["open"], self._measured(result), "validation"), axis=1
            )
        elif name in self._calibration_owners:
            joints = self._calibrate(name, job)
            progress.message(
                "  grating calibration: "
                + ", ".join(
                    f"A{c['joint']} {c['counts_per_deg']:.1f} counts/deg (rms {c['residual_rms_deg'] * 1e3:.2f} mdeg)"
                    for c in self.calibrations["joints"]
                    if c["joint"] in joints
                )
            )
        elif name.startswith("feedback"):
            suffix = name[len("feedback") :]
            measured = self._measured(result)
            registration = self._register(name, measured[:n_reg])
            errors = self._set_errors(registration, measured[n_reg:], "samples")
            self.extra_rows[f"feedback{suffix}_samples"] = {
                "mean_mm": float(np.linalg.norm(errors, axis=1).mean()),
                "max_mm": float(np.linalg.norm(errors, axis=1).max()),
                "note": "gratings only, no model, at the sample poses",
            }
            self._fit(f"feedback_kriging{'' if suffix == '_3' else suffix}", errors, progress)
            if self.options.approach and suffix == "_3":
                self._fit(
                    "feedback_kriging_approach", errors, progress, APPROACH_CONDITIONS["feedback_kriging_approach"]
                )
        elif name.startswith("fk"):
            key = {"fk_3": "feedback_kriging", "fk_3a": "feedback_kriging_approach"}.get(name, "feedback_kriging_6")
            frame = "feedback_3" if name in ("fk_3", "fk_3a") else "feedback_6"
            self.errors[key] = np.linalg.norm(
                self._set_errors(self.frames[frame], self._measured(result), "validation"), axis=1
            )

    def _calibrate(self, name: str, job: SessionJob) -> list[int]:
        """Counts per degree and reference of the session's gratings from the traced readings
        at the calibration steps; writes the calibration file of each grating set once all
        of its joints are calibrated. Returns the joints calibrated."""
        result = job.result
        assert result is not None
        g = self.budget.gratings
        joints = sorted(job.spec.grating_paths)
        counts = grating_counts_at(read_trace(result.trace_dir), result, joints)
        owners = self._calibration_owners[name]  # the joint each calibration point steps
        start = self.budget.compliance.mastering_pose_deg
        reports_of_session = {}
        for joint in joints:
            rows = [k for k, owner in enumerate(owners) if owner == joint]
            try:
                report = calibrate_grating(
                    counts[joint][rows],
                    float(start[joint_index(joint)]),
                    g.calib_step_deg,
                    joint=joint,
                    cte_ppm_K=g.cte_ppm_K,
                )
            except ValueError as exc:
                raise ExperimentError(f"grating calibration of A{joint} from {result.trace_dir}: {exc}") from exc
            reports_of_session[joint] = report
        with self._calibration_lock:
            return self._merge_calibrations(reports_of_session, len(owners) // max(1, len(joints)) - 1)

    def _merge_calibrations(self, reports_of_session: dict[int, Any], steps: int) -> list[int]:
        """(Under the calibration lock.) Adds a session's reports and writes each grating
        set's file once all of its joints are in."""
        self._calibration_reports.update(reports_of_session)
        reports = self._calibration_reports
        files = dict(self.calibrations.get("files", {}))
        for suffix, set_joints in self.grating_sets.items():
            if (suffix or "_3") not in files and all(j in reports for j in set_joints):
                path = self.out_dir / f"gratings{suffix}.json"
                save_calibrations(path, [reports[j].calibration for j in set_joints])
                files[suffix or "_3"] = str(path)
        self.calibrations = {
            "files": files,
            "steps": steps,
            "joints": [
                {
                    "joint": j,
                    "counts_per_deg": r.calibration.counts_per_deg,
                    "counts_per_deg_mean_difference": r.counts_per_deg_mean_difference,
                    "zero_counts": r.calibration.zero_counts,
                    "residual_rms_deg": r.calibration.residual_rms_deg,
                }
                for j, r in sorted(reports.items())
            ],
        }
        return sorted(reports_of_session)

    def _baselines(self, sample_base_mm: np.ndarray, validation_errors: np.ndarray, progress: SessionProgress) -> None:
        """Model-based calibration from the same (open-loop) samples, validated offline."""
        q_samples, q_val = self.plans["samples"].q_deg, self.plans["validation"].q_deg
        t0 = time.perf_counter()
        calibration = geometric_calibration(self.robot, q_samples, sample_base_mm)
        lm = CalibratedErrorModel(self.robot, calibration)
        checked = validate(lm, q_val, validation_errors)
        self.errors["lm_calibration"] = checked.residual_norm_mm
        self.extra_rows["lm_calibration"] = {
            **checked.stats,
            "fit_s": round(time.perf_counter() - t0, 2),
            "parameters": len(calibration.parameter_names),
            "note": "offline: validation error minus the model's prediction",
        }
        residual_model = fit_error_model(q_samples, calibration.residual_mm, self.kriging)
        lm_k = CalibratedErrorModel(self.robot, calibration, residual_model)
        checked = validate(lm_k, q_val, validation_errors)
        self.errors["lm_kriging"] = checked.residual_norm_mm
        self.extra_rows["lm_kriging"] = {
            **checked.stats,
            "fit_s": round(time.perf_counter() - t0, 2),
            "note": "offline: validation error minus the model's prediction",
        }
        progress.message(
            f"  baselines: LM calibration ({len(calibration.parameter_names)} parameters) and LM + "
            f"Kriging fitted in {time.perf_counter() - t0:.1f} s"
        )

    # -- report ----------------------------------------------------------------------------
    def _finish(self, jobs: dict[str, SessionJob], runtime_s: float, progress: SessionProgress) -> dict[str, Any]:
        order = [k for k in CONDITION_ORDER if k in self.errors]
        errors = {k: self.errors[k] for k in order}
        summaries = session_summaries(jobs)
        extra = {
            "budget": self.budget_path,
            "seed": self.options.seed,
            "runtime_s": round(runtime_s, 1),
            "cycles": summaries["cycles"],
            "late": summaries["late"],
            "faulty": summaries["faulty"],
            "options": {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(self.options).items()},
            "sessions": summaries["sessions"],
            "registration": {
                k: {"rms_mm": r.rms_mm, "max_mm": r.max_mm, "n_points": r.n_points} for k, r in self.frames.items()
            },
            "gratings": self.calibrations,
            "fits": self.fit_notes,
            "baselines": self.extra_rows,
        }
        trace, pose = None, 0
        fk = jobs["fk_3"].result if "fk_3" in jobs else None
        if fk is not None:
            trace = read_trace(fk.trace_dir)
            pose = most_corrected_pose(trace)
            extra["fig4_pose"] = pose + 1
        paths = write_report(
            self.out_dir,
            errors,
            point_names=list(self.plans["validation"].names),
            extra=extra,
            trace=trace,
            trace_pose=pose,
            trace_cycle_s=self.options.cycle_ms / 1000.0,
        )
        document = json.loads(paths["results"].read_text(encoding="utf-8"))
        print_table(document, paths, runtime_s, self.grating_sets[""], self.out_dir / "sessions", progress)
        return document


# --- CLI ------------------------------------------------------------------------------------------


def _joints(text: str) -> tuple[int, ...]:
    try:
        joints = tuple(int(part) for part in text.split(",") if part.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected joint numbers like 1,2,3") from None
    if not joints or any(not 1 <= j <= 6 for j in joints) or len(set(joints)) != len(joints):
        raise argparse.ArgumentTypeError(f"{text!r}: expected distinct joint numbers from 1 to 6, e.g. 1,2,3")
    return joints


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text}: expected an integer >= 1")
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = (
        "Run the seed paper's experiment on the KR210 digital twin through the real stack: RSI over UDP, "
        "the gateway's loop, the encoder drivers over emulated devices, the control core. Grating "
        "calibration (60 x 1 deg per joint), registration, 200 sample and 100 validation poses in the "
        "paper's box, under the conditions none, similarity, feedback_kriging (gratings A1-A3) and "
        "feedback_kriging_6 (gratings on all six joints). Prints the paper's Table 1 beside ours and "
        "writes results.json, table.md, figures and every session's cycle trace to --out."
    )
    parser.add_argument("--budget", help="error budget TOML (default: the shipped kr210_budget.toml)")
    parser.add_argument("--seed", type=int, default=1, help="twin and pose seed (default 1)")
    parser.add_argument("--samples", type=_positive, help="sample poses (default: the budget's n_samples, 200)")
    parser.add_argument("--validation", type=_positive, help="validation poses (default: n_validation, 100)")
    parser.add_argument(
        "--registration", type=_positive, help="registration poses per frame (default: [registration] n_points, 30)"
    )
    parser.add_argument("--calib-steps", type=_positive, help="grating calibration steps per joint (default 60)")
    parser.add_argument("--cycle-ms", type=int, choices=(4, 12), default=12, help="RSI cycle (default 12)")
    parser.add_argument(
        "--gratings",
        type=_joints,
        default=(1, 2, 3),
        help="joints with gratings for feedback_kriging (default 1,2,3, as the paper)",
    )
    parser.add_argument("--no-six", action="store_true", help="skip the run with gratings on all six joints")
    parser.add_argument(
        "--paths",
        choices=sorted(PATH_SETS),
        default="e201",
        help="device path of the gratings: e201 (E201 over a pty each, default), e201-tcp "
        "(E201 over TCP, a serial device server) or mixed (A1 E201 pty, A2 CiA 406, A3 "
        "Modbus TCP, A4 BiSS over CAN, A5-A6 E201 TCP)",
    )
    parser.add_argument(
        "--realtime",
        action="store_true",
        help="wall-clock RSI cycles (default: lockstep, each cycle as soon as the gateway answered)",
    )
    parser.add_argument(
        "--coverage",
        choices=("edges", "random"),
        default="edges",
        help="sample plan: edges (default: a fifth of the samples on the box's corners and edges, "
        "so validation poses near a corner are not extrapolated) or random (the paper's)",
    )
    parser.add_argument(
        "--poll-hz",
        type=float,
        default=2000.0,
        help="the gateway's E201 poll rate (default 2000; in lockstep the cell holds each read "
        "until the next cycle, which paces the driver instead)",
    )
    parser.add_argument(
        "--sensor-sync-reads",
        type=int,
        choices=(0, 1, 2),
        default=2,
        help="lockstep, CiA 406 / Modbus / BiSS over CAN (E201 reads are held to one per cycle): "
        "fresh reads of every readhead awaited after each cycle (default 2: the gateway sees "
        "the cycle's state; 1: up to a cycle old, faster; 0: no wait, virtual time outruns "
        "the devices)",
    )
    parser.add_argument(
        "--wrist-kp",
        type=float,
        default=0.15,
        help="PD gain kp per 12 ms of A4-A6 where they carry gratings (default 0.15; A1-A3 keep "
        "the paper's 0.05). The wrists have their full backlash and little load: at 0.05 "
        "they creep across it at kp x error after an overshoot",
    )
    parser.add_argument("--jobs", type=_positive, default=2, help="sessions run at the same time (default 2)")
    parser.add_argument(
        "--no-pin",
        action="store_true",
        help="let the sessions' processes run on any CPU (default: once its gateway runs, each "
        "session is pinned to the CPU the fewest other sessions use; a lockstep session "
        "is a chain of wake-ups, cheaper on one core)",
    )
    parser.add_argument(
        "--kriging-starts", type=_positive, help="Kriging optimiser starts (default: [kriging] n_starts)"
    )
    parser.add_argument("--no-baselines", action="store_true", help="skip the LM calibration baselines")
    parser.add_argument(
        "--no-approach",
        action="store_true",
        help="skip the conditions beyond the paper with approach-direction inputs (similarity_approach: "
        "A1-A6, feedback_kriging_approach: A4-A6 with gratings on A1-A3)",
    )
    parser.add_argument("--out", default="experiment-out", help="output directory (default ./experiment-out)")


def run(args: argparse.Namespace) -> int:
    # The sessions' processes (spawned, so they read it) have no use for BLAS thread pools
    # on a 2-core machine; the Kriging fits limit themselves anyway.
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    options = ExperimentOptions(
        budget=args.budget,
        seed=args.seed,
        samples=args.samples,
        validation=args.validation,
        registration=args.registration,
        cycle_ms=args.cycle_ms,
        gratings=args.gratings,
        six=not args.no_six,
        paths=args.paths,
        realtime=args.realtime,
        jobs=args.jobs,
        calib_steps=args.calib_steps,
        out=args.out,
        kriging_starts=args.kriging_starts,
        baselines=not args.no_baselines,
        approach=not args.no_approach,
        poll_hz=args.poll_hz,
        sensor_sync_reads=args.sensor_sync_reads,
        coverage=args.coverage,
        wrist_kp=args.wrist_kp,
        pin=not args.no_pin,
    )
    try:
        document = Experiment(options).run()
    except (ExperimentError, ValueError) as exc:
        print(f"hilgw sim experiment: {exc}", file=sys.stderr)
        return 1
    return 0 if document["late"] == 0 and document["faulty"] == 0 or options.realtime else 1


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="hilgw sim experiment")
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
