"""Session boundaries end to end: the emulated KRC (its real rules) against the real loop over UDP.

Every figure asserted is what the robot itself applied: the largest change per cycle of the
correction an axis physically carries, which must never exceed `limits.step_deg`, whatever the
controller does with its IPOC across RSI_OFF/RSI_ON (sim/session_scenarios.py; the
same scenarios give the table in docs/rsi-sessions.md through `python -m bench.bench_sessions`).
"""

from __future__ import annotations

from dataclasses import replace

import pytest

from sim.plant_cell import STEP_DEG
from sim.session_scenarios import UDP_SCENARIOS, run_udp_scenario

pytestmark = pytest.mark.slow  # whole-stack run: make test-quick leaves it out


@pytest.mark.parametrize("name", list(UDP_SCENARIOS))
def test_no_scenario_makes_the_robot_step_more_than_the_limit(name):
    result = run_udp_scenario(name)
    assert result["worst_step_deg"] <= STEP_DEG + 1e-9, result
    assert result["loop_alive"] and result["stopped"] is None, result
    # The gateway saw each RSI session the robot had, and its loop settled again.
    assert result["gateway_sessions"] == result["robot_sessions"], result
    assert result["settled_after"], result
    # A replayed or forged datagram is never answered; no reply is refused by the robot.
    assert result["replies_to_injected"] == 0 and result["faulty"] == 0, result
    # Every axis carries about minus its joint error (A1 0.2, A2 -0.1, A3 0.15 deg) before the boundary.
    assert result["correction_before_deg"][:3] == pytest.approx([-0.2, 0.1, -0.15], abs=0.002), result


def test_hilgw_run_armed_with_three_e201_gratings_at_4_ms_survives_rsi_off_on(tmp_path, ipoc="clock"):
    """The integrator's test of issue #15, on the whole stack: the supervisor, driver hosts and
    the loop process of `hilgw run --arm` (feedback), three E201 adapters on ptys, the emulated
    KRC at 4 ms on the wall clock, its IPOC a running millisecond clock as real KRCs log it.
    RSI_OFF, 300 ms, RSI_ON once the correction has grown. (Before issue #15: a 0.1 deg step.)"""
    import time

    from gateway.config import load_config
    from gateway.ops.supervisor import Gateway
    from sim_devices.cell import CellSpec, EmulatedCell
    from sim_devices.robot_rsi import IpocAcrossSessions
    from tests.support.net import free_udp_port

    port = free_udp_port()
    spec = CellSpec(
        gateway_port=port,
        cycle_ms=4,
        paths={1: "e201-pty", 2: "e201-pty", 3: "e201-pty"},
        output_offset_deg=(0.1, -0.08, 0.06, 0.0, 0.0, 0.0),
    )
    with EmulatedCell(spec) as cell:
        (tmp_path / "cell.toml").write_text(cell.cell_toml(trace_dir=tmp_path / "traces", mode="feedback"))
        gateway = Gateway(str(tmp_path / "cell.toml"), arm=True, log=lambda m: None)
        gateway.start()
        try:
            controller = cell.controller
            controller.settings = replace(
                controller.settings, ipoc_across_sessions=IpocAcrossSessions(ipoc), ipoc_step=4
            )
            controller.run_cycles(750)  # 3 s: the correction grows to about -offset
            before = controller.applied_correction_deg.copy()
            controller.rsi_off_on(0.3)
            controller.run_cycles(500)
            time.sleep(0.1)
            status = gateway.read_status()
        finally:
            gateway.stop()
    stats = controller.stats
    assert abs(before[0]) > 0.05, before  # there was something to jump back by
    step_limit_deg = load_config(tmp_path / "cell.toml").limits.step_deg
    assert max(stats.max_correction_step_deg) <= step_limit_deg + 1e-9, stats.max_correction_step_deg
    assert status.counters["sessions"] == 2 and not stats.stopped, (status.counters, stats.summary())
