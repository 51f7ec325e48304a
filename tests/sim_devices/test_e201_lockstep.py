"""Held E201 reads in lockstep: the real driver over a pty sees every cycle's state, one read
per cycle, and gets its link back from the emulator's thread afterwards."""

import os
import threading
import time

import pytest

from drivers import SampleFlags, open_encoder
from drivers.e201_protocol import parse_position_reply
from sim_devices.e201 import E201Device, E201Emulator
from sim_devices.e201_lockstep import E201LockstepServer
from sim_devices.readhead import Readhead, ReadheadParams

BITS = 26


class Latest:
    """The driver's sink: the newest sample and how many came."""

    def __init__(self) -> None:
        self.sample = None
        self.count = 0
        self._lock = threading.Lock()

    def __call__(self, sample) -> None:
        with self._lock:
            self.sample, self.count = sample, self.count + 1


@pytest.fixture
def link(tmp_path):
    readhead = Readhead(ReadheadParams(position_bits=BITS, radius_mm=400.0))
    readhead.set_angle_deg(1.0)
    emulator = E201Emulator(E201Device(readhead), pty_link=str(tmp_path / "ttyE201")).start()
    latest = Latest()
    # poll_hz far above the cycle rate: the held read, not the driver's clock, paces it. A
    # held read waits a whole cycle: the reply timeout covers that.
    driver = open_encoder(
        {
            "type": "e201",
            "joint": 1,
            "radius_mm": 400.0,
            "url": emulator.address,
            "position_bits": BITS,
            "poll_hz": 5000.0,
            "reply_timeout_ms": 2000.0,
        },
        sink=latest,
    )
    driver.start()
    deadline = time.monotonic() + 5.0
    while latest.count < 3 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert latest.count >= 3, "the driver never read the emulator"
    yield readhead, emulator, driver, latest
    driver.stop()
    emulator.close()


def test_every_cycle_state_reaches_the_driver_with_one_read_per_cycle(link):
    readhead, emulator, driver, latest = link
    server = E201LockstepServer([emulator])
    assert server.engage() == [] and server.engaged == 1
    try:
        for cycle in range(40):
            readhead.set_angle_deg(1.0 + 0.001 * cycle)  # a new state each cycle (~140 counts apart)
            reads_before = readhead.acquisitions
            assert server.cycle(2.0), f"cycle {cycle}: the driver did not ask again"
            # Once cycle() returns, the driver has published this cycle's state ...
            sample = latest.sample
            assert sample.flags == SampleFlags.NONE
            assert sample.raw_counts == readhead.counts_at(readhead.angle_deg()), f"cycle {cycle}: an older state"
            # ... from exactly one read of the readhead, though the driver polls at 5 kHz.
            assert readhead.acquisitions - reads_before == 1
            time.sleep(0.002)  # the gateway's part of a cycle: the next read waits meanwhile
            assert readhead.acquisitions - reads_before == 1
        assert server.timeouts == 0 and driver.counters.timeouts == 0
    finally:
        server.release()
    # Given back: the emulator's thread answers the driver's polls again on its own.
    count = latest.count
    time.sleep(0.1)
    assert latest.count > count + 10


def test_a_silent_host_times_out_the_cycle_and_set_up_commands_are_answered_at_once(tmp_path):
    readhead = Readhead(ReadheadParams(position_bits=BITS))
    emulator = E201Emulator(E201Device(readhead), pty_link=str(tmp_path / "ttyE201")).start()
    try:
        host = os.open(emulator.address, os.O_RDWR | os.O_NOCTTY)
        server = E201LockstepServer([emulator])
        assert server.engage() == []
        try:
            started = time.monotonic()
            assert not server.cycle(0.1)  # nobody asks for a position
            assert time.monotonic() - started >= 0.1 and server.timeouts == 1
            os.write(host, b"n\r")  # a driver re-opening the link powers the readhead first
            assert not server.cycle(0.1)
            assert os.read(host, 64) == b"ENCODER POWER ON\r"
            os.write(host, b"4\r")  # not answered before the next cycle's state exists ...
            assert not server.cycle(0.1)  # ... this cycle answers it, then waits for the next read
            reply = parse_position_reply(os.read(host, 64).rstrip(b"\r"), BITS)
            assert reply.crc_ok and reply.position == readhead.counts_at(readhead.angle_deg())
            assert readhead.acquisitions == 1
        finally:
            server.release()
            os.close(host)
    finally:
        emulator.close()


def test_held_reads_get_a_stale_limit_the_barrier_timeout_still_trips():
    from sim_devices.cell import CellSpec, EmulatedCell

    def e201_entries(**spec):
        with EmulatedCell(
            CellSpec(gateway_port=1, paths={1: "e201-tcp"}, lockstep=True, sync_sensors=True, **spec)
        ) as cell:  # started: the devices and their entries exist
            return [e for e in cell.encoders if e["type"] == "e201"]

    # The experiment's barrier waits up to 1 s: a machine hiccup shorter than half of that
    # leaves a held sample fresh, one the barrier gave up on is stale before it is used.
    (held,) = e201_entries(sensor_sync_timeout_s=1.0)
    assert held["stale_after_ms"] == 500.0 and held["reply_timeout_ms"] >= 1000.0
    (short,) = e201_entries()  # a 20 ms barrier keeps the gateway's default limit
    assert short["stale_after_ms"] == 20.0
    (free,) = e201_entries(hold_e201_reads=False, sensor_sync_timeout_s=1.0)
    assert "stale_after_ms" not in free  # polled freely: wall-clock age is the sample's age
