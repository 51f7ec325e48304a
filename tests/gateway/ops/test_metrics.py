"""The Prometheus exporter, scraped over loopback HTTP and parsed with prometheus_client's parser."""

from __future__ import annotations

import urllib.request

import pytest
from prometheus_client import start_http_server
from prometheus_client.parser import text_string_to_metric_families

from gateway.ops import metrics
from gateway.loop.states import GatewayState
from gateway.ipc.status_block import COUNTER_NAMES, N_BUCKETS, SERVICE_BUCKETS_US, StatusBlock, bucket_index


SERVICE_SUM_NS = 900 * 80_000 + 85 * 1_200_000 + 4 * 4_500_000 + 20_000_000  # the replies _publish counts


def _publish(block, heartbeat=42):
    counters = {name: 0 for name in COUNTER_NAMES}
    counters.update(
        packets=1000, replies=990, rejected=4, wrong_source=2, drained=4, duplicates=1, gaps=3, clamps=17, sessions=1
    )
    histogram = [0] * N_BUCKETS
    histogram[bucket_index(80_000)] = 900  # 80 us
    histogram[bucket_index(1_200_000)] = 85  # 1.2 ms
    histogram[bucket_index(4_500_000)] = 4  # 4.5 ms: over the deadline
    histogram[N_BUCKETS - 1] = 1  # beyond 12 ms
    joints = [(0.0004, -0.012, 2_000_000, 0), (-0.0021, 0.03, 9_000_000, 4)] + [(0.0, 0.0, 0, 0)] * 4
    block.write(
        heartbeat,
        4_208_155,
        int(GatewayState.ARMED),
        True,
        True,
        0,
        2,
        [counters[name] for name in COUNTER_NAMES],
        joints,
        histogram,
        SERVICE_SUM_NS,
    )


@pytest.fixture
def exporter():
    block = StatusBlock.create()
    reader = StatusBlock.attach(block.name)
    server, thread = start_http_server(0, addr="127.0.0.1", registry=metrics.make_registry(reader, joints=(1, 2)))
    try:
        yield block, f"http://127.0.0.1:{server.server_port}/metrics"
    finally:
        server.shutdown()
        server.server_close()
        thread.join(timeout=5)
        reader.close()
        block.close()


def _scrape(url):
    with urllib.request.urlopen(url, timeout=5) as response:
        assert response.status == 200
        text = response.read().decode()
    samples = {}
    for family in text_string_to_metric_families(text):
        for sample in family.samples:
            samples[(sample.name, tuple(sorted(sample.labels.items())))] = sample.value
    return samples


def test_scrape_before_the_loop_publishes(exporter):
    block, url = exporter
    samples = _scrape(url)
    assert samples[("hilgw_up", ())] == 0.0
    assert not any(name == "hilgw_state_code" for name, _ in samples)


def test_scrape_counters_gauges_and_histogram(exporter):
    block, url = exporter
    _publish(block)
    samples = _scrape(url)
    assert samples[("hilgw_up", ())] == 1.0
    assert samples[("hilgw_rsi_packets_total", (("result", "replied"),))] == 990
    assert samples[("hilgw_rsi_packets_total", (("result", "rejected"),))] == 4
    assert samples[("hilgw_rsi_packets_total", (("result", "wrong_source"),))] == 2
    assert samples[("hilgw_rsi_ipoc_events_total", (("kind", "gap"),))] == 3
    assert samples[("hilgw_rsi_received_packets_total", ())] == 1000
    assert samples[("hilgw_clamps_total", ())] == 17
    assert samples[("hilgw_loop_cycles_total", ())] == 42
    assert samples[("hilgw_state", (("hilgw_state", "ARMED"),))] == 1.0
    assert samples[("hilgw_state", (("hilgw_state", "FAULT"),))] == 0.0
    assert samples[("hilgw_state_code", ())] == 1 and samples[("hilgw_armed", ())] == 1
    assert samples[("hilgw_robot_delay_packets", ())] == 2
    assert samples[("hilgw_sample_age_seconds", (("joint", "2"),))] == pytest.approx(0.009)
    assert samples[("hilgw_joint_error_degrees", (("joint", "1"),))] == pytest.approx(0.0004)
    assert samples[("hilgw_joint_correction_degrees", (("joint", "2"),))] == pytest.approx(0.03)
    assert ("hilgw_sample_age_seconds", (("joint", "3"),)) not in samples  # only configured joints
    assert samples[("hilgw_sample_unusable", (("joint", "1"),))] == 0.0
    assert samples[("hilgw_sample_unusable", (("joint", "2"),))] == 1.0  # flags 4: CRC error
    buckets = {
        labels[0][1]: value for (name, labels), value in samples.items() if name == "hilgw_service_time_seconds_bucket"
    }
    assert buckets["0.0001"] == 900  # cumulative: 80 us falls in le=100 us
    assert buckets["0.0015"] == 985
    assert buckets["0.004"] == 985  # the 4 ms deadline: 5 replies were later
    assert buckets["0.006"] == 989 and buckets["0.012"] == 989
    assert buckets["+Inf"] == 990
    assert len(buckets) == len(SERVICE_BUCKETS_US) + 1
    assert samples[("hilgw_service_time_seconds_count", ())] == 990
    assert samples[("hilgw_service_time_seconds_sum", ())] == pytest.approx(SERVICE_SUM_NS / 1e9)


def test_stale_heartbeat_is_down():
    block = StatusBlock.create()
    now = [100.0]
    try:
        collector = metrics.StatusCollector(block, clock=lambda: now[0])
        _publish(block, heartbeat=7)
        up = {
            m.name: m.samples[0].value
            for m in collector.collect()
            if m.name in ("hilgw_up", "hilgw_status_age_seconds")
        }
        assert up == {"hilgw_up": 1.0, "hilgw_status_age_seconds": 0.0}
        now[0] += 3.0  # heartbeat stands still
        up = {
            m.name: m.samples[0].value
            for m in collector.collect()
            if m.name in ("hilgw_up", "hilgw_status_age_seconds")
        }
        assert up == {"hilgw_up": 0.0, "hilgw_status_age_seconds": 3.0}
    finally:
        block.close()


def test_cumulative_buckets():
    histogram = [1] * N_BUCKETS
    pairs = metrics.cumulative_buckets(histogram)
    assert pairs[0] == ("5e-05", 1.0) and pairs[-2] == ("0.012", float(N_BUCKETS - 1))
    assert pairs[-1] == ("+Inf", float(N_BUCKETS))


def test_every_counter_is_mapped_to_a_named_metric():
    assert set(COUNTER_NAMES) == metrics._MAPPED
