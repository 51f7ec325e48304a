"""A PDO's sample time is when the bus received it, not when the driver got round to it: a
driver host that falls behind (a backlog in its receive path) must publish old positions as
old, so the loop's stale check sees them."""

import time

from drivers import cia406_profile as profile
from drivers.cia406 import Cia406Driver
from drivers.sample import SampleFlags
from tests.support.cia406_network import on_a_network

NODE = 11


def _driver_on_a_network():
    driver = Cia406Driver(node_id=NODE, joint=2, resolution_nm=1.0, stale_after_ms=20.0)
    return driver, on_a_network(driver)


def test_a_pdo_received_half_a_second_ago_is_published_as_half_a_second_old():
    driver, network = _driver_on_a_network()
    received_s = time.time() - 0.5  # the bus (kernel) timestamp of a frame still in the backlog
    before_ns = time.monotonic_ns()
    network.notify(profile.tpdo_cob_id(1, NODE), bytearray(profile.pack_position_status(1234, 0, 0)), received_s)
    sample = driver.latest()
    assert sample.raw_counts == 1234
    age_ms = (before_ns - sample.time_ns) / 1e6
    assert 450.0 <= age_ms <= 550.0
    assert sample.flags & SampleFlags.STALE and not sample.ok


def test_a_fresh_pdo_is_fresh_and_a_future_timestamp_is_clamped_to_now():
    driver, network = _driver_on_a_network()
    network.notify(profile.tpdo_cob_id(1, NODE), bytearray(profile.pack_position_status(7, 0, 0)), time.time())
    assert driver.latest().ok
    network.notify(profile.tpdo_cob_id(1, NODE), bytearray(profile.pack_position_status(8, 0, 0)), time.time() + 60)
    sample = driver.latest()
    assert sample.ok and sample.raw_counts == 8 and sample.time_ns <= time.monotonic_ns()
