"""`hilgw trace plot/export/replay` on a trace recorded here: the gateway armed against the
emulated cell (lockstep RSI, three gratings on three device paths)."""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from matplotlib.image import imread

from cli.main import main as hilgw
from control.robot_description import KR210_HOME_DEG
from sim.trace_replay import load_session, replay_session
from gateway.ops.supervisor import Gateway
from gateway.trace.export import MissingExtra, export_trace
from gateway.trace.plot import arrival_runs, limits_for_trace, plot_overview, plot_pose_convergence
from gateway.trace.read import read_trace
from sim_devices.cell import CellSpec, EmulatedCell
from sim_devices.program import PointProgram
from sim_devices.recorded_program import RecordedProgram, program_setpoints_deg
from sim_devices.robot_rsi import LagDeadTimeServo, SensorInputs
from tests.support.net import free_udp_port

HOME = KR210_HOME_DEG
POINTS = [(5.0, -82.0, 86.0, 0.0, 10.0, 0.0), (-2.0, -92.0, 95.0, 0.0, 15.0, 0.0)]
OFFSETS = (0.02, -0.015, 0.01, 0.0, 0.0, 0.0)
CYCLES = 450
PATHS = {1: "e201-pty", 2: "modbus"}  # two driver hosts: quick to start
# Lockstep runs many cycles per wall-clock millisecond, while the gratings' drivers poll in
# wall-clock time: on a loaded machine a driver stalled for the 20 ms stale limit would make
# 250 cycles DEGRADED in a blink and latch FAULT. Degraded cycles only hold; never latch here.
NO_FAULT_LATCH = "[limits]\ndegraded_fault_cycles = 1000000\n"
PACE_S = 0.002  # and each lockstep cycle takes at least this much wall time (the emulators get the GIL)
START_TIMEOUT_S = 300.0  # process start-up on a machine shared with other work can be slow
REPLY_TIMEOUT_S = 5.0  # a lockstep reply is late only after this: no timing is judged here


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """A short armed session: two points, 450 lockstep cycles of 12 ms; yields the trace dir."""
    base = tmp_path_factory.mktemp("recording")
    program = PointProgram(POINTS, HOME, settle_timeout_s=3.0, speed_fraction=0.3)
    spec = CellSpec(
        gateway_port=free_udp_port(),
        cycle_ms=12,
        lockstep=True,
        program=program,
        paths=PATHS,
        lockstep_min_period_s=PACE_S,
        output_offset_deg=OFFSETS,
    )
    with EmulatedCell(spec) as cell:
        (base / "cell.toml").write_text(
            cell.cell_toml(trace_dir=base / "traces", mode="feedback", extra=NO_FAULT_LATCH)
        )
        gateway = Gateway(str(base / "cell.toml"), arm=True, log=lambda m: None)
        gateway.start(ready_timeout_s=START_TIMEOUT_S)
        cell.controller.settings = replace(cell.controller.settings, reply_timeout_s=REPLY_TIMEOUT_S)
        try:
            stats = cell.controller.run_cycles(CYCLES)
        finally:
            gateway.stop()
    assert stats.cycles == CYCLES and stats.late == 0 and stats.faulty == 0
    assert [r.timed_out for r in program.results] == [False, False]
    return base / "traces"


def assert_real_png(path: Path, min_kb: float = 15.0, max_kb: float = 400.0) -> np.ndarray:
    size_kb = path.stat().st_size / 1024
    assert min_kb < size_kb < max_kb, f"{path.name}: {size_kb:.0f} KB"
    pixels = imread(path)[..., :3]
    assert pixels.shape[0] > 400 and pixels.shape[1] > 600
    assert pixels.std() > 0.08, "the image is (nearly) uniform"
    ink = np.mean(pixels.mean(axis=2) < 0.9)  # fraction of pixels that are not near-white
    assert 0.03 < ink < 0.8, f"{path.name}: {ink:.1%} of the pixels carry ink"
    return pixels


# --- plot -------------------------------------------------------------------------------


@pytest.mark.slow
def test_the_recording_has_one_arrival_per_point_and_settles(recording):
    trace = read_trace(recording)
    runs = arrival_runs(trace)
    assert len(runs) == len(POINTS)
    for (start, end), point in zip(runs, POINTS):
        assert trace["aspos.a1_deg"][start] - trace["corr.a1_deg"][start - 1] == pytest.approx(point[0], abs=1e-5)
        settled = (trace["flags"][start:end] & 1) == 1
        assert settled.any()
        assert np.abs(trace["j2.error_deg"][start:end][settled]).max() <= 0.0005


@pytest.mark.slow
def test_limits_come_from_the_cell_file_the_sidecar_names(recording):
    limits = limits_for_trace(recording)
    assert limits.cycle_ms == 12.0  # from the sidecar (the default would be 4)
    assert (limits.tolerance_deg, limits.coarse_threshold_deg, limits.step_deg, limits.total_deg) == (
        0.0005,
        0.01,
        0.005,
        0.5,
    )
    assert "cell.toml" in limits.source


