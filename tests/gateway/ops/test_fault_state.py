"""The persisted FAULT: atomic, fail safe, and where it lives."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from control import atomic_file
from gateway.ops.fault_state import FaultStateFile, fault_state_path, runtime_directory


def test_save_load_clear(tmp_path):
    store = FaultStateFile(tmp_path / "sub" / "fault-state.json")
    assert store.load() is None  # no file: no fault
    store.save("correction limit reached (clamp flags 0x2)")
    assert store.load() == "correction limit reached (clamp flags 0x2)"
    document = json.loads(store.path.read_text())
    assert document["format"] == "hilgw-fault-state" and document["since_utc"].endswith("Z")
    assert FaultStateFile(store.path).load() == "correction limit reached (clamp flags 0x2)"  # a new process
    store.clear()
    assert store.load() is None and not store.path.exists()
    store.clear()  # twice is fine


@pytest.mark.parametrize(
    "content",
    [
        b"{not json",
        b"",
        b'{"format": "other"}',
        b"\xff\xfe",
        b'{"format": "hilgw-fault-state", "format_version": 1, "reason": ""}',
        b"[]",
    ],
)
def test_a_damaged_file_counts_as_a_fault(tmp_path, content):
    path = tmp_path / "fault-state.json"
    path.write_bytes(content)
    reason = FaultStateFile(path).load()
    assert reason is not None and reason.startswith("fault state file unreadable") and str(path) in reason


def test_an_unreadable_file_counts_as_a_fault(tmp_path):
    path = tmp_path / "fault-state.json"
    path.mkdir()  # exists, but reading it fails (IsADirectoryError), whoever we run as
    assert FaultStateFile(path).load().startswith("fault state file unreadable")


def test_a_crash_between_write_and_rename_keeps_the_old_fault(tmp_path, monkeypatch):
    store = FaultStateFile(tmp_path / "fault-state.json")
    store.save("first fault")

    def crash(*args):
        raise OSError("power cut")

    monkeypatch.setattr(atomic_file.os, "replace", crash)
    with pytest.raises(OSError, match="power cut"):
        store.save("second fault")
    assert store.load() == "first fault"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fault-state.json"]  # no temp file left


def test_where_the_file_lives(tmp_path):
    assert runtime_directory(
        {"STATE_DIRECTORY": "/var/lib/hil-gateway:/var/lib/other", "RUNTIME_DIRECTORY": "/run/hil-gateway"}
    ) == (Path("/var/lib/hil-gateway"), True)
    assert runtime_directory({"RUNTIME_DIRECTORY": "/run/hil-gateway"}) == (Path("/run/hil-gateway"), True)
    assert runtime_directory({"XDG_RUNTIME_DIR": "/run/user/1000"}) == (Path("/run/user/1000/hil-gateway"), False)
    assert runtime_directory({}) == (Path(f"/tmp/hil-gateway-{os.getuid()}"), False)
    assert fault_state_path("cell.toml", 59152, {"STATE_DIRECTORY": "/var/lib/hil-gateway"}) == Path(
        "/var/lib/hil-gateway/fault-state.json"
    )
    # In a shared directory every cell file and port has its own file.
    shared = {"XDG_RUNTIME_DIR": str(tmp_path)}
    a = fault_state_path(tmp_path / "a" / "cell.toml", 59152, shared)
    b = fault_state_path(tmp_path / "b" / "cell.toml", 59152, shared)
    c = fault_state_path(tmp_path / "a" / "cell.toml", 59153, shared)
    assert len({a, b, c}) == 3 and a.parent == tmp_path / "hil-gateway" and a.name.startswith("fault-state-59152-")
    assert a == fault_state_path(tmp_path / "a" / ".." / "a" / "cell.toml", 59152, shared)


@pytest.mark.slow
def test_the_loop_process_starts_in_the_persisted_fault_even_with_arm(tmp_path, monkeypatch):
    """The wiring: loop_main finds the file where fault_state_path says, and --arm does not clear it."""
    from gateway.loop.states import GatewayState
    from gateway.ops.supervisor import Gateway
    from tests.support.net import free_udp_port
    from tests.support.waiting import wait_for

    monkeypatch.setenv("STATE_DIRECTORY", str(tmp_path / "state"))
    port = free_udp_port()
    cell = tmp_path / "cell.toml"
    cell.write_text(
        f'[rsi]\nrobot_ip = "127.0.0.1"\nlisten = "127.0.0.1"\nport = {port}\n\n'
        f'[control]\nmode = "none"\n\n[trace]\nenabled = false\n'
    )
    FaultStateFile(fault_state_path(cell, port)).save("correction limit reached (clamp flags 0x2)")
    gateway = Gateway(str(cell), arm=True, log=lambda m: None)
    gateway.start()
    try:
        status = wait_for(gateway.read_status, what="first status")
        assert status.state == GatewayState.FAULT
    finally:
        gateway.stop()
    assert (tmp_path / "state" / "fault-state.json").exists()  # still latched: only RESET clears it
