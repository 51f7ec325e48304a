"""The operators' command channel: SO_PEERCRED checks, arm/disarm/reset against a real CycleLoop,
refusals with their reason, the persisted FAULT cleared by reset, every command logged."""

from __future__ import annotations

import json
import os
import re
import socket
import tempfile
from pathlib import Path

import pytest

from gateway.loop.states import GatewayState
from gateway.ops.command_socket import (
    CommandChannel,
    CommandServer,
    OperatorPolicy,
    PeerCredentials,
    process_groups,
    send_request,
)
from tests.support.live_loop import LiveLoop
from tests.support.waiting import wait_for

OPERATOR = PeerCredentials(pid=4242, uid=1001, gid=1001)
OPERATORS_GID = 3000


@pytest.fixture
def short_dir():
    """AF_UNIX paths are short (107 bytes): pytest's tmp_path can be longer."""
    with tempfile.TemporaryDirectory(prefix="hgc", dir="/tmp") as directory:
        yield Path(directory)


class SlowClear:
    """The loop's fault store, removing the file 0.2 s after it is told to."""

    def __init__(self, store):
        self.store = store

    def load(self):
        return self.store.load()

    def save(self, reason):
        self.store.save(reason)

    def clear(self):
        import time

        time.sleep(0.2)
        self.store.clear()


def channel_for(live: LiveLoop, messages: list[str]) -> CommandChannel:
    return CommandChannel(live.status, fault_store=live.fault_file, log=messages.append)


def test_policy_allows_root_the_service_user_and_the_operators_group_only():
    groups = {1001: {1001, OPERATORS_GID}, 1002: {1002, 20}}
    policy = OperatorPolicy(OPERATORS_GID, "hilgw-operators", service_uid=999, groups_of=lambda p, u, g: groups[u])
    assert policy.refusal(PeerCredentials(1, 0, 0)) is None
    assert policy.refusal(PeerCredentials(1, 999, 999)) is None
    assert policy.refusal(PeerCredentials(1, 1001, 1001)) is None  # a supplementary group
    refusal = policy.refusal(PeerCredentials(1, 1002, 1002))
    assert refusal == "uid 1002 is not root, the service user or a member of group hilgw-operators"


def test_process_groups_reads_this_process_supplementary_groups():
    assert set(os.getgroups()) | {os.getgid()} <= process_groups(os.getpid(), os.getuid(), os.getgid())


def test_a_peer_outside_the_group_is_refused_on_the_socket_and_nothing_is_posted(tmp_path, short_dir):
    messages: list[str] = []
    with LiveLoop(tmp_path / "fault.json") as live:
        wait_for(lambda: live.status.read() and live.status.read().heartbeat > 2, what="the loop's first beats")
        # This test process is the peer, seen as a foreign uid whose process lacks the group.
        policy = OperatorPolicy(OPERATORS_GID, "hilgw-operators", service_uid=os.getuid(), groups_of=lambda *a: {1002})
        server = CommandServer(
            short_dir / "cmd.sock",
            channel_for(live, messages),
            policy=policy,
            credentials=lambda connection: PeerCredentials(os.getpid(), 1002, 1002),
            log=messages.append,
        )
        server.start()
        try:
            assert (os.stat(short_dir / "cmd.sock").st_mode & 0o777) == 0o660
            answer = send_request(short_dir / "cmd.sock", {"command": "arm"})
            assert answer["ok"] is False and "not allowed" in answer["message"]
            assert "not root, the service user or a member of group hilgw-operators" in answer["message"]
            assert not live.status.read().armed
            assert any(m.startswith(f"operator channel refused uid 1002 (pid {os.getpid()}) at ") for m in messages)
        finally:
            server.stop()
        assert not (short_dir / "cmd.sock").exists()


