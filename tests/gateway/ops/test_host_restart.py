"""A SIGKILLed driver host is restarted by the supervisor and its joints get usable samples
again: E201 over TCP and a CAN bus (CiA 406 + BiSS over CAN through the hub) with the
gateway's own restart path (`Gateway.watch`)."""

from __future__ import annotations

import multiprocessing.spawn
import os
import signal
import sys
import time

import pytest

from gateway.ops.driver_host import start_host
from gateway.ops.procutil import without_main_import
from gateway.ipc.sample_board import CounterBoard, SampleBoard
from gateway.ops.supervisor import Gateway
from sim_devices.biss_can import BissCanEmulator
from sim_devices.canhub import CanHub
from sim_devices.cia406 import Cia406Emulator
from sim_devices.e201 import E201Device, E201Emulator
from sim_devices.readhead import Readhead, ReadheadParams

RESTART_BOUND_S = 20.0  # generous: the campaign measures the real figure


def test_spawned_children_started_without_main_import_skip_the_parents_main_module() -> None:
    before = multiprocessing.spawn.get_preparation_data("probe")
    with without_main_import():
        lean = multiprocessing.spawn.get_preparation_data("probe")
    main = sys.modules["__main__"]
    assert "init_main_from_name" not in lean and "init_main_from_path" not in lean
    assert sys.modules["__main__"] is main  # put back
    assert multiprocessing.spawn.get_preparation_data("probe") == before


def _readhead(angle_deg: float, bits: int) -> Readhead:
    readhead = Readhead(ReadheadParams(position_bits=bits))
    readhead.set_angle_deg(angle_deg)
    return readhead


def _usable_since(board: SampleBoard, joint: int, since_ns: int) -> bool:
    sample = board.read(joint)
    return (
        sample is not None
        and sample.ok
        and sample.time_ns > since_ns
        and time.monotonic_ns() - sample.time_ns < 200_000_000
    )


@pytest.mark.slow
def test_killed_hosts_are_restarted_and_their_joints_deliver_usable_samples_again() -> None:
    e201_head, cia_head, biss_head = _readhead(-10.0, 26), _readhead(4.0, 32), _readhead(7.0, 26)
    messages: list[str] = []
    gateway = Gateway("(no cell file: hosts only)", log=messages.append)
    gateway.board, gateway.counters = SampleBoard.create(), CounterBoard.create()
    with CanHub() as hub, E201Emulator(E201Device(e201_head), tcp=("127.0.0.1", 0)) as e201:
        cia = Cia406Emulator(cia_head, node_id=13, interface="slcan", channel=hub.address).start()
        biss = BissCanEmulator(biss_head, can_id=0x1A4, interface="slcan", channel=hub.address).start()
        scale = {"radius_mm": 400.0, "resolution_nm": 50.0, "stale_after_ms": 100.0}
        e201_host = [{"type": "e201", "joint": 1, "url": e201.address, "position_bits": 26, **scale}]
        can_host = [
            {
                "type": "cia406",
                "joint": 2,
                "interface": "slcan",
                "channel": hub.address,
                "node_id": 13,
                "sync_period_ms": 4.0,
                **scale,
            },
            {
                "type": "biss-can",
                "joint": 4,
                "interface": "slcan",
                "channel": hub.address,
                "can_id": 0x1A4,
                "position_bits": 26,
                "frame_period_ms": 1.0,
                **scale,
            },
        ]
        try:
            gateway.hosts = [
                start_host("e201-j1", gateway.board, gateway.counters, e201_host),
                start_host("slcan", gateway.board, gateway.counters, can_host),
            ]
            deadline = time.monotonic() + RESTART_BOUND_S
            while not all(_usable_since(gateway.board, j, 0) for j in (1, 2, 4)):
                assert time.monotonic() < deadline, "no usable samples before the kill"
                time.sleep(0.01)
            killed = [host.process.pid for host in gateway.hosts]
            killed_ns = time.monotonic_ns()
            for pid in killed:
                os.kill(pid, signal.SIGKILL)
            deadline = time.monotonic() + RESTART_BOUND_S
            while not all(_usable_since(gateway.board, j, killed_ns) for j in (1, 2, 4)):
                assert time.monotonic() < deadline, f"not back within {RESTART_BOUND_S} s: {messages}"
                assert gateway.watch() is None
                time.sleep(0.05)
            assert gateway.host_restarts == 2
            assert not {host.process.pid for host in gateway.hosts} & set(killed)
            assert gateway.board.read(2).raw_counts == cia_head.counts_at(4.0)
            assert gateway.board.read(1).raw_counts == e201_head.counts_at(-10.0)
            assert sum("restarted in" in m for m in messages) == 2
        finally:
            for host in gateway.hosts:
                host.stop_event.set()  # both at once, then wait for each
            for host in gateway.hosts:
                host.stop()
            cia.close()
            biss.close()
            gateway.board.close()
            gateway.counters.close()
