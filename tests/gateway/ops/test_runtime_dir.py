"""Instance files: where they go, written and read back, found per cell file and port, stale when
their supervisor is gone; and their whole lifecycle under a real `Gateway`."""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

from gateway.ops.runtime_dir import (
    Instance,
    NoRunningGateway,
    find_instance,
    instance_path,
    read_instance,
    runtime_dir,
    socket_path,
    write_instance,
)


def dead_pid() -> int:
    process = subprocess.Popen([sys.executable, "-c", "pass"])
    process.wait()
    return process.pid


def an_instance(config: Path, port: int = 49152, pid: int | None = None) -> Instance:
    return Instance(
        pid=os.getpid() if pid is None else pid,
        config_path=str(config.resolve()),
        port=port,
        status_block="psm_status",
        sample_board="psm_samples",
        counter_board="psm_counters",
        command_socket="",
        started_utc="2026-12-21T17:00:00Z",
        version="0.1.0",
    )


def test_runtime_dir_is_systemds_then_the_users_then_tmp():
    assert runtime_dir({"RUNTIME_DIRECTORY": "/run/hil-gateway:/run/other", "XDG_RUNTIME_DIR": "/x"}) == Path(
        "/run/hil-gateway"
    )
    assert runtime_dir({"XDG_RUNTIME_DIR": "/run/user/1000"}) == Path("/run/user/1000/hil-gateway")
    assert runtime_dir({}) == Path(f"/tmp/hil-gateway-{os.getuid()}")


def test_instance_file_round_trip_is_readable_by_all_and_keyed_by_cell_and_port(tmp_path):
    config = tmp_path / "cell.toml"
    config.write_text("")
    path = instance_path(tmp_path, config, 49152)
    write_instance(path, an_instance(config))
    assert read_instance(path) == an_instance(config)
    assert os.stat(path).st_mode & 0o777 == 0o644
    assert instance_path(tmp_path, tmp_path / "." / "cell.toml", 49152) == path  # the resolved path
    assert instance_path(tmp_path, config, 49153) != path
    assert len(os.fsencode(socket_path(Path("/run/hil-gateway"), config, 49152))) < 60


def test_find_instance_names_what_is_missing_and_recognises_a_stale_file(tmp_path):
    config = tmp_path / "cell.toml"
    config.write_text("")
    with pytest.raises(NoRunningGateway) as missing:
        find_instance(tmp_path, str(config))
    assert str(missing.value) == (
        f"no running gateway for {config}: no instance file in {tmp_path}; is `hilgw run` running? "
        "under systemd see `systemctl status hil-gateway`"
    )
    pid = dead_pid()
    write_instance(instance_path(tmp_path, config, 49152), an_instance(config, pid=pid))
    with pytest.raises(NoRunningGateway) as stale:
        find_instance(tmp_path, str(config))
    assert f"is stale (supervisor pid {pid} is gone" in str(stale.value)
    write_instance(instance_path(tmp_path, config, 49152), an_instance(config))
    assert find_instance(tmp_path, str(config)).instance.pid == os.getpid()
    assert find_instance(tmp_path).instance.port == 49152  # the only one: no --config needed


def test_several_gateways_of_one_cell_file_need_the_port(tmp_path):
    config = tmp_path / "cell.toml"
    config.write_text("")
    for port in (49152, 49153):
        write_instance(instance_path(tmp_path, config, port), an_instance(config, port))
    with pytest.raises(NoRunningGateway, match="several gateways run in .*: choose one with --port"):
        find_instance(tmp_path, str(config))
    assert find_instance(tmp_path, str(config), 49153).instance.port == 49153


def test_a_damaged_instance_file_is_named(tmp_path):
    (tmp_path / "instance-1-x.json").write_text("{not json")
    with pytest.raises(ValueError, match="instance file .*instance-1-x.json unreadable"):
        read_instance(tmp_path / "instance-1-x.json")
    with pytest.raises(NoRunningGateway, match="no instance file"):
        find_instance(tmp_path)  # skipped when listing


@pytest.fixture
def gateway_cell(monkeypatch):
    """(runtime directory, cell file, RSI port) of a gateway without gratings, on loopback. The
    directory is short: AF_UNIX socket paths hold 107 bytes, pytest's tmp_path may be longer."""
    from tests.support.net import free_udp_port

    with tempfile.TemporaryDirectory(prefix="hgr", dir="/tmp") as name:
        monkeypatch.setenv("RUNTIME_DIRECTORY", name)
        monkeypatch.setenv("STATE_DIRECTORY", name)
        port = free_udp_port()
        config = Path(name) / "cell.toml"
        config.write_text(
            f'[rsi]\nrobot_ip = "127.0.0.1"\nlisten = "127.0.0.1"\nport = {port}\n\n'
            '[control]\nmode = "none"\n\n[trace]\nenabled = false\n'
        )
        yield Path(name), config, port


