"""The whole gateway (supervisor, driver hosts, trace writer, loop process) against the
emulated cell: real UDP, real device paths, real processes."""

import os
import signal
import socket
import subprocess
import sys
import threading
import time

import pytest

from control.robot_description import KR210_HOME_DEG
from rsi.elements import RsiDataType
from rsi.rob_layout import RobLayout
from rsi.robot_side import RobBuilder, parse_sen
from gateway.loop.states import GatewayState
from gateway.ipc.status_block import Command
from gateway.ops.supervisor import Gateway
from gateway.trace.schema import TraceFlags
from gateway.trace.read import read_trace, trace_info
from sim_devices.cell import CellSpec, EmulatedCell
from sim_devices.e201 import E201Device, E201Emulator, E201Faults
from sim_devices.program import PointProgram
from sim_devices.readhead import Readhead, ReadheadParams
from tests.support.net import free_udp_port

pytestmark = pytest.mark.slow  # whole-stack run: make test-quick leaves it out

HOME = KR210_HOME_DEG
POINTS = [(5.0, -80.0, 85.0, 0.0, 10.0, 0.0), (-3.0, -95.0, 100.0, 0.0, 20.0, 0.0)]


def test_full_session_armed_with_three_gratings_on_three_paths(tmp_path):
    """E201 over a pty, CiA 406 through the CAN hub, Modbus over TCP; lockstep RSI."""
    program = PointProgram(POINTS, HOME, settle_timeout_s=20.0)
    offsets = (0.02, -0.015, 0.01, 0.0, 0.0, 0.0)
    spec = CellSpec(
        gateway_port=free_udp_port(),
        cycle_ms=12,
        lockstep=True,
        program=program,
        paths={1: "e201-pty", 2: "cia406", 3: "modbus"},
        output_offset_deg=offsets,
    )
    with EmulatedCell(spec) as cell:
        (tmp_path / "cell.toml").write_text(cell.cell_toml(trace_dir=tmp_path / "traces", mode="feedback"))
        gateway = Gateway(str(tmp_path / "cell.toml"), arm=True, log=lambda m: None)
        gateway.start()
        try:
            stats = cell.controller.run_cycles(1500)
            # The loop publishes its counters after it has sent the reply: the controller may
            # hold the last reply a moment before the status block shows it.
            deadline = time.monotonic() + 2.0
            status = gateway.read_status()
            while status.counters["replies"] < 1500 and time.monotonic() < deadline:
                time.sleep(0.01)
                status = gateway.read_status()
        finally:
            gateway.stop()
    assert stats.cycles == 1500 and stats.late == 0 and stats.faulty == 0 and not stats.stopped
    assert all(not r.timed_out for r in program.results) and len(program.results) == 2
    # The gratings see the joints `offsets` away from the motor side; the loop corrects that.
    correction = cell.controller.total_correction_deg
    for joint in range(3):
        assert correction[joint] == pytest.approx(-offsets[joint], abs=0.0006)
    assert status.state in (GatewayState.ARMED, GatewayState.DEGRADED)  # DEGRADED: one late sample, not a fault
    assert status.counters["replies"] == 1500
    info = trace_info(tmp_path / "traces")
    assert info["records"] == 1500 and info["dropped"] == 0 and info["missing_records"] == 0
    trace = read_trace(tmp_path / "traces")
    settled = trace["flags"] & TraceFlags.SETTLED
    assert settled.any()
    assert abs(trace["j1.error_deg"][settled == 1]).max() <= 0.0005


class RawRobot:
    """A hand-driven RSI client for protocol abuse: every datagram is ours to shape."""

    def __init__(self, port: int, bind_ip: str = "127.0.0.1"):
        self.builder = RobBuilder(RobLayout())
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((bind_ip, 0))
        self.sock.settimeout(0.3)
        self.target = ("127.0.0.1", port)

    def datagram(self, ipoc: int, delay: int = 0) -> bytes:
        return self.builder.build(
            ipoc, rist_mm_deg=[1765, 0, 1784, 0, 90, 0], aipos_deg=HOME, aspos_deg=HOME, delay_count=delay
        )

    def exchange(self, data: bytes, timeout_s: float = 0.3):
        self.sock.settimeout(timeout_s)
        self.sock.sendto(data, self.target)
        try:
            return self.sock.recv(4096)
        except socket.timeout:
            return None

    def close(self):
        self.sock.close()


