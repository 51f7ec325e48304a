"""The demo's bus cell: all three paths stream through their drivers from one call."""

from __future__ import annotations

import pytest

from drivers.registry import open_encoder, validate_encoder
from sim_devices.bus_cell import BusCell
from tests.support.waiting import wait_for


@pytest.mark.slow
def test_every_path_of_the_bus_cell_streams_the_joint_angle() -> None:
    angles = {1: lambda: 10.0, 2: lambda: -5.0, 3: lambda: 0.25}
    # Every device and driver shares this one process here; a lighter bus keeps the GIL free enough
    # for the CiA 406 SDO set-up (the gateway runs drivers in their own processes).
    with BusCell(angles, biss_can_rate_hz=250.0, cia406_sync_ms=4.0) as cell:
        assert [e["type"] for e in cell.encoders] == ["cia406", "biss-can", "modbus"]
        for entry in cell.encoders:
            validate_encoder(entry)  # valid [[encoders]] entries as they stand
        drivers = [open_encoder(entry) for entry in cell.encoders]
        try:
            for driver in drivers:
                driver.start()
            for driver, path in zip(drivers, ("cia406", "biss-can", "modbus")):
                wait_for(lambda d=driver: d.counters.frames >= 10 and d.latest().ok, timeout_s=20.0, what=path)
                readhead = cell.readheads[path]
                assert driver.latest().raw_counts == readhead.counts_at(angles[driver.joint]())
                assert driver.latest().joint == cell.joints[path]
        finally:
            for driver in drivers:
                driver.stop()


def test_unknown_path_is_named() -> None:
    with pytest.raises(ValueError, match="unknown path"):
        BusCell(joints={"profibus": 4})
