"""Drivers never die silently: an unexpected exception in any driver thread is counted
(`internal_errors`), published as an ERROR sample, kept as `last_problem`, and followed by a
restart of the driver's I/O with a back-off; good samples resume and stop() still stops.

Each case injects one exception where the thread would meet it: the polling base (a minimal
subclass and the E201 driver against its emulator), BiSS-over-CAN (a decoder, python-can's
recv) and CiA 406 (its supervising thread, and a canopen callback in the notifier thread).
"""

from __future__ import annotations

import contextlib
import threading
import time
import uuid
from typing import Any, Callable, Iterator

import can
import pytest

from drivers.base import EncoderDriver, PollingDriver
from drivers.biss_can import BissCanDriver
from drivers.cia406 import Cia406Driver
from drivers.registry import open_encoder
from drivers.sample import EncoderSample, SampleFlags
from sim_devices.biss_can import BissCanEmulator
from sim_devices.cia406 import Cia406Emulator
from sim_devices.e201 import E201Device, E201Emulator, E201Faults
from sim_devices.readhead import Readhead, ReadheadParams
from tests.support.waiting import wait_for


class Recorder:
    """Every sample the driver publishes, with the driver's last problem at that moment (its
    sink runs in the driver's threads; a failure's problem is set before it is published)."""

    def __init__(self) -> None:
        self.driver: EncoderDriver | None = None
        self.samples: list[tuple[EncoderSample, str | None]] = []
        self._lock = threading.Lock()

    def __call__(self, sample: EncoderSample) -> None:
        problem = self.driver.last_problem if self.driver is not None else None
        with self._lock:
            self.samples.append((sample, problem))

    def snapshot(self) -> list[tuple[EncoderSample, str | None]]:
        with self._lock:
            return list(self.samples)


class FailOnce:
    """Calls through to `original`, except the `on_call`-th call, which raises `error`."""

    def __init__(self, original: Callable[..., Any], error: Exception, on_call: int = 5) -> None:
        self.original = original
        self.error = error
        self.on_call = on_call
        self.calls = 0
        self.raised = threading.Event()

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        self.calls += 1
        if self.calls == self.on_call:
            self.raised.set()
            raise self.error
        return self.original(*args, **kwargs)


class BreakingBuses:
    """A bus factory for a fresh virtual channel whose first bus fails inside python-can's recv
    (as a library bug would) on its `on_call`-th call; the later ones work."""

    def __init__(self, on_call: int) -> None:
        self.channel = f"crash-{uuid.uuid4().hex}"
        self.on_call = on_call
        self.opened: list[can.BusABC] = []

    def __call__(self) -> can.BusABC:
        bus = can.Bus(interface="virtual", channel=self.channel)
        if not self.opened:
            failing = FailOnce(bus.recv, RuntimeError("inside python-can"), self.on_call)
            bus.recv = failing  # type: ignore[method-assign]
        self.opened.append(bus)
        return bus


def _assert_crashed_flagged_and_recovered(
    driver: EncoderDriver, recorder: Recorder, text: str, restarted: Callable[[], bool] | None = None
) -> None:
    """One internal error, an ERROR sample naming it, the I/O set up again, good samples after."""
    wait_for(lambda: driver.counters.internal_errors >= 1, what="the internal error to be counted")
    wait_for(restarted or (lambda: driver.counters.reconnects >= 1), what="the restart")
    samples = recorder.snapshot()
    crashed = [i for i, (s, problem) in enumerate(samples) if s.flags & SampleFlags.ERROR]
    assert crashed, "no ERROR sample was published"
    sample, problem = samples[crashed[0]]
    assert not sample.ok and text in (problem or ""), problem
    assert problem.startswith("internal error in ")  # type: ignore[union-attr]
    frames = driver.counters.frames
    wait_for(lambda: driver.counters.frames > frames + 5 and driver.latest().ok, what="good samples again")
    assert any(s.ok for s, _ in recorder.snapshot()[crashed[0] + 1 :])
    assert driver.counters.internal_errors == 1
    thread = driver._thread  # type: ignore[attr-defined]
    assert thread is not None and thread.is_alive()


@contextlib.contextmanager
def running(emulator: Any, driver: EncoderDriver) -> Iterator[None]:
    """The driver started; afterwards stop() must still stop it, then the emulator closes."""
    driver.start()
    try:
        yield
    finally:
        _assert_stops(driver)
        emulator.close()


