"""The E201 driver against its emulator, back to back over a pty and over socket://.

The driver waits on the port's descriptor itself; URL handlers without one (rfc2217://,
spy://, ...) take pyserial's read_until path instead, run here over the pty ("pty-pyserial").

Every fault the emulator injects must show up as a flagged, counted sample, and no sample
marked ok may ever carry a wrong position.
"""

import threading
import time

import pytest

from drivers import SampleFlags, open_encoder
from drivers.e201 import E201Driver, _pollable_fd
from sim_devices.e201 import E201Device, E201Emulator, E201Faults
from sim_devices.readhead import Readhead, ReadheadParams
from tests.support.waiting import wait_for

ANGLE_DEG = 12.345
BITS = 26


class Recorder:
    """Keeps every published sample (the driver's sink runs in the driver thread)."""

    def __init__(self) -> None:
        self.samples = []
        self._lock = threading.Lock()

    def __call__(self, sample) -> None:
        with self._lock:
            self.samples.append(sample)

    def since(self, mark: int):
        with self._lock:
            return list(self.samples[mark:])

    def mark(self) -> int:
        with self._lock:
            return len(self.samples)


class PyserialReadsE201(E201Driver):
    """The driver as it runs on a URL handler without a pollable descriptor."""

    def _open(self) -> None:
        super()._open()
        self._fd = None
        self._raw_io = False


# The pty link is the quick set's; the TCP adapter and pyserial reads repeat every test on
# their own link (make test runs all three).
@pytest.fixture(
    params=["pty", pytest.param("tcp", marks=pytest.mark.slow), pytest.param("pty-pyserial", marks=pytest.mark.slow)]
)
def cell(request, tmp_path):
    readhead = Readhead(ReadheadParams(position_bits=BITS, radius_mm=400.0))
    readhead.set_angle_deg(ANGLE_DEG)
    device = E201Device(readhead, E201Faults(), seed=7)
    if request.param.startswith("pty"):
        emulator = E201Emulator(device, pty_link=str(tmp_path / "ttyE201"))
    else:
        emulator = E201Emulator(device, tcp=("127.0.0.1", 0))
    emulator.start()
    recorder = Recorder()
    options = {
        "url": emulator.address,
        "position_bits": BITS,
        "poll_hz": 500.0,
        "reply_timeout_ms": 10.0,
        "reopen_after_timeouts": 20,
    }
    if request.param == "pty-pyserial":
        driver = PyserialReadsE201(joint=2, resolution_nm=50.0, sink=recorder, **options)
    else:
        driver = open_encoder({"type": "e201", "joint": 2, "radius_mm": 400.0, **options}, sink=recorder)
    driver.start()
    yield readhead, device, emulator, driver, recorder
    driver.stop()
    emulator.close()


def assert_no_wrong_ok_sample(samples, expected_counts):
    wrong = [s for s in samples if s.ok and s.raw_counts != expected_counts]
    assert not wrong, wrong[:3]


def test_clean_link_streams_the_true_position(cell):
    readhead, _, _, driver, recorder = cell
    assert wait_for(lambda: driver.counters.frames >= 50)
    sample = driver.latest()
    assert sample.ok and sample.joint == 2
    assert sample.raw_counts == readhead.counts_at(ANGLE_DEG)
    assert sample.position_mm == pytest.approx(sample.raw_counts * 50e-6)
    seqs = [s.seq for s in recorder.since(0)]
    assert seqs == list(range(1, len(seqs) + 1))
    assert driver.counters.crc_errors == driver.counters.malformed == 0  # (a loaded CI may time out)


