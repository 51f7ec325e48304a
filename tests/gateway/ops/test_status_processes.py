"""The status server and the metrics exporter as their own processes, as the supervisor starts them."""

from __future__ import annotations

import asyncio
import signal
import socket
import subprocess
import sys
import time
import urllib.request

from pymodbus.client import AsyncModbusTcpClient
import pytest

from gateway.ops import plc_status
from gateway.loop.states import GatewayState
from gateway.ipc.status_block import COUNTER_NAMES, N_BUCKETS, StatusBlock


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def _cell(tmp_path, status_port, metrics_port):
    path = tmp_path / "cell.toml"
    path.write_text(f"""
[rsi]
robot_ip = "127.0.0.1"
[plc]
enabled = true
listen = "127.0.0.1"
port = {status_port}
device_id = 1
poll_ms = 20.0
[metrics]
enabled = true
listen = "127.0.0.1"
port = {metrics_port}
""")
    return path


def _wait_for_port(port, process, deadline_s=20.0):
    end = time.monotonic() + deadline_s
    while time.monotonic() < end:
        assert process.poll() is None, process.communicate()[1]
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return
        except OSError:
            time.sleep(0.05)
    raise AssertionError(f"nothing listens on {port}")


def _stop(process):
    process.send_signal(signal.SIGTERM)
    try:
        return process.wait(timeout=10)
    finally:
        if process.poll() is None:
            process.kill()


def _publish(block, heartbeat, state):
    block.write(
        heartbeat,
        99,
        int(state),
        state == GatewayState.ARMED,
        False,
        0,
        0,
        [heartbeat] * len(COUNTER_NAMES),
        [(0.0, 0.0, 0, 0)] * 6,
        [0] * N_BUCKETS,
    )


@pytest.mark.slow
def test_processes_follow_the_status_block(tmp_path):
    block = StatusBlock.create()
    _publish(block, 5, GatewayState.PASSIVE)
    status_port, metrics_port = _free_port(), _free_port()
    cell = _cell(tmp_path, status_port, metrics_port)
    args = ["--config", str(cell), "--status-block", block.name]
    status = subprocess.Popen(
        [sys.executable, "-m", "gateway.ops.plc_status", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    exporter = subprocess.Popen(
        [sys.executable, "-m", "gateway.ops.metrics", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        _wait_for_port(status_port, status)
        _wait_for_port(metrics_port, exporter)
        _publish(block, 6, GatewayState.ARMED)

        async def read_state():
            client = AsyncModbusTcpClient("127.0.0.1", port=status_port, timeout=3, retries=0)
            try:
                assert await client.connect()
                for _ in range(100):  # the server copies the block every 20 ms
                    regs = (await client.read_input_registers(0, count=6, device_id=1)).registers
                    if regs[plc_status.IR_STATE] == GatewayState.ARMED:
                        return regs
                    await asyncio.sleep(0.05)
                return regs
            finally:
                client.close()

        regs = asyncio.run(read_state())
        assert regs[plc_status.IR_STATE] == GatewayState.ARMED and regs[5] == 6  # heartbeat low word
        with urllib.request.urlopen(f"http://127.0.0.1:{metrics_port}/metrics", timeout=5) as response:
            text = response.read().decode()
        assert 'hilgw_state{hilgw_state="ARMED"} 1.0' in text
        assert "hilgw_loop_cycles_total 6.0" in text
    finally:
        status_rc = _stop(status)
        exporter_rc = _stop(exporter)
    try:
        assert status_rc == 0, status.stderr.read()
        assert exporter_rc == 0, exporter.stderr.read()
        # Their exit must leave the loop's block alone (Python's resource tracker would unlink it).
        StatusBlock.attach(block.name).close()
    finally:
        block.close()


def test_attach_status_block_survives_a_reader_process_exit():
    block = StatusBlock.create()
    try:
        code = f"from gateway.ipc.status_reader import attach_status_block as a; a({block.name!r}).close()"
        result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=30)
        assert result.returncode == 0, result.stderr
        assert "leaked shared_memory" not in result.stderr
        StatusBlock.attach(block.name).close()  # still there
    finally:
        block.close()


@pytest.mark.slow
def test_missing_status_block_is_reported(tmp_path):
    cell = _cell(tmp_path, _free_port(), _free_port())
    for module in ("gateway.ops.plc_status", "gateway.ops.metrics"):
        result = subprocess.run(
            [sys.executable, "-m", module, "--config", str(cell), "--status-block", "hilgw-no-such-block"],
            capture_output=True,
            text=True,
            timeout=30,
        )
        assert result.returncode == 1 and "no status block named 'hilgw-no-such-block'" in result.stderr


@pytest.mark.slow
def test_side_processes_from_the_cell_file(tmp_path):
    from gateway.config import load_config
    from gateway.ops.side_processes import restart_dead, side_processes

    block = StatusBlock.create()
    _publish(block, 9, GatewayState.LOST)
    status_port, metrics_port = _free_port(), _free_port()
    helpers = side_processes(load_config(_cell(tmp_path, status_port, metrics_port)), block.name)
    assert [h.name for h in helpers] == ["plc-status", "metrics"]
    try:
        for helper in helpers:
            helper.start()
        _wait_for_port(status_port, _Alive(helpers[0]))
        _wait_for_port(metrics_port, _Alive(helpers[1]))
        with urllib.request.urlopen(f"http://127.0.0.1:{metrics_port}/metrics", timeout=5) as response:
            assert 'hilgw_state{hilgw_state="LOST"} 1.0' in response.read().decode()
        helpers[1].process.kill()
        helpers[1].process.join(5)
        assert restart_dead(helpers) == ["metrics"] and helpers[1].restarts == 1
        _wait_for_port(metrics_port, _Alive(helpers[1]))
    finally:
        codes = [helper.stop() for helper in helpers]
        block.close()
    assert codes == [0, 0]  # SIGTERM is an orderly stop for both


class _Alive:
    """Adapts a SideProcess to the poll() interface _wait_for_port expects."""

    def __init__(self, helper):
        self.helper = helper

    def poll(self):
        return None if self.helper.alive() else self.helper.process.exitcode

    def communicate(self):
        return "", f"{self.helper.name} exited with {self.helper.process.exitcode}"
