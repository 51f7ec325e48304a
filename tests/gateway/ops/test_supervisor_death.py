"""A supervisor SIGKILLed while it waits for a child to come up must not leave that child
behind (it would hold the serial port / CAN channel a restarted gateway needs)."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.support.paths import REPO_ROOT


_SUPERVISOR = """
from gateway.ops.driver_host import start_host
from gateway.ipc.sample_board import CounterBoard, SampleBoard
board, counters = SampleBoard.create(), CounterBoard.create()
encoder = {"joint": 1, "type": "e201", "url": "socket://127.0.0.1:9", "radius_mm": 450.0,
           "resolution_nm": 1.0, "position_bits": 26}
start_host("e201-j1", board, counters, [encoder], ready_timeout_s=60.0)
"""


def _spawned_children(pid: int) -> list[int]:
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            cmdline = (entry / "cmdline").read_bytes()
        except OSError:
            continue
        ppid = int(stat.rsplit(")", 1)[1].split()[1])
        if ppid == pid and b"spawn_main" in cmdline:
            found.append(int(entry.name))
    return found


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.slow
def test_driver_host_exits_when_the_supervisor_is_killed_while_waiting_for_it():
    supervisor = subprocess.Popen([sys.executable, "-c", _SUPERVISOR], cwd=REPO_ROOT)
    try:
        deadline = time.monotonic() + 30
        hosts = []
        while not hosts and time.monotonic() < deadline:
            hosts = _spawned_children(supervisor.pid)
            time.sleep(0.005)
        assert hosts, "the driver host was never started"
        # The supervisor is now inside start_host's wait for the host's readiness.
        supervisor.send_signal(signal.SIGKILL)
        supervisor.wait(10)
        host = hosts[0]
        deadline = time.monotonic() + 20
        while _alive(host) and time.monotonic() < deadline:
            time.sleep(0.05)
        still_alive = _alive(host)
        if still_alive:
            os.kill(host, signal.SIGKILL)
        assert not still_alive, "the driver host outlived its SIGKILLed supervisor"
    finally:
        if supervisor.poll() is None:
            supervisor.kill()