@pytest.mark.slow
def test_overview_and_pose_plots_are_real_images(recording, tmp_path):
    trace = read_trace(recording)
    overview = plot_overview(trace, limits_for_trace(recording), tmp_path / "overview.png")
    assert_real_png(overview)
    pose = plot_pose_convergence(trace, 1, [1, 2], 0.0005, tmp_path / "pose2.png")
    assert_real_png(pose)
    only_a1 = plot_pose_convergence(trace, 0, [1], 0.0005, tmp_path / "pose1-a1.png")
    assert_real_png(only_a1)
    with pytest.raises(ValueError, match=r"pose index 2 .*has 2 arrival"):
        plot_pose_convergence(trace, 2, None, 0.0005, tmp_path / "none.png")
    with pytest.raises(ValueError, match=r"joint\(s\) \[4\]"):
        plot_pose_convergence(trace, 0, [4], 0.0005, tmp_path / "none.png")


@pytest.mark.slow
def test_plot_cli_writes_overview_and_pose_files(recording, tmp_path, capsys):
    out = tmp_path / "plots" / "run.png"
    assert (
        hilgw(
            [
                "trace",
                "plot",
                str(recording),
                "--out",
                str(out),
                "--pose",
                "1",
                "--joint",
                "1",
                "2",
                "--tolerance-deg",
                "0.001",
            ]
        )
        == 0
    )
    assert_real_png(out)
    assert_real_png(tmp_path / "plots" / "run-pose1.png")
    assert "tolerance 0.001 deg" in capsys.readouterr().out
    assert hilgw(["trace", "plot", str(recording), "--out", str(out), "--pose", "3"]) == 2
    assert "has 2 arrival" in capsys.readouterr().err
    assert hilgw(["trace", "plot", str(tmp_path / "nothing"), "--out", str(out)]) == 2


# --- export -----------------------------------------------------------------------------


@pytest.mark.slow
def test_parquet_round_trip_keeps_values_types_and_units(recording, tmp_path):
    pytest.importorskip("pyarrow", reason="the optional export extra pyarrow is not installed")
    import pyarrow.parquet as pq

    out = export_trace(recording, "parquet", tmp_path / "trace.parquet")
    trace = read_trace(recording)
    table = pq.read_table(out)
    assert table.column_names == list(trace)
    for name, values in trace.items():
        back = table[name].to_numpy()
        assert back.dtype == values.dtype, name
        assert np.array_equal(back, values, equal_nan=True), name
    assert table.schema.field("j1.error_deg").metadata[b"unit"] == b"deg"
    assert b'"cycle_ms": 12' in table.schema.metadata[b"hilgw.sidecar"]


@pytest.mark.slow
def test_mf4_round_trip_keeps_values_units_and_time(recording, tmp_path):
    pytest.importorskip("asammdf", reason="the optional export extra asammdf is not installed")
    from asammdf import MDF

    out = export_trace(recording, "mf4", tmp_path / "trace.mf4")
    trace = read_trace(recording)
    mdf = MDF(out)
    try:
        for name, values in trace.items():
            if name == "time_s":
                continue
            signal = mdf.get(name)
            assert signal.samples.dtype == values.dtype, name
            assert np.array_equal(signal.samples, values, equal_nan=True), name
        seq = mdf.get("seq")
        assert seq.timestamps[0] == 0.0
        assert seq.timestamps[-1] == pytest.approx((trace["recv_ns"][-1] - trace["recv_ns"][0]) / 1e9)
        assert mdf.get("j2.angle_deg").unit == "deg"
        assert mdf.header.start_time.timestamp() == pytest.approx(float(trace["time_s"][0]), abs=1e-3)
    finally:
        mdf.close()


@pytest.mark.parametrize(
    "fmt, module, pin", [("parquet", "pyarrow", "pyarrow==26.0.1"), ("mf4", "asammdf", "asammdf==8.8.28")]
)
def test_a_missing_extra_names_the_package_and_the_pip_command(tmp_path, monkeypatch, capsys, fmt, module, pin):
    # An empty trace directory: the missing extra is named before any trace is read.
    empty = tmp_path / "traces"
    empty.mkdir()
    monkeypatch.setitem(sys.modules, module, None)  # import now fails as if not installed
    with pytest.raises(MissingExtra, match=rf"pip install '{pin}'"):
        export_trace(empty, fmt, tmp_path / "out")
    assert hilgw(["trace", "export", str(empty), "--format", fmt, "--out", str(tmp_path / "out")]) == 1
    assert module in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


# --- replay -----------------------------------------------------------------------------


