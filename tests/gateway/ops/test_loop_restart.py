"""A loop process that dies is restarted by the supervisor: PASSIVE whatever --arm and the
last ARM command said, holding the correction its predecessor last published, the supervisor
still running. Plus the restart policy (back-off, giving up) with a stand-in process."""

from __future__ import annotations

import os
import signal
import time

import pytest

from gateway.ops import supervisor as supervisor_module
from gateway.loop.states import GatewayState
from gateway.ipc.status_block import COUNTER_NAMES, N_BUCKETS, Command, StatusBlock
from gateway.ops.supervisor import Gateway
from tests.support.waiting import wait_for
from tests.support.net import free_udp_port


@pytest.mark.slow
def test_killed_loop_comes_back_passive_with_the_last_published_correction(tmp_path, monkeypatch):
    monkeypatch.setenv("STATE_DIRECTORY", str(tmp_path))
    monkeypatch.setenv("RUNTIME_DIRECTORY", str(tmp_path))
    port = free_udp_port()
    (tmp_path / "cell.toml").write_text(
        f'[rsi]\nrobot_ip = "127.0.0.1"\nlisten = "127.0.0.1"\nport = {port}\n\n'
        f'[control]\nmode = "none"\n\n[trace]\ndir = "{tmp_path / "traces"}"\n'
    )
    messages: list[str] = []
    gateway = Gateway(str(tmp_path / "cell.toml"), arm=True, log=messages.append)
    gateway.start()
    try:
        assert wait_for(gateway.read_status, what="first status").armed
        gateway.command(Command.ARM)  # left in the mailbox: the new loop must not act on it
        old_pid = gateway.loop_process.pid
        # The loop's last words: a correction it had sent (mode none never makes one, so the
        # test publishes it in the loop's place while the loop is stopped).
        held = (0.0125, -0.004, 0.002, 0.0, -0.001, 0.0005)
        os.kill(old_pid, signal.SIGSTOP)
        gateway.status.write(
            123,
            0,
            int(GatewayState.ARMED),
            True,
            False,
            0,
            0,
            [0] * len(COUNTER_NAMES),
            [(0.0, value, -1, 0) for value in held],
            [0] * N_BUCKETS,
        )
        os.kill(old_pid, signal.SIGKILL)
        gateway.loop_process.join(5)

        def restarted():
            assert gateway.watch() is None  # the supervisor goes on
            return gateway.loop_process.pid != old_pid and gateway.loop_process.is_alive()

        wait_for(restarted, timeout_s=60, what="a new loop process")
        status = wait_for(
            lambda: (s := gateway.read_status()) is not None and s.heartbeat != 123 and s, what="the new loop's status"
        )
        assert status.state == GatewayState.LOST or status.state == GatewayState.PASSIVE
        assert not status.armed
        assert [j.correction_deg for j in status.joints] == pytest.approx(held)
        time.sleep(0.3)  # its command poll has run: the old ARM stayed ignored
        assert not gateway.read_status().armed
        assert gateway.loop_restarts == 1
        assert any("restarting it PASSIVE" in m and "+0.0125" in m for m in messages), messages
        assert any("loop process restarted" in m for m in messages), messages
    finally:
        gateway.stop()


class _DeadProcess:
    exitcode = -9
    pid = 1

    def is_alive(self) -> bool:
        return False


def test_restart_back_off_and_giving_up(monkeypatch):
    """Consecutive restarts wait LOOP_RESTART_DELAYS_S; after the last the supervisor gives up."""
    monkeypatch.setattr(supervisor_module, "LOOP_RESTART_DELAYS_S", (0.0, 0.05))
    block = StatusBlock.create()
    messages: list[str] = []
    gateway = Gateway("(unused)", log=messages.append)
    gateway.status = block
    starts: list[tuple[bool, object]] = []

    def fake_start(arm, initial_total_deg, robot_silent_since_ns=None):
        starts.append((arm, initial_total_deg))
        gateway.loop_process = _DeadProcess()  # dies at once again
        gateway._loop_started_at = time.monotonic()

    gateway._start_loop = fake_start
    gateway.loop_process = _DeadProcess()
    gateway._loop_started_at = time.monotonic()
    try:
        assert gateway.watch() is None and starts == [(False, None)]  # first restart at once
        assert gateway.watch() is None and len(starts) == 1  # the second waits its back-off
        time.sleep(0.06)
        assert gateway.watch() is None and len(starts) == 2
        reason = gateway.watch()
        assert reason is not None and "giving up" in reason and len(starts) == 2
        # A loop that ran long enough before dying starts the back-off again.
        gateway._loop_started_at = time.monotonic() - supervisor_module.LOOP_STABLE_S
        assert gateway.watch() is None and len(starts) == 3
    finally:
        block.close()


def test_a_loop_that_died_in_fault_leaves_the_fault_for_its_successor(tmp_path, monkeypatch):
    """The loop saves its latch after a reply; one that died first still hands FAULT on."""
    from gateway.config import load_config
    from gateway.ops.fault_state import FaultStateFile, fault_state_path

    monkeypatch.setenv("STATE_DIRECTORY", str(tmp_path))
    (tmp_path / "cell.toml").write_text('[rsi]\nrobot_ip = "127.0.0.1"\nport = 49999\n')
    block = StatusBlock.create()
    gateway = Gateway(str(tmp_path / "cell.toml"), log=lambda m: None)
    gateway.config, gateway.status = load_config(tmp_path / "cell.toml"), block
    gateway._start_loop = lambda arm, total, silent_since_ns=None: None  # the restart itself is not the point here
    gateway.loop_process = _DeadProcess()
    store = FaultStateFile(fault_state_path(gateway.config.source, 49999))
    try:
        block.write(
            7,
            0,
            int(GatewayState.FAULT),
            False,
            False,
            0,
            0,
            [0] * len(COUNTER_NAMES),
            [(0.0, 0.0, -1, 0)] * 6,
            [0] * N_BUCKETS,
        )
        assert gateway.watch() is None
        assert store.load().startswith("FAULT latched when the loop process died")
        store.save("correction limit reached")  # the loop's own reason is never overwritten
        gateway._loop_restart_due = None
        assert gateway.watch() is None and store.load() == "correction limit reached"
    finally:
        block.close()