def _assert_stops(driver: EncoderDriver) -> None:
    thread = driver._thread  # type: ignore[attr-defined]
    started = time.monotonic()
    driver.stop()
    assert time.monotonic() - started < 2.0
    assert thread is not None and not thread.is_alive()


# --- the polling base ------------------------------------------------------------------------
class CountingDriver(PollingDriver):
    """A polling driver without a device: every poll publishes the next count."""

    type_name = "counting"

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(
            poll_hz=500.0,
            reconnect_min_s=0.01,
            reconnect_max_s=0.05,
            joint=1,
            resolution_nm=50.0,
            stale_after_ms=60_000.0,
            **kwargs,
        )
        self.opens = 0
        self.closes = 0
        self.count = 0

    def _open(self) -> None:
        self.opens += 1

    def _close(self) -> None:
        self.closes += 1

    def _poll_once(self) -> None:
        self.count += 1
        self.counters.frames += 1
        self._publish(self.count, SampleFlags.NONE, time.monotonic_ns())


@pytest.mark.parametrize(
    "where, error",
    [
        ("_poll_once", RuntimeError("injected bug")),
        ("_open", TypeError("injected bug")),  # not an OSError: not a missing device
        ("sink", KeyError("slot")),
    ],
)
def test_polling_base_counts_flags_and_restarts_after_any_exception(where: str, error: Exception) -> None:
    recorder = Recorder()
    if where == "sink":
        failing = FailOnce(recorder, error)
        driver = CountingDriver(sink=failing)
    else:
        driver = CountingDriver(sink=recorder)
        failing = FailOnce(getattr(driver, where), error, on_call=5 if where == "_poll_once" else 1)
        setattr(driver, where, failing)
    recorder.driver = driver
    driver.start()
    try:
        wait_for(failing.raised.is_set, what="the injected exception")
        # the first _open failed before the link was ever up: its retry is not a re-connect
        restarted = (lambda: driver.opens >= 1) if where == "_open" else None
        _assert_crashed_flagged_and_recovered(driver, recorder, f"{type(error).__name__}: {error}", restarted)
        assert driver.closes >= 1
    finally:
        _assert_stops(driver)


def test_a_driver_that_always_fails_backs_off_instead_of_spinning() -> None:
    driver = CountingDriver()
    driver._poll_once = lambda: (_ for _ in ()).throw(ValueError("decoder bug"))  # type: ignore[method-assign]
    driver.start()
    try:
        thread_clock = time.pthread_getcpuclockid(driver._thread.ident)  # type: ignore[union-attr, arg-type]
        time.sleep(0.5)
        cpu_s = time.clock_gettime(thread_clock)  # the driver thread's own CPU time
        restarts = driver.counters.internal_errors
        # back-off 10, 20, 40, then 50 ms: about a dozen in 0.5 s; a spinning loop makes thousands
        assert 3 <= restarts <= 20, restarts
        assert cpu_s < 0.1, cpu_s
        sample = driver.latest()
        assert sample.flags & SampleFlags.ERROR and not sample.ok
        assert "ValueError: decoder bug" in (driver.last_problem or "")
    finally:
        _assert_stops(driver)


def test_e201_decoder_exception_is_an_internal_error_and_the_port_is_reopened(monkeypatch) -> None:
    import drivers.e201 as e201

    readhead = Readhead(ReadheadParams(position_bits=26, radius_mm=400.0))
    readhead.set_angle_deg(3.0)
    emulator = E201Emulator(E201Device(readhead, E201Faults(), seed=1), tcp=("127.0.0.1", 0)).start()
    failing = FailOnce(e201.parse_position_reply, ValueError("decoder bug"), on_call=10)
    monkeypatch.setattr(e201, "parse_position_reply", failing)
    recorder = Recorder()
    driver = recorder.driver = open_encoder(
        {
            "type": "e201",
            "joint": 2,
            "radius_mm": 400.0,
            "url": emulator.address,
            "position_bits": 26,
            "poll_hz": 500.0,
            "stale_after_ms": 60_000.0,
        },
        sink=recorder,
    )
    with running(emulator, driver):
        _assert_crashed_flagged_and_recovered(driver, recorder, "ValueError: decoder bug")
        assert driver.latest().raw_counts == readhead.counts_at(3.0)