def test_raw_descriptor_io_on_ttys_and_sockets_pyserial_io_on_wrapping_handlers(cell, tmp_path):
    readhead, _, emulator, driver, _ = cell
    assert wait_for(lambda: driver.counters.frames >= 5)
    assert driver._raw_io == (driver._fd is not None)  # a plain tty / socket:// port
    if driver._fd is None or not emulator.address.startswith("/"):
        return
    # spy:// wraps a tty and logs what passes: its bytes must go through pyserial.
    url = f"spy://{emulator.address}?file={tmp_path / 'spy.log'}"
    driver.stop()
    spied = open_encoder(
        {
            "type": "e201",
            "joint": 2,
            "radius_mm": 400.0,
            "url": url,
            "position_bits": BITS,
            "poll_hz": 500.0,
            "reply_timeout_ms": 10.0,
        }
    )
    with spied:
        assert wait_for(lambda: spied.counters.frames >= 20)
        assert spied._fd is not None and not spied._raw_io
        assert spied.latest().raw_counts == readhead.counts_at(ANGLE_DEG)
    assert "4" in (tmp_path / "spy.log").read_text(errors="replace")


@pytest.mark.parametrize(
    "fault,flag,counter",
    [
        ({"crc_error_rate": 1.0}, SampleFlags.CRC_ERROR, "crc_errors"),
        ({"garbage_rate": 1.0}, SampleFlags.CRC_ERROR, "malformed"),
        ({"no_reply_rate": 1.0}, SampleFlags.TIMEOUT, "timeouts"),
        ({"slow_reply_ms": 25.0}, SampleFlags.TIMEOUT, "timeouts"),
    ],
    ids=["crc", "garbage", "no-reply", "slow"],
)
def test_link_faults_are_flagged_counted_and_recovered(cell, fault, flag, counter):
    readhead, device, _, driver, recorder = cell
    expected = readhead.counts_at(ANGLE_DEG)
    assert wait_for(lambda: driver.latest().ok)
    before = getattr(driver.counters, counter)
    mark = recorder.mark()
    for key, value in fault.items():
        setattr(device.faults, key, value)
    assert wait_for(lambda: getattr(driver.counters, counter) >= before + 5)
    assert wait_for(lambda: driver.latest().flags & flag)
    assert not driver.latest().ok
    device.faults = E201Faults()
    assert wait_for(lambda: driver.latest().ok)
    assert_no_wrong_ok_sample(recorder.since(mark), expected)


def test_partial_crc_corruption_never_yields_a_wrong_ok_sample(cell):
    readhead, device, _, driver, recorder = cell
    mark = recorder.mark()
    device.faults.crc_error_rate = 0.3
    assert wait_for(lambda: driver.counters.crc_errors >= 20)
    samples = recorder.since(mark)
    assert any(s.ok for s in samples)
    assert_no_wrong_ok_sample(samples, readhead.counts_at(ANGLE_DEG))


def test_slow_replies_are_not_taken_as_fresh_answers(cell):
    """A reply that arrives after its poll timed out must not pass as the next poll's.

    Every acquisition gets a new angle, logged with its time, so each ok sample can be traced
    back to the moment the readhead was read: none may be older than the reply timeout.
    """
    readhead, device, _, driver, recorder = cell
    reads = []

    def moving_angle() -> float:
        angle = ANGLE_DEG + 0.001 * len(reads)
        reads.append((angle, time.monotonic_ns()))
        return angle

    readhead.attach(moving_angle)
    # Over the 10 ms reply timeout, inside the driver's quiet period after it (2 x timeout):
    # a late reply taken as a later poll's answer would be at least 25 ms old.
    device.faults.slow_reply_ms = 25.0
    mark = recorder.mark()
    assert wait_for(lambda: driver.counters.timeouts >= 10)
    device.faults.slow_reply_ms = 5.0  # slow but in time: these must be accepted
    frames = driver.counters.frames
    assert wait_for(lambda: driver.counters.frames >= frames + 20)
    read_time_ns = {readhead.counts_at(angle): t for angle, t in list(reads)}
    ok_samples = [s for s in recorder.since(mark) if s.ok]
    assert ok_samples
    ages_ms = [(s.time_ns - read_time_ns[s.raw_counts]) / 1e6 for s in ok_samples]
    assert max(ages_ms) < 20.0, sorted(ages_ms)[-5:]  # 10 ms timeout + 10 ms for a stalled thread