@pytest.mark.slow
def test_a_running_gateway_publishes_its_instance_and_socket_and_removes_them_at_stop(gateway_cell):
    from gateway.ipc.status_block import StatusBlock
    from gateway.ops.supervisor import Gateway
    from tests.support.waiting import wait_for

    directory, config, port = gateway_cell
    messages: list[str] = []
    gateway = Gateway(str(config), log=messages.append)
    gateway.start()
    try:
        record = find_instance(directory, str(config))
        instance = record.instance
        assert instance.pid == os.getpid() and instance.port == port
        assert instance.config_path == str(config.resolve())
        assert instance.command_socket == str(socket_path(directory, config, port))
        assert Path(instance.command_socket).is_socket()
        reader = StatusBlock.attach(instance.status_block)
        try:
            assert wait_for(reader.read, what="the loop's status").heartbeat > 0
        finally:
            reader.close()
    finally:
        gateway.stop()
    assert not record.path.exists() and not Path(instance.command_socket).exists()


def test_an_instance_file_with_a_wrong_field_type_is_named(tmp_path):
    config = tmp_path / "cell.toml"
    path = instance_path(tmp_path, config, 1)
    write_instance(path, an_instance(config))
    path.write_text(path.read_text().replace(f'"pid": {os.getpid()}', '"pid": "1"'))
    with pytest.raises(ValueError, match="pid must be int, got '1'"):
        read_instance(path)


def test_clients_also_look_in_the_services_runtime_directory():
    from gateway.ops.runtime_dir import client_dirs

    assert client_dirs({"XDG_RUNTIME_DIR": "/run/user/1000"}) == [
        Path("/run/user/1000/hil-gateway"),
        Path("/run/hil-gateway"),
    ]
    assert client_dirs({"RUNTIME_DIRECTORY": "/run/hil-gateway"}) == [Path("/run/hil-gateway")]


@pytest.mark.slow
def test_hilgw_arm_and_status_against_a_running_gateway_and_an_emulated_robot(gateway_cell, capsys):
    import json
    import socket
    import threading

    from control.robot_description import KR210_HOME_DEG
    from gateway.loop.states import GatewayState
    from gateway.ops import command_socket, status_cli
    from gateway.ops.supervisor import Gateway
    from rsi.rob_layout import RobLayout
    from rsi.robot_side import RobBuilder
    from tests.support.waiting import wait_for

    rob = RobBuilder(RobLayout(elements=("RIst", "AIPos", "ASPos", "Delay")))
    directory, config, port = gateway_cell
    name = str(directory)
    gateway = Gateway(str(config), log=lambda message: None)
    gateway.start()
    stop = threading.Event()

    def robot() -> None:  # an RSI client at 4 ms: the loop answers, so it is not LOST
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            sock.settimeout(0.05)
            ipoc = 5000
            home = list(KR210_HOME_DEG)
            while not stop.is_set():
                ipoc += 4
                datagram = rob.build(ipoc, rist_mm_deg=[0] * 6, aipos_deg=home, aspos_deg=home)
                sock.sendto(datagram, ("127.0.0.1", port))
                try:
                    sock.recv(4096)
                except OSError:
                    pass
                stop.wait(0.004)

    thread = threading.Thread(target=robot, daemon=True)
    thread.start()
    try:
        common = ["--config", str(config), "--runtime-dir", name]

        def status_is(check) -> bool:  # read() gives None when no consistent copy came in time (a loaded machine)
            status = gateway.read_status()
            return status is not None and check(status)

        wait_for(lambda: status_is(lambda s: s.counters["replies"] > 5), what="replies")
        assert command_socket.main(["arm", *common]) == command_socket.EXIT_DONE
        assert "hilgw arm: done: armed, state ARMED" in capsys.readouterr().out
        assert status_cli.main([*common, "--json"]) == 0
        document = json.loads(capsys.readouterr().out)
        assert document["state"] == "ARMED" and document["armed"] is True and document["last_ipoc"] > 5000
        stop.set()
        thread.join(2)
        wait_for(lambda: status_is(lambda s: s.state == GatewayState.LOST), what="LOST once the robot is silent")
        assert command_socket.main(["disarm", *common]) == command_socket.EXIT_DONE
        assert command_socket.main(["arm", *common]) == command_socket.EXIT_REFUSED
        assert "the robot is silent (LOST)" in capsys.readouterr().out
    finally:
        stop.set()
        gateway.stop()
    assert status_cli.main(["--config", str(config), "--runtime-dir", name]) == status_cli.EXIT_NOT_RUNNING
