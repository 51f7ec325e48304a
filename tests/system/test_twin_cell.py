"""The twin behind the emulated cell, closed by the real gateway (UDP, device paths, loop)."""

from __future__ import annotations

import numpy as np
import pytest

from control.robot_description import KR210_HOME_DEG
from gateway.ops.supervisor import Gateway
from sim_devices.budget import load_budget
from sim_devices.cell import CellSpec, EmulatedCell
from sim_devices.program import PointProgram
from sim_devices.tracker import EmulatedTracker, read_tracker_csv
from sim_devices.twin import KR210Twin
from sim_devices.twin_plant import TwinAxisPlant
from tests.support.net import free_udp_port

pytestmark = pytest.mark.slow  # whole-stack run: make test-quick leaves it out

HOME = KR210_HOME_DEG
POINTS = [(5.0, -80.0, 95.0, 0.0, 30.0, 0.0), (-3.0, -70.0, 100.0, 2.0, 45.0, 0.0)]


def test_gateway_holds_the_twins_output_side_through_real_backlash(tmp_path) -> None:
    twin = KR210Twin(load_budget(), seed=3)
    plant = TwinAxisPlant(twin, HOME)
    tracker = EmulatedTracker(twin, tmp_path / "points.csv", truth=plant.smr_base_mm)
    held: list[np.ndarray] = []

    def on_measure(index: int, time_s: float, inputs: object) -> None:
        held.append(plant.output_deg)
        tracker.on_measure(index, time_s, inputs)

    # Settled timeout in virtual s: lockstep RSI runs in virtual time, the driver processes
    # in wall time; on a loaded machine the gateway holds (DEGRADED) while samples are stale.
    program = PointProgram(POINTS, HOME, settle_timeout_s=15.0, on_measure=on_measure)
    spec = CellSpec(
        gateway_port=free_udp_port(),
        cycle_ms=12,
        lockstep=True,
        program=program,
        paths={1: "e201-pty", 2: "cia406", 3: "modbus"},
        start_deg=HOME,
        plant=plant,
        readhead_params=twin.readhead_params,
        angle_source_factory=plant.angle_source_factory,
    )
    with EmulatedCell(spec) as cell:
        assert [e["radius_mm"] for e in cell.encoders] == [450.0, 400.0, 350.0]  # nominal to the gateway
        assert cell.readheads[2].params.radius_mm == twin.draw.gratings[1].radius_mm  # true on the arc
        (tmp_path / "cell.toml").write_text(cell.cell_toml(trace_dir=tmp_path / "traces", mode="feedback"))
        gateway = Gateway(str(tmp_path / "cell.toml"), arm=True, log=lambda m: None)
        gateway.start()
        try:
            for _ in range(40):  # until the program is through (at most 4000 cycles)
                stats = cell.controller.run_cycles(100)
                if program.done:
                    break
        finally:
            gateway.stop()
    tracker.close()
    assert stats.late == 0 and stats.faulty == 0
    assert len(program.results) == 2 and all(not r.timed_out for r in program.results)
    for point, q_out in zip(POINTS, held):
        for joint in (1, 2, 3):
            reading = twin.grating_reading_deg(joint, q_out[joint - 1], twin.nominal_calibration(joint))
            assert abs(reading - point[joint - 1]) <= 0.0006  # the loop's tolerance at Settled
    # The loop removed A1-A3's own errors: the motor side carries the correction.
    correction = cell.controller.total_correction_deg[:3]
    assert np.max(np.abs(correction)) > 0.003
    assert [p.name for p in read_tracker_csv(tmp_path / "points.csv")] == ["P0000", "P0001"]
