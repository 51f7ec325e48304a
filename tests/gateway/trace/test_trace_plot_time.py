"""`hilgw trace plot` on a lockstep trace: robot time on the x axis, pose labels that do not overprint."""

from __future__ import annotations

import argparse
from itertools import combinations

import numpy as np
import pytest
from matplotlib.lines import Line2D
from matplotlib.text import Annotation

from gateway.loop.states import GatewayState
from gateway.trace import plot
from gateway.trace.schema import TraceFlags

CYCLE_MS = 12.0
WALL_NS_PER_CYCLE = 800_000  # lockstep: a 12 ms cycle took 0.8 ms of wall time


def lockstep_trace(poses: int, cycles_per_pose: int, ipoc_step: int = 1) -> dict[str, np.ndarray]:
    """A synthetic lockstep trace of the columns the plots read: `poses` short stops, A1 and A2 gratings.

    Each stop: 10 cycles moving, then the robot stands (ARRIVED) while the error decays and settles.
    """
    n = poses * cycles_per_pose
    seq = np.arange(n, dtype=np.uint64)
    in_pose = np.arange(n) % cycles_per_pose
    arrived = in_pose >= 10
    settled = in_pose >= cycles_per_pose - 15
    flags = np.where(arrived, int(TraceFlags.ARRIVED), 0) | np.where(settled, int(TraceFlags.SETTLED), 0)
    error_deg = np.where(arrived, 0.02 * np.exp(-(in_pose - 10) / 8.0), np.nan)
    trace = {
        "seq": seq,
        "ipoc": (5_000 + seq * ipoc_step).astype(np.uint64),
        "recv_ns": (10**12 + np.arange(n) * WALL_NS_PER_CYCLE).astype(np.int64),
        "service_ns": np.full(n, 150_000, dtype=np.int64),
        "state": np.full(n, int(GatewayState.ARMED), dtype=np.uint8),
        "flags": flags.astype(np.uint32),
        "robot_delay": np.zeros(n, dtype=np.uint32),
        "late": np.zeros(n, dtype=np.uint32),
    }
    for joint in (1, 2):
        trace[f"j{joint}.error_deg"] = error_deg * joint
        trace[f"j{joint}.clamp_flags"] = np.zeros(n, dtype=np.uint32)
        trace[f"corr.a{joint}_deg"] = np.cumsum(np.nan_to_num(error_deg)) * 0.05
        trace[f"aspos.a{joint}_deg"] = np.full(n, 10.0 * joint)
    return trace


def test_robot_time_counts_cycles_from_the_ipoc() -> None:
    emulator = {"seq": np.array([0, 1, 3, 4, 5, 6]), "ipoc": np.array([100, 101, 103, 104, 10**9, 10**9 + 1])}
    # a dropped record (seq 2, IPOC 102) is one cycle of robot time; the jump to 1e9 is a new session
    assert plot.cycles_since_start(emulator).tolist() == [0, 1, 3, 4, 5, 6]
    krc = {"seq": np.arange(5), "ipoc": np.array([4800, 4812, 4824, 4824 + 25 * 12, 1_000])}
    # a millisecond-clock IPOC: +12 per cycle, a 25-cycle pause with the IPOC running on, then a restart
    assert plot.cycles_since_start(krc).tolist() == [0, 1, 2, 27, 28]
    no_ipoc = {"seq": np.array([7, 8, 10])}
    assert plot.cycles_since_start(no_ipoc).tolist() == [0, 1, 3]
    assert plot.trace_time_s(krc, "robot", 12.0)[3] == pytest.approx(27 * 0.012)
    with pytest.raises(ValueError, match="cycle_ms None"):
        plot.trace_time_s(krc, "robot", None)
    with pytest.raises(ValueError, match="time base 'ipoc'"):
        plot.trace_time_s(krc, "ipoc", 12.0)


@pytest.mark.slow
def test_lockstep_overview_draws_robot_time_and_pose_labels_do_not_overlap() -> None:
    trace = lockstep_trace(poses=60, cycles_per_pose=50)
    limits = plot.PlotLimits(cycle_ms=CYCLE_MS, source="test")
    figure = plot.overview_figure(trace, limits, dpi=60)
    error_axis = figure.axes[0]
    a1 = next(line for line in error_axis.get_lines() if isinstance(line, Line2D) and line.get_label() == "A1")
    robot_s = np.arange(len(trace["seq"])) * CYCLE_MS / 1000.0
    np.testing.assert_allclose(a1.get_xdata(), robot_s)  # 36 s of robot time, not the 2.4 s the wall clock took
    assert "robot time" in figure.axes[2].get_xlabel()

    labels = [t for t in error_axis.texts if isinstance(t, Annotation) and t.get_text().startswith("pose ")]
    assert len(labels) == 60
    renderer = figure.canvas.get_renderer()  # overview_figure laid the figure out, as savefig does
    shown = [label for label in labels if label.get_visible()]
    boxes = [label.get_window_extent(renderer) for label in shown]
    overlapping = [
        (a.get_text(), b.get_text()) for (a, p), (b, q) in combinations(zip(shown, boxes), 2) if p.overlaps(q)
    ]
    assert not overlapping, overlapping
    assert shown[0].get_text() == "pose 1"
    rows = {label.xyann[1] for label in shown}
    assert len(rows) > 1 and len(shown) >= 20  # dense poses are staggered over rows, not just thinned out
    everyone = [label.get_window_extent(renderer) for label in labels]
    for label in labels:  # the same labels all on one row would overprint: the test can fail
        label.set_visible(True)
        label.set_position((label.xyann[0], plot.POSE_LABEL_ROWS_PT[0]))
    one_row = [label.get_window_extent(renderer) for label in labels]
    assert any(p.overlaps(q) for p, q in zip(one_row, one_row[1:])) and len(everyone) == len(one_row)


@pytest.mark.slow
def test_pose_plot_and_cli_option_choose_the_time_base(tmp_path, monkeypatch) -> None:
    trace = lockstep_trace(poses=2, cycles_per_pose=60, ipoc_step=12)
    figures = []
    save = plot._save
    monkeypatch.setattr(
        plot, "_save", lambda figure, out_path, dpi: figures.append(figure) or save(figure, out_path, dpi)
    )
    out = plot.plot_pose_convergence(trace, 1, [1], 0.0005, tmp_path / "pose2.png", cycle_ms=CYCLE_MS, dpi=40)
    assert out.stat().st_size > 1000
    robot = next(line for line in figures[0].axes[0].get_lines() if line.get_label() == "A1")
    np.testing.assert_allclose(robot.get_xdata(), np.arange(50) * CYCLE_MS / 1000.0)  # 50 cycles standing
    assert "robot time" in figures[0].axes[1].get_xlabel()
    wall_s = plot.trace_time_s(trace, "wall", CYCLE_MS)
    np.testing.assert_allclose(wall_s[:50], np.arange(50) * WALL_NS_PER_CYCLE / 1e9)
    assert plot.time_label("wall", CYCLE_MS, "arrival").startswith("wall time since arrival [s]")
    parser = argparse.ArgumentParser()
    plot.add_arguments(parser)
    assert parser.parse_args(["traces"]).time_base == "robot"
    assert parser.parse_args(["traces", "--time", "wall"]).time_base == "wall"
    with pytest.raises(SystemExit):
        parser.parse_args(["traces", "--time", "ipoc"])
