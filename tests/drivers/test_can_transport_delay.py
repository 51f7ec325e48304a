"""Sample age on slcan paths is honest about delays before the driver host: python-can stamps a
frame when it parses the line, so a CAN hub (or USB adapter) that holds frames back must not
make old positions look fresh. CiA 406 ages a TPDO from the SYNC it answers; BiSS over CAN
from its sequence number on the adapter's acquisition clock."""

from __future__ import annotations

import threading
import time

import canopen
import pytest
from canopen.sdo.exceptions import SdoCommunicationError

from drivers import cia406_profile as profile
from drivers.sequence_time import TIMEBASE_FRAMES, SequenceTimebase
from drivers.cia406 import BARRIER_FAILURES_TO_RECONNECT, Cia406Driver
from drivers.registry import open_encoder
from drivers.sample import SampleFlags
from sim_devices.biss_can import BissCanEmulator
from sim_devices.canhub import CanHub
from sim_devices.cia406 import Cia406Emulator
from sim_devices.readhead import Readhead, ReadheadParams
from tests.support.waiting import wait_for
from tests.support.cia406_network import on_a_network

NODE = 12
MS = 1_000_000
DELAY_MS = 30.0


# --- CiA 406: TPDO <-> SYNC matching, without a bus ------------------------------------------
def _sync_driver() -> tuple[Cia406Driver, canopen.Network]:
    driver = Cia406Driver(node_id=NODE, joint=2, resolution_nm=1.0, stale_after_ms=20.0, sync_period_ms=4.0)
    return driver, on_a_network(driver)


def _tpdo(network: canopen.Network, counts: int) -> None:
    network.notify(profile.tpdo_cob_id(1, NODE), bytearray(profile.pack_position_status(counts, 0, 0)), time.time())


def test_a_tpdo_is_as_old_as_the_sync_it_answers_first_in_first_out() -> None:
    driver, network = _sync_driver()
    now = time.monotonic_ns()
    driver._sync_sent(now - 50 * MS)  # a SYNC whose answer the hub held back for 50 ms
    driver._sync_sent(now - 46 * MS)
    _tpdo(network, 100)  # received just now, stamped just now by python-can
    first = driver.latest()
    assert first.raw_counts == 100 and first.time_ns == now - 50 * MS
    assert first.flags & SampleFlags.STALE and not first.ok
    _tpdo(network, 101)
    assert driver.latest().time_ns == now - 46 * MS
    _tpdo(network, 102)  # no SYNC left to answer: its age cannot be known
    extra = driver.latest()
    assert extra.raw_counts == 102 and extra.flags & SampleFlags.STALE and driver.unmatched_pdos == 1


def test_a_fresh_answer_is_fresh() -> None:
    driver, network = _sync_driver()
    driver._sync_sent(time.monotonic_ns())
    _tpdo(network, 7)
    assert driver.latest().ok and driver.unmatched_pdos == 0


class _Sdo:
    def __init__(self, fail: bool) -> None:
        self.fail = fail
        self.uploads: list[tuple[int, int]] = []

    def upload(self, index: int, subindex: int) -> bytes:
        self.uploads.append((index, subindex))
        if self.fail:
            raise SdoCommunicationError("No SDO response received")
        return (profile.DEVICE_TYPE_LINEAR).to_bytes(4, "little")


class _Node:
    def __init__(self, fail: bool = False) -> None:
        self.sdo = _Sdo(fail)


def test_resync_counts_unanswered_syncs_as_lost_and_starts_matching_afresh() -> None:
    driver, network = _sync_driver()
    now = time.monotonic_ns()
    for k in range(3):
        driver._sync_sent(now - (30 - 4 * k) * MS)
    _tpdo(network, 1)  # answers the first; the other two answers were lost
    assert not driver._resync_due()
    for k in range(2):  # two more come out stale on arrival: the third in a row calls for a barrier
        driver._sync_sent(now - (18 - 4 * k) * MS)
        _tpdo(network, 10 + k)
    assert driver._resync_due()
    node = _Node()
    driver._resync(node)  # type: ignore[arg-type]
    assert node.sdo.uploads == [(profile.DEVICE_TYPE, 0)]
    assert driver.counters.seq_gaps == 2 and driver.resyncs == 1 and driver._oldest_unanswered_age_ns() == 0
    assert not driver._resync_due()
    fresh = time.monotonic_ns()
    driver._sync_sent(fresh)
    _tpdo(network, 2)
    assert driver.latest().time_ns == fresh and driver.latest().ok


