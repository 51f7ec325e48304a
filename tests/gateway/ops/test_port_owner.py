"""Who holds a UDP port, as `hilgw check` and the loop's start-up line name it."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from gateway.ops.port_owner import PortHolder, port_in_use_message, udp_port_holders
from gateway.ops.preflight import Level, SystemPaths, check_rsi_port
from tests.support.paths import REPO_ROOT


@pytest.fixture
def held_port():
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    yield sock.getsockname()[1]
    sock.close()


def _our_command() -> str:
    return " ".join(Path("/proc/self/cmdline").read_bytes().decode().replace("\0", " ").split())


def test_finds_our_own_socket_pid_and_command(held_port):
    holders = udp_port_holders(held_port)
    assert len(holders) == 1
    holder = holders[0]
    assert (holder.address, holder.port, holder.uid) == ("127.0.0.1", held_port, os.getuid())
    assert holder.inode > 0
    assert [pid for pid, _ in holder.processes] == [os.getpid()]
    assert _our_command().startswith(holder.processes[0][1].removesuffix("..."))
    assert udp_port_holders(held_port, "127.0.0.1") == holders
    assert udp_port_holders(held_port, "0.0.0.0") == holders  # a wildcard bind would conflict too
    assert udp_port_holders(held_port, "10.11.12.13") == []  # another address: no conflict
    message = port_in_use_message("127.0.0.1", held_port)
    assert message.startswith(f"RSI port 127.0.0.1:{held_port} is held by pid {os.getpid()} (")
    assert message.endswith(f", uid {os.getuid()}, inode {holder.inode}; stop it or change rsi.port")


def test_ipv6_and_wildcard_sockets():
    v6 = socket.socket(socket.AF_INET6, socket.SOCK_DGRAM)
    try:
        v6.bind(("::1", 0))
    except OSError as exc:
        v6.close()
        pytest.skip(f"no IPv6 loopback here: {exc}")
    try:
        port = v6.getsockname()[1]
        holders = udp_port_holders(port)
        assert [(h.address, h.processes[0][0]) for h in holders] == [("::1", os.getpid())]
        assert udp_port_holders(port, "::1") == holders and udp_port_holders(port, "127.0.0.1") == []
    finally:
        v6.close()


def test_a_socket_of_another_user_is_named_by_uid_and_inode(tmp_path):
    # A fake /proc: the socket is listed, but no descriptor of it is visible to us.
    (tmp_path / "net").mkdir()
    (tmp_path / "net" / "udp").write_text(
        "   sl  local_address rem_address   st tx_queue rx_queue tr tm->when retrnsmt   uid  timeout inode\n"
        "  12: 0100007F:E710 00000000:0000 07 00000000:00000000 00:00000000 00000000  1000        0 5678 2\n"
    )
    holders = udp_port_holders(0xE710, "127.0.0.1", proc=tmp_path)
    assert holders == [PortHolder("127.0.0.1", 59152, 1000, 5678, ())]
    assert holders[0].describe() == "uid 1000, inode 5678 (no process visible to this user)"


def test_hilgw_check_names_the_holder(tmp_path, held_port):
    from gateway.config import load_config

    cell = tmp_path / "cell.toml"
    cell.write_text(f'[rsi]\nrobot_ip = "127.0.0.1"\nlisten = "127.0.0.1"\nport = {held_port}\n')
    result = check_rsi_port(load_config(cell), SystemPaths())
    assert result.level is Level.FAIL and f"pid {os.getpid()}" in result.detail and "rsi.port" in result.fix
    free = load_config(cell)
    result = check_rsi_port(free, SystemPaths(proc=tmp_path))  # nothing listed
    assert result.level is Level.PASS and result.detail.endswith("free")


@pytest.mark.slow
def test_hilgw_run_names_the_holder_and_exits_2(tmp_path, held_port):
    (tmp_path / "cell.toml").write_text(
        f'[rsi]\nrobot_ip = "127.0.0.1"\nlisten = "127.0.0.1"\nport = {held_port}\n\n'
        f'[control]\nmode = "none"\n\n[trace]\nenabled = false\n'
    )
    env = dict(os.environ, STATE_DIRECTORY=str(tmp_path), PYTHONUNBUFFERED="1")
    result = subprocess.run(
        [sys.executable, "-m", "cli", "run", "--config", str(tmp_path / "cell.toml")],
        cwd=REPO_ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 2, result.stdout + result.stderr
    assert f"RSI port 127.0.0.1:{held_port} is held by pid {os.getpid()} (" in result.stderr, result.stderr
    assert "stop it or change rsi.port" in result.stderr
