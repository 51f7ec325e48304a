"""Cost of the status side processes: the PLC status server and the Prometheus exporter.

Measures, on loopback with both servers in their own processes (as in the service):
  - one status poll (StatusBlock.read + build_registers): the CPU the status server spends
    every 50 ms,
  - one metrics collection (read + all families + text exposition),
  - a Modbus TCP read of all input registers, client to server process and back,
  - an HTTP scrape of /metrics.
Writes bench/results/status_services.json. Nothing here runs in the loop process.
"""

from __future__ import annotations

import asyncio
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

from prometheus_client import generate_latest
from pymodbus.client import AsyncModbusTcpClient

from bench.common import percentiles_us, write_result
from gateway.ops import metrics, plc_status
from gateway.ipc.status_block import COUNTER_NAMES, N_BUCKETS, StatusBlock


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def _publish(block: StatusBlock, heartbeat: int) -> None:
    block.write(
        heartbeat,
        4_208_155 + heartbeat,
        1,
        True,
        False,
        0,
        0,
        [heartbeat] * len(COUNTER_NAMES),
        [(0.0001 * j, -0.0002 * j, 1_000_000, 0) for j in range(6)],
        [heartbeat] * N_BUCKETS,
    )


def _timed(function, repeat: int) -> list[int]:
    samples = []
    for _ in range(repeat):
        start = time.perf_counter_ns()
        function()
        samples.append(time.perf_counter_ns() - start)
    return samples


def _wait_for_port(port: int, deadline_s: float = 20.0) -> None:
    end = time.monotonic() + deadline_s
    while time.monotonic() < end:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return
        except OSError:
            time.sleep(0.05)
    raise RuntimeError(f"nothing listens on {port}")


async def _modbus_round_trips(port: int, repeat: int) -> list[int]:
    client = AsyncModbusTcpClient("127.0.0.1", port=port, timeout=3, retries=0)
    await client.connect()
    samples = []
    try:
        for _ in range(repeat):
            start = time.perf_counter_ns()
            response = await client.read_input_registers(0, count=plc_status.N_REGISTERS, device_id=1)
            samples.append(time.perf_counter_ns() - start)
            assert not response.isError()
    finally:
        client.close()
    return samples


def main() -> int:
    block = StatusBlock.create()
    _publish(block, 1)
    reader = StatusBlock.attach(block.name)
    snapshots = plc_status.StatusSnapshots(reader, commands_enabled=False)
    poll = _timed(snapshots.take, 20_000)
    registry = metrics.make_registry(reader)
    collect = _timed(lambda: generate_latest(registry), 2_000)

    status_port, metrics_port = _free_port(), _free_port()
    with tempfile.TemporaryDirectory() as tmp:
        cell = Path(tmp) / "cell.toml"
        cell.write_text(
            f'[rsi]\nrobot_ip = "127.0.0.1"\n'
            f'[plc]\nenabled = true\nlisten = "127.0.0.1"\nport = {status_port}\n'
            f'[metrics]\nenabled = true\nlisten = "127.0.0.1"\nport = {metrics_port}\n'
        )
        args = ["--config", str(cell), "--status-block", block.name]
        servers = [
            subprocess.Popen([sys.executable, "-m", module, *args], stderr=subprocess.DEVNULL)
            for module in ("gateway.ops.plc_status", "gateway.ops.metrics")
        ]
        try:
            _wait_for_port(status_port)
            _wait_for_port(metrics_port)
            modbus = asyncio.run(_modbus_round_trips(status_port, 2_000))
            url = f"http://127.0.0.1:{metrics_port}/metrics"
            scrape = _timed(lambda: urllib.request.urlopen(url, timeout=5).read(), 300)
        finally:
            for server in servers:
                server.terminate()
                server.wait(timeout=10)
    reader.close()
    block.close()

    result = {
        "status_poll": percentiles_us(poll),
        "metrics_collect_and_render": percentiles_us(collect),
        "modbus_read_all_input_registers": percentiles_us(modbus),
        "http_scrape": percentiles_us(scrape),
        "registers": plc_status.N_REGISTERS,
    }
    path = write_result("status_services", result)
    print(f"{'measurement':36} {'p50 us':>9} {'p99 us':>9} {'max us':>9}")
    for name, stats in result.items():
        if isinstance(stats, dict):
            print(f"{name:36} {stats['p50_us']:9.1f} {stats['p99_us']:9.1f} {stats['max_us']:9.1f}")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