@pytest.fixture
def bare_gateway(tmp_path):
    """A gateway without gratings (mode none): only the RSI endpoint matters here."""
    port = free_udp_port()
    (tmp_path / "cell.toml").write_text(
        f'[rsi]\nrobot_ip = "127.0.0.1"\nlisten = "127.0.0.1"\nport = {port}\n\n'
        f'[control]\nmode = "none"\n\n[trace]\ndir = "{tmp_path / "traces"}"\n'
    )
    gateway = Gateway(str(tmp_path / "cell.toml"), log=lambda m: None)
    gateway.start()
    yield gateway, port
    gateway.stop()


def wait_status(gateway, predicate, timeout_s=3.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        status = gateway.read_status()
        if status is not None and predicate(status):
            return status
        time.sleep(0.02)
    return gateway.read_status()


def test_protocol_abuse_over_udp_never_gets_a_wrong_reply(bare_gateway):
    gateway, port = bare_gateway
    robot = RawRobot(port)
    spoofer = RawRobot(port, bind_ip="127.0.0.2")
    try:

        def check(reply, ipoc):
            sen = parse_sen(
                reply,
                "ImFree",
                expected_ipoc_text=str(ipoc),
                text_elements={"Stop": RsiDataType.BOOL, "Settled": RsiDataType.BOOL},
            )
            assert sen.correction == (0.0,) * 6  # PASSIVE: every answer is a hold

        for ipoc in range(1000, 1010):
            check(robot.exchange(robot.datagram(ipoc)), ipoc)
        # Unanswered ones wait 50 ms: at 4 ms cycles, 100 of silence (the Timeout) end a session.
        assert robot.exchange(robot.datagram(1009), 0.05) is None  # duplicate
        assert robot.exchange(robot.datagram(1005), 0.05) is None  # reordered, older
        # a burst of 50 lost (the robot counted each in its Delay): answered, counted
        check(robot.exchange(robot.datagram(1060, delay=50)), 1060)
        assert spoofer.exchange(spoofer.datagram(1061), 0.05) is None  # another sender
        for hostile in (
            b"<?xml version='1.0'?><!DOCTYPE r [<!ENTITY x 'y'>]><Rob><IPOC>1</IPOC></Rob>",
            b"<Rob Type='KUKA'><IPOC>1_0</IPOC></Rob>",
            b"\xff" * 5000,
            robot.datagram(1062).replace(b'A1="0.000000"', b'A1="nan"', 1),
            robot.datagram(1062).replace(b"<IPOC>", b"<IPOC>-", 1),
            robot.datagram(1062).replace(b'<Delay D="0"', b'<Delay D="2147483648"', 1),
        ):
            assert robot.exchange(hostile, 0.05) is None
        # controller restart, after more than the Timeout (100 x 4 ms) of silence: a new session
        time.sleep(0.5)
        check(robot.exchange(robot.datagram(5)), 5)
        status = wait_status(gateway, lambda s: s.counters["sessions"] == 2)
        c = status.counters
        assert (c["duplicates"], c["reordered"], c["wrong_source"], c["rejected"]) == (1, 1, 1, 6)
        assert c["gaps"] == 1 and c["lost_cycles"] == 50 and c["sessions"] == 2
        assert c["replies"] == 12
    finally:
        robot.close()
        spoofer.close()


def test_silence_is_lost_and_packets_bring_it_back(bare_gateway):
    gateway, port = bare_gateway
    robot = RawRobot(port)
    try:
        assert robot.exchange(robot.datagram(1)) is not None
        assert wait_status(gateway, lambda s: s.state == GatewayState.LOST).state == GatewayState.LOST
        assert robot.exchange(robot.datagram(2)) is not None
        assert wait_status(gateway, lambda s: s.state == GatewayState.PASSIVE).state == GatewayState.PASSIVE
        gateway.command(Command.ARM)
        assert robot.exchange(robot.datagram(3)) is not None
        assert wait_status(gateway, lambda s: s.armed).armed
    finally:
        robot.close()


def _run_gateway_process(tmp_path, cell):
    (tmp_path / "cell.toml").write_text(cell.cell_toml(trace_dir=tmp_path / "traces", mode="feedback"))
    process = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "cli",
            "run",
            "--config",
            str(tmp_path / "cell.toml"),
            "--arm",
            "--status-interval-s",
            "0",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    seen = []
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:  # the loop's own messages share the pipe
        line = process.stdout.readline()
        seen.append(line)
        if "hilgw: running" in line or not line:
            break
    if "hilgw: running" not in seen[-1]:
        process.kill()
        pytest.fail("gateway did not start:\n" + "".join(seen))
    return process


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGKILL])
def test_term_stops_cleanly_and_kill_leaves_a_readable_trace(tmp_path, signum):
    spec = CellSpec(gateway_port=free_udp_port(), cycle_ms=4, lockstep=False, program=None, paths={1: "e201-tcp"})
    with EmulatedCell(spec) as cell:
        process = _run_gateway_process(tmp_path, cell)
        try:
            runner = threading.Thread(target=cell.controller.run_cycles, args=(400,), daemon=True)
            runner.start()
            time.sleep(1.0)
            process.send_signal(signum)
            out, _ = process.communicate(timeout=20)
            runner.join(10)
        finally:
            if process.poll() is None:  # never leave a gateway running behind a failed test
                process.kill()
                process.wait(5)
    if signum == signal.SIGTERM:
        assert process.returncode == 0, out
        assert "stopped" in out
    trace = read_trace(tmp_path / "traces")
    assert len(trace["seq"]) > 50  # at 4 ms, 1 s of cycles minus at most a flush interval
    assert (trace["seq"] == range(1, len(trace["seq"]) + 1)).all()


