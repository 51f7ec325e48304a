"""sd_notify datagrams and the heartbeat-gated watchdog feeder, over real AF_UNIX sockets."""

import os
import socket

import pytest

from gateway.ops.sdnotify import Notifier, WatchdogFeeder, watchdog_poll_interval_s, watchdog_usec
from gateway.ipc.status_block import COUNTER_NAMES, N_BUCKETS, StatusBlock


def _receiver(path):
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    sock.settimeout(2.0)
    return sock


def _pending(sock):
    messages = []
    sock.setblocking(False)
    try:
        while True:
            messages.append(sock.recv(4096).decode())
    except BlockingIOError:
        pass
    finally:
        sock.settimeout(2.0)
    return messages


def test_path_socket_messages(tmp_path):
    path = str(tmp_path / "notify")
    receiver = _receiver(path)
    notifier = Notifier(path)
    try:
        assert notifier.enabled
        assert notifier.ready("bound 0.0.0.0:59152")
        assert receiver.recv(4096) == b"READY=1\nSTATUS=bound 0.0.0.0:59152"
        notifier.watchdog()
        assert receiver.recv(4096) == b"WATCHDOG=1"
        notifier.status("ARMED\nsecond line")
        assert receiver.recv(4096) == b"STATUS=ARMED second line"
        notifier.watchdog_timeout(62_000_000)
        assert receiver.recv(4096) == b"WATCHDOG_USEC=62000000"
        notifier.stopping()
        assert receiver.recv(4096) == b"STOPPING=1"
    finally:
        notifier.close()
        receiver.close()


def test_abstract_namespace_from_environment(monkeypatch):
    name = f"hilgw-test-{os.getpid()}"
    receiver = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    receiver.bind(b"\0" + name.encode())
    receiver.settimeout(2.0)
    monkeypatch.setenv("NOTIFY_SOCKET", "@" + name)
    notifier = Notifier()
    try:
        assert notifier.ready()
        assert receiver.recv(4096) == b"READY=1"
    finally:
        notifier.close()
        receiver.close()


def test_no_socket_is_a_no_op(monkeypatch):
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    notifier = Notifier()
    assert not notifier.enabled
    assert notifier.ready() is False and notifier.watchdog() is False and notifier.stopping() is False


def test_vanished_socket_does_not_raise(tmp_path):
    notifier = Notifier(str(tmp_path / "nobody-listens"))
    assert notifier.watchdog() is False
    notifier.close()


def _write(block, heartbeat):
    block.write(heartbeat, 0, 0, False, False, 0, 0, [0] * len(COUNTER_NAMES), [(0.0, 0.0, 0, 0)] * 6, [0] * N_BUCKETS)


@pytest.fixture
def block():
    block = StatusBlock.create()
    yield block
    block.close()


def test_watchdog_fed_only_when_heartbeat_advances(tmp_path, block):
    path = str(tmp_path / "notify")
    receiver = _receiver(path)
    notifier = Notifier(path)
    reader = StatusBlock.attach(block.name)
    feeder = WatchdogFeeder(reader, notifier)
    try:
        assert feeder.poll() is False  # the loop has not written yet: no proof of life
        _write(block, 1)
        assert feeder.poll() is True
        assert feeder.poll() is False  # stuck loop: same heartbeat
        assert feeder.poll() is False
        _write(block, 2)
        _write(block, 3)
        assert feeder.poll() is True
        assert (feeder.fed, feeder.skipped) == (2, 3)
        assert _pending(receiver) == ["WATCHDOG=1", "WATCHDOG=1"]
        _write(block, 0)  # a restarted loop counts from 0 again: still proof of life
        assert feeder.poll() is True
    finally:
        reader.close()
        notifier.close()
        receiver.close()


def test_watchdog_poll_interval_from_systemd_environment():
    # A quarter of WatchdogSec: one poll that finds the heartbeat still leaves a ping within half.
    assert watchdog_poll_interval_s({"WATCHDOG_USEC": "2000000"}) == 0.5
    assert watchdog_poll_interval_s({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": str(os.getpid())}) == 0.5
    assert watchdog_usec({"WATCHDOG_USEC": "2000000"}) == 2_000_000
    assert watchdog_poll_interval_s({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": "1"}) is None  # not for us
    assert watchdog_poll_interval_s({}) is None and watchdog_poll_interval_s({"WATCHDOG_USEC": "0"}) is None