# --- BiSS over CAN ------------------------------------------------------------------------------
def _biss_can_pair(recorder: Recorder, channel: str, **options: Any) -> tuple[BissCanEmulator, BissCanDriver]:
    readhead = Readhead(ReadheadParams(position_bits=32))
    readhead.set_angle_deg(-4.0)
    emulator = BissCanEmulator(readhead, can_id=0x1A0, channel=channel, rate_hz=1000.0).start()
    driver = BissCanDriver(
        can_id=0x1A0,
        position_bits=32,
        interface="virtual",
        channel=channel,
        joint=2,
        stale_after_ms=60_000.0,
        silence_ms=30_000.0,
        reconnect_min_s=0.01,
        reconnect_max_s=0.1,
        sink=recorder,
        **options,
    )
    recorder.driver = driver
    return emulator, driver


def test_biss_can_decoder_exception_is_an_internal_error_and_the_bus_is_reopened(monkeypatch) -> None:
    import drivers.biss_can as biss_can

    monkeypatch.setattr(biss_can, "decode", FailOnce(biss_can.decode, ValueError("decoder bug"), on_call=10))
    recorder = Recorder()
    emulator, driver = _biss_can_pair(recorder, f"crash-{uuid.uuid4().hex}")
    with running(emulator, driver):
        _assert_crashed_flagged_and_recovered(driver, recorder, "ValueError: decoder bug")
        assert driver.latest().raw_counts == emulator.readhead.counts_at(-4.0)


def test_biss_can_exception_inside_python_can_recv_restarts_the_driver() -> None:
    recorder = Recorder()
    buses = BreakingBuses(on_call=20)
    emulator, driver = _biss_can_pair(recorder, buses.channel, bus_factory=buses)
    with running(emulator, driver):
        _assert_crashed_flagged_and_recovered(driver, recorder, "RuntimeError: inside python-can")
        assert len(buses.opened) == 2


# --- CiA 406 -------------------------------------------------------------------------------------
def _cia406_pair(recorder: Recorder, channel: str = "", **options: Any) -> tuple[Cia406Emulator, Cia406Driver]:
    channel = channel or f"crash-{uuid.uuid4().hex}"
    readhead = Readhead(ReadheadParams(position_bits=32, resolution_nm=50.0))
    readhead.set_angle_deg(2.0)
    emulator = Cia406Emulator(readhead, node_id=5, interface="virtual", channel=channel).start()
    driver = Cia406Driver(
        node_id=5,
        interface="virtual",
        channel=channel,
        sync_period_ms=2.0,
        heartbeat_ms=20,
        resolution_nm=50.0,
        joint=3,
        stale_after_ms=60_000.0,
        reconnect_min_s=0.01,
        reconnect_max_s=0.1,
        sink=recorder,
        **options,
    )
    recorder.driver = driver
    return emulator, driver


@pytest.mark.parametrize(
    "method, error, on_call",
    [
        ("_watch_heartbeat", KeyError("heartbeat"), 20),  # in the driver's own (supervising) thread
        # canopen calls the TPDO callback in python-can's notifier thread and only logs what it
        # raises: without the guard the sample would silently not be published
        ("_on_pdo", RuntimeError("inside the TPDO callback"), 10),
    ],
)
def test_cia406_exception_in_its_thread_or_a_canopen_callback_sets_the_node_up_again(
    method: str, error: Exception, on_call: int
) -> None:
    recorder = Recorder()
    emulator, driver = _cia406_pair(recorder)
    setattr(driver, method, FailOnce(getattr(driver, method), error, on_call))
    with running(emulator, driver):
        _assert_crashed_flagged_and_recovered(driver, recorder, f"{type(error).__name__}: {error}")
        assert driver.latest().raw_counts == emulator.readhead.counts_at(2.0)
        assert emulator.nmt_state == "OPERATIONAL"
        assert driver.counters.timeouts == 0  # a bug is not a lost link


def test_cia406_exception_inside_python_can_receive_is_an_internal_error_not_a_lost_link() -> None:
    """python-can's notifier keeps what its bus.recv raised; a bus error is a lost link, anything
    else a fault inside the library."""
    recorder = Recorder()
    buses = BreakingBuses(on_call=200)
    emulator, driver = _cia406_pair(recorder, buses.channel, bus_factory=buses)
    with running(emulator, driver):
        _assert_crashed_flagged_and_recovered(driver, recorder, "RuntimeError: inside python-can")
        assert len(buses.opened) == 2 and driver.counters.timeouts == 0