def test_readhead_error_and_warning_bits(cell):
    readhead, _, _, driver, _ = cell
    assert wait_for(lambda: driver.latest().ok)
    readhead.status.error = True
    assert wait_for(lambda: driver.latest().flags & SampleFlags.ERROR)
    assert not driver.latest().ok
    assert driver.counters.error_bits > 0
    readhead.status.error = False
    readhead.status.warning = True
    assert wait_for(lambda: driver.latest().flags == SampleFlags.WARNING)
    assert driver.latest().ok  # nW: degraded signal, position still valid
    assert driver.counters.warning_bits > 0


@pytest.mark.parametrize("variant", [{"echo": True}, {"crlf": True}, {"echo": True, "crlf": True}])
def test_echo_and_crlf_variants_are_tolerated(cell, variant):
    readhead, device, _, driver, recorder = cell
    for key, value in variant.items():
        setattr(device.faults, key, value)
    time.sleep(0.05)
    mark = recorder.mark()
    frames = driver.counters.frames
    assert wait_for(lambda: driver.counters.frames >= frames + 50)
    samples = recorder.since(mark)[5:]
    assert samples and all(s.ok for s in samples)
    assert_no_wrong_ok_sample(samples, readhead.counts_at(ANGLE_DEG))


def test_unplug_and_replug_recover_without_restart(cell):
    readhead, _, emulator, driver, recorder = cell
    assert wait_for(lambda: driver.latest().ok)
    emulator.unplug()
    assert wait_for(lambda: not driver.latest().ok)
    assert wait_for(lambda: driver.counters.timeouts >= 3)
    emulator.replug()
    assert wait_for(lambda: driver.latest().ok, timeout_s=5.0)
    assert driver.counters.reconnects >= 1
    assert driver.latest().raw_counts == readhead.counts_at(ANGLE_DEG)


@pytest.mark.slow
def test_silent_adapter_is_reopened_and_resumes(cell):
    _, device, _, driver, _ = cell
    assert wait_for(lambda: driver.latest().ok)
    device.faults.silent = True
    assert wait_for(lambda: driver.counters.timeouts >= 25)
    device.faults.silent = False
    assert wait_for(lambda: driver.latest().ok, timeout_s=5.0)
    assert driver.counters.reconnects >= 1


def test_driver_with_no_device_reports_timeouts_and_stale(tmp_path):
    driver = open_encoder(
        {"type": "e201", "joint": 1, "url": str(tmp_path / "absent"), "position_bits": 26, "radius_mm": 400.0}
    )
    driver.start()
    try:
        assert wait_for(lambda: driver.counters.timeouts >= 1)
        sample = driver.latest()
        assert not sample.ok
        assert sample.flags & SampleFlags.TIMEOUT
        assert "cannot open" in driver.last_problem
    finally:
        driver.stop()


def test_stale_flag_follows_age():
    readhead = Readhead(ReadheadParams(position_bits=BITS))
    with E201Emulator(E201Device(readhead), tcp=("127.0.0.1", 0)) as emulator:
        driver = open_encoder(
            {
                "type": "e201",
                "joint": 1,
                "url": emulator.address,
                "position_bits": BITS,
                "radius_mm": 400.0,
                "stale_after_ms": 5.0,
            }
        )
        with driver:
            assert wait_for(lambda: driver.latest().ok)
            fresh = driver.latest()
            assert not driver.latest(now_ns=fresh.time_ns + 6_000_000).ok
            assert driver.latest(now_ns=fresh.time_ns + 6_000_000).flags & SampleFlags.STALE


def test_pollable_descriptor_is_found_for_ttys_and_sockets_only(cell):
    _, _, emulator, driver, _ = cell
    assert wait_for(lambda: driver.latest().ok)
    if isinstance(driver, PyserialReadsE201):
        assert driver._fd is None
    else:
        assert driver._fd is not None and driver._fd == driver._port.fileno()
    import serial

    loop = serial.serial_for_url("loop://", timeout=0.1)  # no fileno(): the pyserial path
    try:
        assert _pollable_fd(loop) is None
    finally:
        loop.close()
