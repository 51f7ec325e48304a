"""Campaign files, figures and the `campaign` CLI module: round trips, bad input, non-blank PNGs."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib.image
import numpy as np
import pytest

from control.pose_plan import plan_poses
from control.campaign_synthetic import SyntheticCell
from control.joint_loop import JointLoop, JointLoopConfig
from control.joint_plant import JointServoPlant, ServoPlantConfig
from campaign import cli as campaign_cli
from campaign.files import (
    CampaignFileError,
    load_campaign_settings,
    match_points,
    measured_set,
    plan_table,
    read_krl_points,
    read_plan_csv,
    read_tracker_csv,
    write_krl_points,
    write_plan_csv,
    write_tracker_csv,
)
from campaign.plots import plot_joint_convergence, pose_windows
from campaign.report import markdown_table, write_report

#: The campaign's sections of the shipped budget (sim_devices/data/kr210_budget.toml); the other
#: sections belong to the twin and are not read by campaigns.
BUDGET_TEXT = """
[meta]
name = "shipped"
seed = 3
[protocol]
box_center_mm = [1900.0, 0.0, 1000.0]
box_size_mm = [500.0, 1000.0, 800.0]
nominal_abc_deg = [0.0, 70.0, 0.0]
abc_halfrange_deg = 15.0
n_samples = 200
n_validation = 100
[kriging]
trend = "linear"
theta_bounds = [1e-3, 1e2]
n_starts = 30
[tool]
smr_mm = [100.0, 50.0, 300.0]
smr_sigma_mm = 0.15
[registration]
method = "bestfit"
n_points = 30
"""


@pytest.fixture()
def budget(tmp_path: Path) -> Path:
    path = tmp_path / "budget.toml"
    path.write_text(BUDGET_TEXT)
    return path


def _cli(*argv: str) -> int:
    parser = argparse.ArgumentParser(prog="hilgw campaign")
    campaign_cli.add_arguments(parser)
    return campaign_cli.run(parser.parse_args(list(argv)))


@pytest.fixture(scope="module")
def small_plan():
    robot = campaign_cli.nominal_robot((100.0, 50.0, 300.0))
    rng = np.random.default_rng(2)
    box = dict(
        box_center_mm=[1900.0, 0.0, 1000.0],
        box_size_mm=[500.0, 1000.0, 800.0],
        nominal_abc_deg=[0.0, 70.0, 0.0],
        abc_halfrange_deg=15.0,
    )
    plans = {
        "registration": plan_poses(robot, 5, rng=rng, name_prefix="R", **box),
        "samples": plan_poses(robot, 12, rng=rng, coverage="edges", name_prefix="S", **box),
        "validation": plan_poses(robot, 4, rng=rng, name_prefix="V", **box),
    }
    return plan_table(plans, {"tool_xyz_mm": [100.0, 50.0, 300.0], "seed": 2})


def test_plan_csv_and_krl_round_trip(tmp_path: Path, small_plan) -> None:
    write_plan_csv(tmp_path / "plan.csv", small_plan)
    back = read_plan_csv(tmp_path / "plan.csv")
    assert back.names == small_plan.names and back.sets == small_plan.sets and back.kinds == small_plan.kinds
    np.testing.assert_allclose(back.q_deg, small_plan.q_deg, atol=5e-7)
    np.testing.assert_allclose(back.positions_mm, small_plan.positions_mm, atol=5e-5)
    np.testing.assert_allclose(back.abc_deg, small_plan.abc_deg, atol=5e-6)
    assert back.metadata == {"tool_xyz_mm": [100.0, 50.0, 300.0], "seed": 2} and back.tool_xyz_mm == (
        100.0,
        50.0,
        300.0,
    )
    header = (tmp_path / "plan.csv").read_text().splitlines()[3]
    assert header == "name,A1,A2,A3,A4,A5,A6,X,Y,Z,A,B,C,set,kind"
    rows = back.select("samples")
    write_krl_points(tmp_path / "s.dat", [back.names[i] for i in rows], back.q_deg[rows], "samples")
    text = (tmp_path / "s.dat").read_bytes().decode("ascii")
    assert "DECL INT HGW_N_POINTS=12\r\n" in text and "DECL AXIS HGW_PT[12]\r\n" in text
    assert text.count("HGW_PT[") == 13 and "; S012" in text
    np.testing.assert_allclose(read_krl_points(tmp_path / "s.dat"), back.q_deg[rows], atol=5e-6)


def test_plan_csv_errors_name_line_and_field(tmp_path: Path, small_plan) -> None:
    write_plan_csv(tmp_path / "plan.csv", small_plan)
    lines = (tmp_path / "plan.csv").read_text().splitlines()
    bad = lines.copy()
    cells = bad[5].split(",")
    cells[3] = "nan"
    bad[5] = ",".join(cells)
    (tmp_path / "bad.csv").write_text("\n".join(bad) + "\n")
    with pytest.raises(CampaignFileError, match=r"bad.csv line 6 \(R002\): A3 = 'nan' is not a finite number"):
        read_plan_csv(tmp_path / "bad.csv")
    (tmp_path / "other.csv").write_text("name,A1\n")
    with pytest.raises(CampaignFileError, match="not a plan file"):
        read_plan_csv(tmp_path / "other.csv")


def test_tracker_csv_variants_and_matching(tmp_path: Path, small_plan) -> None:
    names = list(small_plan.names[:6])
    xyz = np.arange(18, dtype=float).reshape(6, 3) * 10.5
    write_tracker_csv(tmp_path / "t.csv", names, xyz, [f"09:00:{i:02d}" for i in range(6)])
    pts = read_tracker_csv(tmp_path / "t.csv")
    assert pts.names == tuple(names) and pts.timestamps[2] == "09:00:02"
    np.testing.assert_allclose(pts.positions_mm, xyz)
    # SA-like export: semicolons, extra columns, other header spellings, comments, BOM
    sa = "\ufeff# exported by SA\nCollection;Group;Point Name;X [mm];Y [mm];Z [mm];Time\n"
    sa += "".join(f"A;G;{n};{p[0]};{p[1]};{p[2]};t{i}\n" for i, (n, p) in enumerate(zip(names, xyz)))
    (tmp_path / "sa.csv").write_text(sa, encoding="utf-8")
    pts2 = read_tracker_csv(tmp_path / "sa.csv")
    assert pts2.names == tuple(names) and pts2.timestamps[0] == "t0"
    np.testing.assert_allclose(pts2.positions_mm, xyz)
    rows = match_points(small_plan, pts2)
    assert rows.tolist() == list(range(6))
    reg = measured_set(small_plan, pts2, "registration", rows)
    assert reg.names == tuple(names[:5]) and reg.missing == ()
    samples = measured_set(small_plan, pts2, "samples", rows)
    assert samples.names == (names[5],) and len(samples.missing) == 11


def test_tracker_csv_bad_input(tmp_path: Path, small_plan) -> None:
    (tmp_path / "a.csv").write_text("Name,X,Y,Z\nR001,1,2,3\nNOPE,1,2,3\nGONE,4,5,6\n")
    with pytest.raises(CampaignFileError, match=r"2 point names are not in the plan: \['NOPE', 'GONE'\]"):
        match_points(small_plan, read_tracker_csv(tmp_path / "a.csv"))
    (tmp_path / "b.csv").write_text("Name,X,Y,Z\nR001,1,,3\n")
    with pytest.raises(CampaignFileError, match=r"line 2 \(R001\): Y = '' is not a finite number"):
        read_tracker_csv(tmp_path / "b.csv")
    (tmp_path / "c.csv").write_text("Name,X (m),Y (m),Z (m)\nR001,1,2,3\n")
    with pytest.raises(CampaignFileError, match="in 'm'; export in mm"):
        read_tracker_csv(tmp_path / "c.csv")
    (tmp_path / "d.csv").write_text("Name,X,Y,Z\nR001,1,2,3\nR001,3,4,5\n")
    with pytest.raises(CampaignFileError, match="'R001' measured twice"):
        read_tracker_csv(tmp_path / "d.csv")
    np.testing.assert_allclose(read_tracker_csv(tmp_path / "d.csv", duplicates="mean").positions_mm, [[2, 3, 4]])
    np.testing.assert_allclose(read_tracker_csv(tmp_path / "d.csv", duplicates="last").positions_mm, [[3, 4, 5]])
    (tmp_path / "e.csv").write_text("Label,X,Y\nR001,1,2\n")
    with pytest.raises(CampaignFileError, match=r"no column for \['name', 'z'\]"):
        read_tracker_csv(tmp_path / "e.csv")


def test_budget_settings(tmp_path: Path, budget: Path) -> None:
    settings = load_campaign_settings(budget)
    assert settings.protocol["box_size_mm"] == [500.0, 1000.0, 800.0] and settings.protocol["n_samples"] == 200
    assert (
        settings.kriging.n_starts == 30
        and settings.kriging.theta_bounds == (1e-3, 1e2)
        and settings.kriging.trend == "linear"
    )
    assert settings.smr_mm == (100.0, 50.0, 300.0) and settings.registration_points == 30
    (tmp_path / "b.toml").write_text("[protocol]\nbox_size_mm = [1, 2]\n")
    with pytest.raises(CampaignFileError, match="box_size_mm = \\[1, 2\\]: expected 3 numbers"):
        load_campaign_settings(tmp_path / "b.toml")
    (tmp_path / "k.toml").write_text("[kriging]\ntrend = 'linear'\nnugget = 1\n")
    with pytest.raises(CampaignFileError, match=r"\[kriging\]: unknown keys \['nugget'\]"):
        load_campaign_settings(tmp_path / "k.toml")


def _png_checks(path: Path, min_bytes: int = 20_000) -> None:
    assert path.is_file() and min_bytes < path.stat().st_size < 3_000_000
    image = matplotlib.image.imread(path)
    assert image.shape[0] >= 400 and image.shape[1] >= 800
    gray = image[..., :3].mean(axis=2)
    assert gray.std() > 0.05  # not blank: lines, text and shading
    assert (gray < 0.5).mean() > 0.002  # some dark ink (axes, labels, curves)


def _cycle_trace(n_poses: int = 2) -> dict[str, np.ndarray]:
    """A trace as the gateway writes it, from the real joint loop on the servo plant model."""
    cycle_s = 0.012
    plant = JointServoPlant(
        np.array([0.0, -70.0, 100.0, 0.0, 60.0, 0.0]),
        ServoPlantConfig(cycle_s=cycle_s, backlash_deg=0.017, output_offset_deg=[0.004, -0.006, 0.003, 0, 0, 0]),
    )
    loop = JointLoop(6, JointLoopConfig.paper_for_cycle(cycle_s))
    rows: dict[str, list] = {k: [] for k in ("recv_ns", "flags", "j1.error_deg", "j2.error_deg", "j3.error_deg")}
    t_ns = 0
    for pose in range(n_poses):
        target = plant.measure() + np.array([0.06, -0.04, 0.08, 0, 0, 0]) * (1 + pose)
        loop.set_target(target, active=[1, 2, 3])
        for _ in range(40):  # moving: not arrived
            t_ns += 12_000_000
            rows["recv_ns"].append(t_ns)
            rows["flags"].append(0)
            for j in (1, 2, 3):
                rows[f"j{j}.error_deg"].append(0.0)
        for _ in range(250):
            t_ns += 12_000_000
            measured = plant.measure()
            plant.apply(loop.step(measured))
            rows["recv_ns"].append(t_ns)
            rows["flags"].append(int(loop.settled) | 2)
            for j in (1, 2, 3):
                rows[f"j{j}.error_deg"].append(float(target[j - 1] - measured[j - 1]))
    return {k: np.asarray(v) for k, v in rows.items()}


@pytest.mark.slow
def test_plots_and_report_non_blank(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    errors = {
        "none": 0.6 * rng.gamma(4, 0.25, 100),
        "similarity": rng.gamma(4, 0.04, 100),
        "feedback_kriging": rng.gamma(4, 0.02, 100),
    }
    trace = _cycle_trace()
    assert pose_windows(trace) == [(40, 290), (330, 580)]
    paths = write_report(
        tmp_path, errors, point_names=[f"V{i:03d}" for i in range(1, 101)], extra={"seed": 3}, trace=trace, trace_pose=1
    )
    for key in ("errors_per_point", "error_distribution", "joint_convergence"):
        _png_checks(paths[key])
    doc = json.loads(paths["results"].read_text())
    assert doc["seed"] == 3 and len(doc["point_names"]) == 100
    for key, e in errors.items():
        assert doc[key]["errors_mm"] == pytest.approx(e.tolist())
        assert doc[key]["mean_mm"] == pytest.approx(e.mean()) and doc[key]["max_mm"] == pytest.approx(e.max())
        assert doc[key]["p95_mm"] == pytest.approx(np.percentile(e, 95))
    table = paths["table"].read_text()
    assert "| [0.147, 1.125] | 0.572 |" in table and f"{errors['similarity'].mean():.3f}" in table
    with pytest.raises(ValueError, match="pose 5 out of range: the trace has 2 pose windows"):
        plot_joint_convergence(trace, tmp_path / "x.png", pose=5)
    with pytest.raises(ValueError, match="no error column for joints \\[4\\]"):
        plot_joint_convergence(trace, tmp_path / "x.png", joints=[4])
    assert markdown_table({}).count("\n") == 2


@pytest.mark.slow
def test_cli_plan_fit_validate_report(tmp_path: Path, budget: Path, capsys) -> None:
    out = tmp_path / "camp"
    assert (
        _cli(
            "plan",
            "--budget",
            str(budget),
            "--samples",
            "80",
            "--validation",
            "30",
            "--registration",
            "12",
            "--coverage",
            "edges",
            "--seed",
            "4",
            "--out",
            str(out),
        )
        == 0
    )
    plan = read_plan_csv(out / "plan.csv")
    assert [plan.sets.count(s) for s in ("registration", "samples", "validation")] == [12, 80, 30]
    assert plan.kinds.count("corner") == 8 and plan.names[12] == "S001"
    np.testing.assert_allclose(
        read_krl_points(out / "points_validation.dat"), plan.q_deg[plan.select("validation")], atol=5e-6
    )
    # measure on a synthetic cell (noise-free geometry): the tracker file the fit imports
    cell = SyntheticCell.draw(
        campaign_cli.nominal_robot(plan.tool_xyz_mm).description, seed=5, non_geometric=False, noise=False
    )
    for sets, file_name in (
        (("registration", "samples"), "samples.csv"),
        (("registration", "validation"), "validation.csv"),
    ):
        rows = np.concatenate([plan.select(s) for s in sets])
        write_tracker_csv(out / file_name, [plan.names[i] for i in rows], cell.measure(plan.q_deg[rows]))
    assert (
        _cli(
            "fit",
            "--plan",
            str(out / "plan.csv"),
            "--measured",
            str(out / "samples.csv"),
            "--kriging-starts",
            "3",
            "--calibration",
        )
        == 0
    )
    fit = json.loads((out / "fit.json").read_text())
    assert fit["registration"]["n_points"] == 12 and fit["calibration"]["n_parameters"] == 27
    assert (out / "kriging.npz").is_file() and (out / "kriging_residual.npz").is_file()
    results = {}
    for predict in ("none", "kriging", "calibration"):
        assert (
            _cli(
                "validate",
                "--plan",
                str(out / "plan.csv"),
                "--measured",
                str(out / "validation.csv"),
                "--fit",
                str(out / "fit.json"),
                "--predict",
                predict,
            )
            == 0
        )
        results[predict] = json.loads((out / f"validation_{predict}.json").read_text())
    assert results["none"]["stats"]["mean_mm"] > 0.05
    assert results["kriging"]["stats"]["mean_mm"] < 0.3 * results["none"]["stats"]["mean_mm"]
    assert results["calibration"]["stats"]["max_mm"] < 1e-3  # noise-free geometry: LM is exact
    assert results["kriging"]["names"] == [plan.names[i] for i in plan.select("validation")]
    # a validation file without registration points uses the fit's frame: same numbers here
    rows = plan.select("validation")
    write_tracker_csv(out / "validation_only.csv", [plan.names[i] for i in rows], cell.measure(plan.q_deg[rows]))
    assert (
        _cli(
            "validate",
            "--plan",
            str(out / "plan.csv"),
            "--measured",
            str(out / "validation_only.csv"),
            "--fit",
            str(out / "fit.json"),
            "--condition",
            "kriging_fit_frame",
        )
        == 0
    )
    again = json.loads((out / "validation_kriging_fit_frame.json").read_text())
    assert again["registration"]["method"] == "from fit"
    assert again["stats"]["mean_mm"] == pytest.approx(results["kriging"]["stats"]["mean_mm"], abs=1e-6)
    assert (
        _cli("report", *(f"--result={out / f'validation_{p}.json'}" for p in results), "--out", str(out / "report"))
        == 0
    )
    printed = capsys.readouterr().out
    assert "| no compensation (`none`) | 30 |" in printed and (out / "report" / "errors_per_point.png").is_file()
    # bad input: exit status 2 with a message naming the problem
    (out / "stray.csv").write_text("Name,X,Y,Z\nS001,1,2,3\nZZZ9,1,2,3\n")
    assert _cli("fit", "--plan", str(out / "plan.csv"), "--measured", str(out / "stray.csv")) == 2
    assert "not in the plan: ['ZZZ9']" in capsys.readouterr().err
    assert (
        _cli(
            "validate",
            "--plan",
            str(out / "plan.csv"),
            "--measured",
            str(out / "validation.csv"),
            "--fit",
            str(out / "plan.csv"),
        )
        == 2
    )


def test_cli_base_frame_measurements(tmp_path: Path) -> None:
    out = tmp_path / "b"
    assert (
        _cli("plan", "--samples", "40", "--validation", "10", "--registration", "0", "--seed", "9", "--out", str(out))
        == 0
    )
    plan = read_plan_csv(out / "plan.csv")
    cell = SyntheticCell.draw(
        campaign_cli.nominal_robot(plan.tool_xyz_mm).description, seed=6, non_geometric=False, noise=False
    )
    for set_name in ("samples", "validation"):
        rows = plan.select(set_name)
        write_tracker_csv(
            out / f"{set_name}.csv", [plan.names[i] for i in rows], cell.true_positions_mm(plan.q_deg[rows])
        )
    assert (
        _cli(
            "fit",
            "--plan",
            str(out / "plan.csv"),
            "--measured",
            str(out / "samples.csv"),
            "--frame",
            "base",
            "--kriging-starts",
            "3",
            "--approach-joints",
            "5",
        )
        == 0
    )
    fit = json.loads((out / "fit.json").read_text())
    assert fit["registration"]["method"] == "none (base frame)"
    # joint numbers in and out: A5's approach direction is the one extra input
    assert fit["kriging"]["settings"]["approach_joints"] == [5] and fit["kriging"]["inputs"].endswith("of A5")
    assert len(fit["kriging"]["theta"]) == 7
    assert (
        _cli(
            "validate",
            "--plan",
            str(out / "plan.csv"),
            "--measured",
            str(out / "validation.csv"),
            "--fit",
            str(out / "fit.json"),
        )
        == 0
    )
    doc = json.loads((out / "validation_kriging.json").read_text())
    # base-frame geometry error (no registration absorbs it) is large; Kriging removes most
    assert (
        doc["uncompensated"]["stats"]["mean_mm"] > 0.3
        and doc["stats"]["mean_mm"] < 0.2 * doc["uncompensated"]["stats"]["mean_mm"]
    )


def test_report_threshold_option_has_the_loop_name(capsys) -> None:
    parser = argparse.ArgumentParser(prog="hilgw campaign")
    campaign_cli.add_arguments(parser)
    args = parser.parse_args(["report", "--result", "v.json", "--coarse-threshold-deg", "0.02"])
    assert args.coarse_threshold_deg == 0.02
    with pytest.raises(SystemExit):
        parser.parse_args(["report", "--result", "v.json", "--fine-threshold-deg", "0.02"])
    assert "renamed to --coarse-threshold-deg" in capsys.readouterr().err


def test_cli_fit_refuses_too_few_points(tmp_path: Path, capsys) -> None:
    out = tmp_path / "c"
    assert _cli("plan", "--samples", "6", "--validation", "2", "--registration", "0", "--out", str(out)) == 0
    plan = read_plan_csv(out / "plan.csv")
    rows = plan.select("samples")
    write_tracker_csv(out / "m.csv", [plan.names[i] for i in rows], plan.positions_mm[rows] + 0.1)
    assert _cli("fit", "--plan", str(out / "plan.csv"), "--measured", str(out / "m.csv"), "--kriging-starts", "2") == 2
    assert "6 sample points are too few" in capsys.readouterr().err