def test_an_unanswered_resync_clears_nothing_and_the_next_reads_another_object() -> None:
    driver, _ = _sync_driver()
    driver._sync_sent(time.monotonic_ns() - 200 * MS)  # no answer for longer than resync_after
    assert driver._resync_due()
    node = _Node(fail=True)
    driver._resync(node)  # type: ignore[arg-type]
    assert driver.counters.seq_gaps == 0 and driver.resync_failures == 1  # nothing is known to be lost
    assert driver._oldest_unanswered_age_ns() >= 200 * MS and not driver._resync_due()  # backs off
    driver._next_barrier_ns = 0
    for _ in range(BARRIER_FAILURES_TO_RECONNECT - 2):
        driver._resync(node)  # type: ignore[arg-type]
    with pytest.raises(OSError, match="re-alignment"):
        driver._resync(node)  # type: ignore[arg-type]
    assert node.sdo.uploads[:2] == [(0x1000, 0), (0x1001, 0)]


def test_resync_threshold_defaults() -> None:
    assert Cia406Driver(node_id=1, resolution_nm=1.0, sync_period_ms=4.0).resync_after_ns == 100 * MS
    assert Cia406Driver(node_id=1, resolution_nm=1.0, sync_period_ms=50.0).resync_after_ns == 200 * MS
    cyclic = Cia406Driver(node_id=1, resolution_nm=1.0, tpdo_mode="cyclic")
    assert not cyclic.sync_aged


# --- BiSS over CAN: the sequence time base, without a bus --------------------------------------
def test_timebase_regular_stream_keeps_its_constant_delay_and_confirms() -> None:
    base = SequenceTimebase(1 * MS)
    t0 = 10_000 * MS
    results = [base.frame(k % 256, t0 + k * MS + 2 * MS) for k in range(300)]  # 2 ms on the way, wraps
    assert [confirmed for _, confirmed in results[:TIMEBASE_FRAMES]] == [False] * TIMEBASE_FRAMES
    assert all(confirmed for _, confirmed in results[TIMEBASE_FRAMES:])
    # the constant part is invisible: each frame is dated to its own arrival
    assert all(abs(acquired - (t0 + k * MS + 2 * MS)) <= 1 for k, (acquired, _) in enumerate(results))


def test_timebase_dates_a_held_back_burst_by_its_sequence_numbers() -> None:
    base = SequenceTimebase(1 * MS)
    t0 = 10_000 * MS
    for k in range(50):
        base.frame(k, t0 + k * MS)
    burst_at = t0 + 80 * MS  # frames 50..79 were held and arrive together
    ages_ms = [(burst_at - base.frame(k, burst_at)[0]) / MS for k in range(50, 80)]
    assert ages_ms[0] == pytest.approx(30.0, abs=0.05) and ages_ms[-1] == pytest.approx(1.0, abs=0.05)
    assert all(a > b for a, b in zip(ages_ms, ages_ms[1:]))


def test_timebase_unwraps_a_gap_longer_than_the_counter() -> None:
    base = SequenceTimebase(1 * MS)
    t0 = 10_000 * MS
    for k in range(20):
        base.frame(k, t0 + k * MS)
    k = 20 + 300  # 300 frames lost: the counter wrapped once on the way
    acquired, confirmed = base.frame(k % 256, t0 + k * MS)
    assert acquired == t0 + k * MS and confirmed


def test_timebase_that_was_too_late_is_confirmed_again() -> None:
    base = SequenceTimebase(1 * MS)
    t0 = 10_000 * MS
    for k in range(20):  # the first frames all came 5 ms late (a burst at start)
        base.frame(k, t0 + 20 * MS + k * 0)
    acquired, confirmed = base.frame(20, t0 + 20 * MS + 1)  # on time: the base was wrong
    assert not confirmed
    for k in range(21, 21 + TIMEBASE_FRAMES):
        acquired, confirmed = base.frame(k, t0 + k * MS)
    assert confirmed