def test_program_setpoints_subtract_the_correction_of_the_previous_reply():
    program = np.array([[1.0, 2, 3, 4, 5, 6], [1.5, 2, 3, 4, 5, 6], [2.0, 2.5, 3, 4, 5, 6], [2.0, 2.5, 3, 4, 5, 6]])
    corr = np.zeros((4, 6))
    corr[1:, 0] = [0.01, 0.02, 0.025]
    corr[2:, 1] = [-0.004, -0.008]
    aspos = program + np.vstack([corr[:1], corr[:-1]])  # the robot adds the last reply's correction
    columns = {
        **{f"aspos.a{a}_deg": aspos[:, a - 1] for a in range(1, 7)},
        **{f"corr.a{a}_deg": corr[:, a - 1] for a in range(1, 7)},
    }
    assert np.allclose(program_setpoints_deg(columns), program, rtol=0, atol=1e-12)
    assert np.array_equal(program_setpoints_deg(columns, aspos_includes_correction=False), aspos)
    columns["aspos.a3_deg"] = np.array([3.0, np.nan, 3.0, 3.0])
    with pytest.raises(ValueError, match="trace row 1"):
        program_setpoints_deg(columns)
    with pytest.raises(ValueError, match="aspos.a1_deg"):
        program_setpoints_deg({})


def test_recorded_program_hands_out_rows_in_order_then_holds_the_last():
    rows = np.arange(18, dtype=float).reshape(3, 6)
    program = RecordedProgram(rows)
    assert program.start_deg == tuple(rows[0]) and not program.done
    inputs = SensorInputs(True, {})
    assert np.array_equal(program.setpoint_deg(0.012, inputs), rows[1])
    assert np.array_equal(program.setpoint_deg(0.024, inputs), rows[2]) and program.done
    assert np.array_equal(program.setpoint_deg(0.036, inputs), rows[2])
    assert program.settled == [True, True, True]


@pytest.mark.slow
def test_replay_into_a_fresh_gateway_sends_the_recorded_setpoints(recording, tmp_path):
    session = load_session(recording)
    recorded = read_trace(recording)
    assert len(session.setpoints_deg) == CYCLES and session.cycle_ms == 12 and session.ipoc_step == 1
    assert session.ipoc_start == int(recorded["ipoc"][0]) and session.mode.value == "absolute"
    # The fresh cell's gratings read the replaying controller's axes (shared plant).
    plant = LagDeadTimeServo(session.setpoints_deg[0])

    def from_plant(joint, _controller):
        return lambda: float(plant.actual_deg[joint - 1]) + OFFSETS[joint - 1]

    spec = CellSpec(
        gateway_port=free_udp_port(), cycle_ms=12, lockstep=True, paths=PATHS, angle_source_factory=from_plant
    )
    with EmulatedCell(spec) as cell:
        (tmp_path / "cell.toml").write_text(
            cell.cell_toml(trace_dir=tmp_path / "traces", mode="feedback", extra=NO_FAULT_LATCH)
        )
        gateway = Gateway(str(tmp_path / "cell.toml"), arm=True, log=lambda m: None)
        gateway.start(ready_timeout_s=START_TIMEOUT_S)
        try:
            result, program = replay_session(
                session,
                cell.ethernet_config_path,
                ("127.0.0.1", spec.gateway_port),
                lockstep=True,
                plant=plant,
                lockstep_min_period_s=PACE_S,
                reply_timeout_s=REPLY_TIMEOUT_S,
            )
        finally:
            gateway.stop()
    assert (result.cycles, result.late, result.faulty, result.stopped_early) == (CYCLES, 0, 0, False)
    assert program.done
    replayed = read_trace(tmp_path / "traces")
    assert len(replayed["seq"]) == CYCLES
    # What the controller sent, less the fresh gateway's own corrections, is the recorded
    # program (ASPos travels with 6 decimals: 1e-6 deg either way).
    sent = program_setpoints_deg(replayed)
    assert np.abs(sent - session.setpoints_deg).max() <= 1.1e-6
    # ...and the fresh gateway really compensated on its own: the same poses, settled, with
    # corrections of its own making (not a copy of the recording's).
    assert len(arrival_runs(replayed)) == len(POINTS)
    assert result.settled_cycles > 0 and result.recorded_settled_cycles > 0
    assert replayed["corr.a1_deg"][-1] == pytest.approx(-OFFSETS[0], abs=0.0006)
    assert not np.array_equal(replayed["corr.a1_deg"], recorded["corr.a1_deg"])


@pytest.mark.slow
def test_replay_cli_refuses_bad_input_by_name(recording, tmp_path, capsys):
    assert (
        hilgw(
            [
                "trace",
                "replay",
                str(tmp_path / "none"),
                "--ethernet-config",
                str(tmp_path / "x.xml"),
                "--gateway",
                "127.0.0.1:59152",
            ]
        )
        == 2
    )
    assert "not a directory" in capsys.readouterr().err
    assert (
        hilgw(
            [
                "trace",
                "replay",
                str(recording),
                "--ethernet-config",
                str(tmp_path / "x.xml"),
                "--gateway",
                "127.0.0.1:59152",
            ]
        )
        == 2
    )
    assert "x.xml" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        hilgw(["trace", "replay", str(recording), "--ethernet-config", "x.xml", "--gateway", "localhost"])
    assert "expected HOST:PORT" in capsys.readouterr().err
