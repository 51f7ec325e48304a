"""The emulated laser tracker: frame, noise, CSV round trip, PointProgram callback."""

from __future__ import annotations

import numpy as np
import pytest

from control.robot_description import KR210_HOME_DEG
from sim_devices.budget import load_budget
from sim_devices.program import PointProgram
from sim_devices.robot_rsi import SensorInputs
from sim_devices.tracker import CSV_HEADER, EmulatedTracker, read_tracker_csv
from sim_devices.twin import ErrorSources, KR210Twin
from sim_devices.twin_plant import ServoDynamics, TwinAxisPlant

BUDGET = load_budget()
HOME = KR210_HOME_DEG


def test_measurements_are_in_the_tracker_frame_with_the_budget_noise() -> None:
    twin = KR210Twin(BUDGET, seed=1)
    tracker = EmulatedTracker(twin)
    p = np.array([1900.0, 100.0, 1000.0])
    points = np.array([tracker.measure(p).xyz_mm for _ in range(3000)])
    expected = twin.tracker_from_base[:3, :3] @ p + twin.tracker_from_base[:3, 3]
    np.testing.assert_allclose(points.mean(axis=0), expected, atol=0.002)
    np.testing.assert_allclose(points.std(axis=0), BUDGET.tracker.sigma_mm, rtol=0.1)
    assert np.linalg.norm(expected - p) > 0.05  # the tracker frame is not the base frame
    quiet = EmulatedTracker(KR210Twin(BUDGET, seed=1, sources=ErrorSources.none()))
    np.testing.assert_array_equal(quiet.measure(p).xyz_mm, p)


def test_csv_round_trip_flushed_per_row(tmp_path) -> None:
    twin = KR210Twin(BUDGET, seed=2)
    path = tmp_path / "points.csv"
    clock = iter([1_800_000_000.25, 1_800_000_001.5, 1_800_000_002.75])
    tracker = EmulatedTracker(twin, path, clock=lambda: next(clock))
    written = [tracker.measure([1900.0 + k, -50.0 * k, 1000.0]) for k in range(2)]
    # flushed: readable while the tracker is still open
    assert path.read_text().splitlines()[0] == ",".join(CSV_HEADER)
    assert len(read_tracker_csv(path)) == 2
    written.append(tracker.measure([2000.0, 0.0, 900.0], name="extra"))
    tracker.close()
    back = read_tracker_csv(path)
    assert [p.name for p in back] == ["P0000", "P0001", "extra"]
    for a, b in zip(written, back):
        np.testing.assert_allclose(a.xyz_mm, b.xyz_mm, atol=5e-5)  # 4 decimals in the file
        assert a.timestamp == b.timestamp
    assert back[1].timestamp.timestamp() == pytest.approx(1_800_000_001.5)
    assert path.read_text().splitlines()[2].startswith("P0001,")


def test_bad_csv_is_refused_with_the_line(tmp_path) -> None:
    path = tmp_path / "bad.csv"
    path.write_text("Name,X,Y,Z,Timestamp\nP0,1.0,2.0,zz,2026-01-01T00:00:00Z\n")
    with pytest.raises(ValueError, match=r"bad.csv:2: bad number"):
        read_tracker_csv(path)
    path.write_text("a,b\n")
    with pytest.raises(ValueError, match="expected header"):
        read_tracker_csv(path)


def test_on_measure_from_a_point_program_measures_the_plant_truth(tmp_path) -> None:
    twin = KR210Twin(BUDGET, seed=3, sources=ErrorSources.only("zero_offsets"))
    plant = TwinAxisPlant(twin, HOME, ServoDynamics(dead_time_s=0.0, lag_time_constant_s=0.0))
    tracker = EmulatedTracker(twin, tmp_path / "p.csv", truth=plant.smr_base_mm)
    target = (5.0, -80.0, 95.0, 0.0, 30.0, 0.0)
    program = PointProgram([target], HOME, speed_fraction=1.0, settle_timeout_s=0.05, on_measure=tracker.on_measure)
    t = 0.0
    while not program.done:
        t += 0.012
        plant.step(program.setpoint_deg(t, SensorInputs(settled=False, text_values={})), 0.012)
    tracker.close()
    (point,) = read_tracker_csv(tmp_path / "p.csv")
    assert point.name == "P0000"
    np.testing.assert_allclose(point.xyz_mm, twin.settle(target, 1.0).smr_base_mm, atol=1e-4)
