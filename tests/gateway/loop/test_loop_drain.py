"""The loop answers only the newest datagram of a backlog; a datagram from another sender must
never displace the robot's (found by the fault campaign: a 1 kHz spoofer made the robot's own
datagrams go unanswered until RSI timed out)."""

import socket
import threading

from control.robot_description import KR210_HOME_DEG, kr210_joint_limits_deg
from drivers.sample import EncoderSample, SampleFlags
from gateway.loop.cycle import CycleLoop, LoopSettings
from rsi.elements import CorrectionMode
from rsi.rob_layout import RobLayout
from rsi.robot_side import RobBuilder, parse_sen
from rsi.sen_reply import SenLayout
from gateway.loop.safety import SafetyLimits, SafetyStage

HOME = list(KR210_HOME_DEG)
ROB = RobBuilder(RobLayout(elements=("RIst", "AIPos", "ASPos", "Delay")))


class Board:
    def read(self, joint):
        return EncoderSample(0, 0.0, SampleFlags.NONE, 0, 1, joint)

    read_good = read


def _loop():
    settings = LoopSettings(
        robot_ip="127.0.0.1",
        listen="127.0.0.1",
        port=0,
        mode=CorrectionMode.ABSOLUTE,
        cycle_ms=4,
        sen_layout=SenLayout(sentype="ImFree"),
        grating_joints=(),
    )
    return CycleLoop(
        settings,
        Board(),
        {},
        None,
        SafetyStage(SafetyLimits(0.005, 0.5, *kr210_joint_limits_deg())),
        log=lambda m: None,
    )


def _datagram(ipoc):
    return ROB.build(ipoc, rist_mm_deg=[0] * 6, aipos_deg=HOME, aspos_deg=HOME, delay_count=0)


def _serve_until_replies(loop, sock, replies):
    stop = threading.Event()
    thread = threading.Thread(target=loop.serve, args=(sock, stop.is_set), daemon=True)
    thread.start()
    return stop, thread


def test_foreign_datagrams_behind_the_robots_do_not_displace_it():
    loop = _loop()
    server = loop.bind()
    port = server.getsockname()[1]
    robot = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    robot.bind(("127.0.0.1", 0))
    robot.settimeout(2.0)
    spoofers = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(2)]
    spoofers[0].bind(("127.0.0.2", 0))  # another address
    spoofers[1].bind(("127.0.0.1", 0))  # the robot's address, another port
    try:
        # Establish the session, then queue the robot's next datagram followed by a flood.
        stop, thread = _serve_until_replies(loop, server, 1)
        robot.sendto(_datagram(100), ("127.0.0.1", port))
        assert parse_sen(robot.recv(4096), "ImFree").ipoc == 100
        stop.set()
        thread.join(2.0)
        robot.sendto(_datagram(101), ("127.0.0.1", port))
        for k in range(20):
            spoofers[k % 2].sendto(_datagram(5000 + k), ("127.0.0.1", port))
        stop, thread = _serve_until_replies(loop, server, 1)
        reply = robot.recv(4096)
        assert parse_sen(reply, "ImFree").ipoc == 101
        stop.set()
        thread.join(2.0)
        assert loop.counters["wrong_source"] == 20
        assert loop.counters["replies"] == 2
    finally:
        for s in (server, robot, *spoofers):
            s.close()


def test_a_newer_robot_datagram_still_replaces_an_older_one():
    loop = _loop()
    server = loop.bind()
    port = server.getsockname()[1]
    robot = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    robot.bind(("127.0.0.1", 0))
    robot.settimeout(2.0)
    try:
        for ipoc in (200, 201, 202):
            robot.sendto(_datagram(ipoc), ("127.0.0.1", port))
        stop, thread = _serve_until_replies(loop, server, 1)
        assert parse_sen(robot.recv(4096), "ImFree").ipoc == 202  # only the newest is answered
        stop.set()
        thread.join(2.0)
        assert loop.counters["drained"] == 2 and loop.counters["replies"] == 1
    finally:
        server.close()
        robot.close()