def test_arm_and_disarm_over_the_socket_report_the_state_and_are_logged(tmp_path, short_dir):
    messages: list[str] = []
    with LiveLoop(tmp_path / "fault.json") as live:
        wait_for(lambda: live.status.read() and live.status.read().heartbeat > 2, what="the loop's first beats")
        server = CommandServer(short_dir / "cmd.sock", channel_for(live, messages), log=messages.append)
        server.start()
        try:
            answer = send_request(short_dir / "cmd.sock", {"command": "arm"})
            assert answer["ok"] is True, answer
            assert answer["armed"] is True and answer["state"] in ("ARMED", "DEGRADED")
            assert live.loop.machine.armed
            answer = send_request(short_dir / "cmd.sock", {"command": "disarm"})
            assert answer == {**answer, "ok": True, "armed": False, "state": "PASSIVE"}
            unknown = send_request(short_dir / "cmd.sock", {"command": "launch"})
            assert unknown["ok"] is False and "unknown command 'launch'" in unknown["message"]
        finally:
            server.stop()
    logged = [m for m in messages if m.startswith("operator command ")]
    assert len(logged) == 2
    pattern = (
        rf"operator command arm from uid {os.getuid()} \(pid {os.getpid()}\) at \d{{4}}-\d\d-\d\dT\d\d:\d\d:\d\dZ: done"
    )
    assert re.match(pattern, logged[0]), logged[0]


def test_arm_is_refused_in_a_latched_fault_with_its_reason_and_reset_clears_the_persisted_one(tmp_path):
    fault_path = tmp_path / "fault.json"
    LiveLoop(fault_path).fault_file.save("joint limit breached on A2")  # a fault from before this start
    messages: list[str] = []
    live = LiveLoop(fault_path)
    live.loop.fault_store = SlowClear(live.fault_file)  # the answer must wait for the file, not only the state
    with live:
        assert live.loop.state is GatewayState.FAULT
        channel = channel_for(live, messages)
        wait_for(lambda: live.status.read().heartbeat > 2, what="the loop's first beats")
        refused = channel.handle({"command": "arm"}, OPERATOR)
        assert refused["ok"] is False and refused["state"] == "FAULT"
        assert "FAULT is latched" in refused["message"] and "joint limit breached on A2" in refused["message"]
        assert "hilgw reset" in refused["message"]
        assert not live.loop.machine.armed  # nothing was posted
        done = channel.handle({"command": "reset"}, OPERATOR)
        assert done["ok"] is True and done["state"] == "PASSIVE" and done["armed"] is False, done
        assert not fault_path.exists() and live.fault_file.load() is None
        assert channel.handle({"command": "arm"}, OPERATOR)["ok"] is True
    assert [m.split(" from ")[0] for m in messages] == [
        "operator command arm",
        "operator command reset",
        "operator command arm",
    ]
    assert "uid 1001 (pid 4242)" in messages[0] and ": refused: " in messages[0]


def test_a_loop_whose_heartbeat_stands_still_gets_a_bounded_refusal(tmp_path):
    live = LiveLoop(tmp_path / "fault.json")  # not started: the status is published once, never again
    live.loop.publish_status()
    try:
        channel = CommandChannel(live.status, wait_s=0.1, log=lambda m: None)
        answer = channel.handle({"command": "disarm"}, OPERATOR)
        assert answer["ok"] is False and "did not act within 0.1 s" in answer["message"]
        dead = CommandChannel(live.status, loop_alive=lambda: False, log=lambda m: None)
        assert "loop process is not running" in dead.handle({"command": "reset"}, OPERATOR)["message"]
    finally:
        live.status.close()


def test_status_over_the_socket_is_the_status_document(tmp_path, short_dir):
    with LiveLoop(tmp_path / "fault.json") as live:
        channel = CommandChannel(live.status, status_document=lambda: {"state": "PASSIVE"}, log=lambda m: None)
        server = CommandServer(short_dir / "cmd.sock", channel, log=lambda m: None)
        server.start()
        try:
            with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
                sock.connect(str(short_dir / "cmd.sock"))
                sock.sendall(b'{"command": "status"}\n')
                answer = json.loads(sock.makefile().readline())
            assert answer == {"ok": True, "command": "status", "status": {"state": "PASSIVE"}}
        finally:
            server.stop()


def test_peer_credentials_are_the_connecting_process(short_dir):
    from gateway.ops.command_socket import peer_credentials

    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as listener:
        listener.bind(str(short_dir / "peer.sock"))
        listener.listen(1)
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as client:
            client.connect(str(short_dir / "peer.sock"))
            connection, _ = listener.accept()
            with connection:
                assert peer_credentials(connection) == PeerCredentials(os.getpid(), os.getuid(), os.getgid())