def test_a_latched_fault_is_reset_and_armed_again_as_an_operator_does(tmp_path):
    """A silent grating keeps the armed gateway DEGRADED until FAULT latches; RESET alone
    would leave it disarmed (going live again is a decision), reset_and_arm arms it again."""
    readhead = Readhead(ReadheadParams(position_bits=26))
    with E201Emulator(E201Device(readhead, E201Faults(silent=True)), tcp=("127.0.0.1", 0)) as emulator:
        port = free_udp_port()
        (tmp_path / "cell.toml").write_text(
            f'[rsi]\nrobot_ip = "127.0.0.1"\nlisten = "127.0.0.1"\nport = {port}\n\n'
            f'[control]\nmode = "feedback"\n\n[limits]\ndegraded_fault_cycles = 20\n\n'
            f'[trace]\ndir = "{tmp_path / "traces"}"\n\n'
            f'[[encoders]]\ntype = "e201"\njoint = 1\nurl = "{emulator.address}"\nposition_bits = 26\n'
            f"radius_mm = 450.0\n"
        )
        gateway = Gateway(str(tmp_path / "cell.toml"), arm=True, log=lambda m: None)
        gateway.start()
        robot = RawRobot(port)
        stop = threading.Event()

        def cycle():  # the robot keeps sending while the gateway degrades and the operator acts
            ipoc = 0
            while not stop.is_set():
                ipoc += 1
                robot.exchange(robot.datagram(ipoc))
                time.sleep(0.004)

        sender = threading.Thread(target=cycle)
        sender.start()
        try:
            assert wait_status(gateway, lambda s: s.state == GatewayState.FAULT, 10.0).state == GatewayState.FAULT
            assert gateway.reset_and_arm(timeout_s=5.0)
            assert gateway.read_status().armed  # still silent: it degrades again, but armed
        finally:
            stop.set()
            sender.join()
            robot.close()
            gateway.stop()
