"""`hilgw run` under a stand-in for systemd: a real AF_UNIX datagram socket as NOTIFY_SOCKET
and WATCHDOG_USEC=2 s. The watchdog means "the loop is alive": fed while the loop serves with
no robot at all, and no longer fed once the loop process is stopped (SIGSTOP)."""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import time

import pytest

from gateway.ops.procutil import descendants
from tests.support.paths import REPO_ROOT
from tests.support.net import free_udp_port

pytestmark = pytest.mark.slow  # whole-stack run: make test-quick leaves it out

WATCHDOG_USEC = 2_000_000


def _messages(sock: socket.socket, seconds: float) -> list[tuple[float, str]]:
    """Every datagram received within `seconds`, with its arrival time (monotonic)."""
    received = []
    deadline = time.monotonic() + seconds
    while (left := deadline - time.monotonic()) > 0:
        sock.settimeout(left)
        try:
            data = sock.recv(4096)
        except socket.timeout:
            break
        received.append((time.monotonic(), data.decode()))
    return received


def _largest_gap_s(times: list[float]) -> float:
    return max(b - a for a, b in zip(times, times[1:]))


def test_watchdog_fed_while_the_robot_is_silent_and_not_while_the_loop_is_stopped(tmp_path):
    port = free_udp_port()
    (tmp_path / "cell.toml").write_text(
        f'[rsi]\nrobot_ip = "127.0.0.1"\nlisten = "127.0.0.1"\nport = {port}\n\n'
        f'[control]\nmode = "none"\n\n[trace]\nenabled = false\n'
    )
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify.bind(str(tmp_path / "notify"))
    env = dict(
        os.environ,
        NOTIFY_SOCKET=str(tmp_path / "notify"),
        WATCHDOG_USEC=str(WATCHDOG_USEC),
        PYTHONUNBUFFERED="1",
        RUNTIME_DIRECTORY=str(tmp_path),
        STATE_DIRECTORY=str(tmp_path),
    )
    env.pop("WATCHDOG_PID", None)
    log = open(tmp_path / "gateway.log", "w+")
    supervisor = subprocess.Popen(
        [sys.executable, "-m", "cli", "run", "--config", str(tmp_path / "cell.toml"), "--status-interval-s", "0"],
        cwd=REPO_ROOT,
        env=env,
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    loop_pid = None
    try:
        ready = []
        deadline = time.monotonic() + 60
        while not ready and time.monotonic() < deadline and supervisor.poll() is None:
            ready = [m for _, m in _messages(notify, 0.5) if m.startswith("READY=1")]
        assert ready, f"no READY=1: {(tmp_path / 'gateway.log').read_text()}"
        match = re.search(r"loop pid (\d+)", (tmp_path / "gateway.log").read_text())
        assert match, (tmp_path / "gateway.log").read_text()
        loop_pid = int(match.group(1))
        assert loop_pid in descendants(supervisor.pid)

        # No robot for 10 s: the loop only times out on its socket, every cycle.
        silent = [t for t, m in _messages(notify, 10.0) if m == "WATCHDOG=1"]
        assert len(silent) >= 8, f"{len(silent)} feeds in 10 s of silence"
        largest = _largest_gap_s(silent)
        print(f"watchdog: {len(silent)} feeds in 10 s of robot silence, largest gap {largest:.3f} s")
        assert largest <= WATCHDOG_USEC / 2e6 + 0.2, f"largest gap between feeds {largest:.3f} s"

        os.kill(loop_pid, signal.SIGSTOP)
        stopped_at = time.monotonic()
        after = [t - stopped_at for t, m in _messages(notify, 3.0) if m == "WATCHDOG=1"]
        # At most the one poll that was already due may still see the last heartbeat change.
        print(f"watchdog: {len(after)} feeds in the 3 s after SIGSTOP of the loop, at {after} s")
        assert all(t < 0.6 for t in after), f"fed {after} s after the loop was stopped"
        assert len(after) <= 1

        os.kill(loop_pid, signal.SIGCONT)
        resumed = [t for t, m in _messages(notify, 2.0) if m == "WATCHDOG=1"]
        assert resumed, "feeding did not resume once the loop ran again"
    finally:
        if loop_pid is not None:
            try:
                os.kill(loop_pid, signal.SIGCONT)
            except ProcessLookupError:
                pass
        supervisor.send_signal(signal.SIGTERM)
        try:
            code = supervisor.wait(20)
        except subprocess.TimeoutExpired:
            supervisor.kill()
            code = supervisor.wait()
        notify.close()
        log.close()
    assert code == 0, (tmp_path / "gateway.log").read_text()
