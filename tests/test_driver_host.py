"""Drivers in their own process, publishing to the loop through shared memory."""

import time

from gateway.driver_host import group_by_link, start_host
from gateway.sample_board import CounterBoard, SampleBoard
from sim_devices.e201 import E201Device, E201Emulator
from sim_devices.readhead import Readhead, ReadheadParams


def test_host_process_publishes_samples_and_counters():
    readhead = Readhead(ReadheadParams(position_bits=26))
    readhead.set_angle_deg(-42.0)
    board, counters = SampleBoard.create(), CounterBoard.create()
    with E201Emulator(E201Device(readhead), tcp=("127.0.0.1", 0)) as emulator:
        options = {"type": "e201", "joint": 3, "url": emulator.address, "position_bits": 26, "radius_mm": 400.0}
        host = start_host("test", board, counters, [options])
        try:
            deadline = time.monotonic() + 5
            while time.monotonic() < deadline and (board.read(3) is None or not board.read(3).ok):
                time.sleep(0.01)
            sample = board.read(3)
            assert sample is not None and sample.ok and sample.joint == 3
            assert sample.raw_counts == readhead.counts_at(-42.0)
            assert abs(time.monotonic_ns() - sample.time_ns) < 1e9  # one monotonic clock across processes
            time.sleep(0.3)
            assert counters.read(3)["frames"] > 10
        finally:
            host.stop()
        assert not host.alive()
    board.close()
    counters.close()


def test_grouping_one_host_per_adapter_or_bus():
    groups = group_by_link([
        {"type": "e201", "joint": 1}, {"type": "e201", "joint": 2},
        {"type": "cia406", "joint": 3, "interface": "slcan", "channel": "socket://h:1"},
        {"type": "biss-can", "joint": 4, "interface": "slcan", "channel": "socket://h:1"},
    ])
    assert sorted(len(v) for v in groups.values()) == [1, 1, 2]