def test_biss_can_adapter_that_resent_its_frame_is_re_based_not_taken_for_a_delay() -> None:
    """A frozen adapter repeats one sequence number; when it numbers again its counter has lost
    the slots of the pause, so the time base is found again (flagged until confirmed) instead
    of every later frame looking as old as the pause."""
    from drivers.biss import encode
    from drivers.biss_can import BissCanDriver
    from drivers.biss_can_protocol import pack_frame

    driver = BissCanDriver(
        can_id=0x1A4, position_bits=26, frame_period_ms=4.0, resolution_nm=50.0, joint=4, stale_after_ms=20.0
    )
    word = encode(1234, 26)
    t0 = time.monotonic_ns() - 2_000 * MS
    for k in range(15):
        driver._on_frame(pack_frame(word, k + 1), t0 + 4 * k * MS)
    assert driver.latest(t0 + 56 * MS).ok
    for k in range(15, 115):  # 0.4 s of resends of frame 15
        driver._on_frame(pack_frame(word, 15), t0 + 4 * k * MS)
    assert driver.duplicates == 100
    resumed = t0 + 4 * 115 * MS
    driver._on_frame(pack_frame(word, 16), resumed)
    sample = driver.latest(resumed)
    assert sample.flags & SampleFlags.STALE and sample.time_ns == resumed  # unconfirmed, not 0.4 s old
    for k in range(1, 12):
        driver._on_frame(pack_frame(word, 16 + k), resumed + 4 * k * MS)
    sample = driver.latest(resumed + 44 * MS)
    assert sample.ok and sample.time_ns == resumed + 44 * MS


# --- through a CAN hub that holds frames back ------------------------------------------------
class _Recorder:
    """A driver sink: every published sample with the moment it was published."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.samples: list[tuple[int, object]] = []

    def __call__(self, sample) -> None:
        with self.lock:
            self.samples.append((time.monotonic_ns(), sample))

    def since(self, t_ns: int) -> list[tuple[int, object]]:
        with self.lock:
            return [(t, s) for t, s in self.samples if t >= t_ns]


def _readhead() -> Readhead:
    readhead = Readhead(ReadheadParams(position_bits=32, resolution_nm=50.0))
    readhead.set_angle_deg(1.0)
    return readhead


def _ages_after_the_delay(hub: CanHub, recorder: _Recorder, driver) -> list[float]:
    wait_for(lambda: driver.latest().ok, what="a usable sample before the delay")
    hub.forward_delay_s = DELAY_MS / 1000.0
    settled_ns = time.monotonic_ns() + int(3 * DELAY_MS * MS)  # frames in flight before it are not judged
    wait_for(
        lambda: len([s for _, s in recorder.since(settled_ns) if s.flags & SampleFlags.NO_DATA == 0]) >= 10,
        what="10 samples through the delaying hub",
    )
    return [(published - sample.time_ns) / MS for published, sample in recorder.since(settled_ns)]


@pytest.mark.slow
def test_cia406_samples_through_a_delaying_hub_are_at_least_as_old_as_the_delay() -> None:
    recorder = _Recorder()
    with CanHub() as hub:
        emulator = Cia406Emulator(_readhead(), node_id=NODE, interface="slcan", channel=hub.address).start()
        driver = open_encoder(
            {
                "type": "cia406",
                "joint": 2,
                "interface": "slcan",
                "channel": hub.address,
                "node_id": NODE,
                "sync_period_ms": 5.0,
                "heartbeat_ms": 0,
                "radius_mm": 400.0,
                "resolution_nm": 50.0,
                "stale_after_ms": 20.0,
                "sdo_timeout_ms": 2000.0,
            },
            sink=recorder,
        )
        try:
            driver.start()
            ages_ms = _ages_after_the_delay(hub, recorder, driver)
        finally:
            driver.stop()
            emulator.close()
    # SYNC out and TPDO back both wait in the hub: at least the one-way delay, so the loop's
    # 20 ms age limit refuses every one of them
    assert min(ages_ms) >= DELAY_MS, ages_ms


@pytest.mark.slow
def test_biss_can_samples_through_a_hub_that_starts_holding_frames_are_aged() -> None:
    recorder = _Recorder()
    with CanHub() as hub:
        emulator = BissCanEmulator(
            _readhead(), can_id=0x1A4, interface="slcan", channel=hub.address, rate_hz=500.0
        ).start()
        driver = open_encoder(
            {
                "type": "biss-can",
                "joint": 4,
                "interface": "slcan",
                "channel": hub.address,
                "can_id": 0x1A4,
                "position_bits": 32,
                "frame_period_ms": 2.0,
                "radius_mm": 400.0,
                "resolution_nm": 50.0,
                "stale_after_ms": 20.0,
                "silence_ms": 200.0,
            },
            sink=recorder,
        )
        try:
            driver.start()
            ages_ms = _ages_after_the_delay(hub, recorder, driver)
        finally:
            driver.stop()
            emulator.close()
    # the base was found before the hub began to hold frames; it may have drifted up 500 ppm since
    assert min(ages_ms) >= 0.95 * DELAY_MS, ages_ms
