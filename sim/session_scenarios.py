"""Session-boundary scenarios: named ones over real UDP, random ones in virtual time.

Shared by the tests (tests/system/test_session_boundaries.py, tests/sim/test_session_properties.py) and
the figures in docs/rsi-sessions.md (`python -m bench.bench_sessions`). Every figure is what
the robot itself applied: the largest change per cycle of the correction an axis carries.
"""

from __future__ import annotations

import random
import time
from dataclasses import replace
from typing import Callable, Sequence

from rsi.ethernet_config import load_ethernet_config, parse_ethernet_config
from sim.plant_cell import DEPLOY_CONFIG, PlantCell, start_plant_cell
from sim_devices.robot_rsi import IpocAcrossSessions, RobotRsiSettings
from sim_devices.virtual_krc import VirtualKrc

Event = tuple  # ("run", n) | ("late", n) | ("lost", n) | ("pause", n, policy) | ("reboot", n) | ...
IPOC_POLICIES = ("clock", "restart", "jump")
CORRACT_CONFIG = DEPLOY_CONFIG.with_name("RSI_EthernetConfig_corract.xml")
SETTLE_CYCLES = 150


def play(krc: VirtualKrc, events: Sequence[Event]) -> None:
    """Run a scenario on the virtual KRC."""
    for event in events:
        kind = event[0]
        if kind == "run":
            for _ in range(event[1]):
                krc.cycle()
        elif kind == "late":  # our replies reach the robot after its deadline
            for _ in range(event[1]):
                krc.cycle(reply_in_time=False)
        elif kind == "lost":  # datagrams lost on the way to the gateway
            krc.silence(event[1])
        elif kind == "pause":  # RSI_OFF, a pause of n cycles, RSI_ON
            krc.rsi_off_on(event[1], event[2])
        elif kind == "reboot":  # the controller restarts: a long silence, IPOC restarts low
            krc.rsi_off_on(event[1], "restart")
        elif kind == "replay":  # a datagram from n cycles ago arrives again
            krc.replay(event[1])
        elif kind == "absurd":  # a number no controller sends
            krc.absurd(event[1])
        else:
            raise ValueError(f"unknown scenario event {event!r}")


def random_events(rng: random.Random, count: int, timeout_cycles: int = 100) -> list[Event]:
    """`count` random events of every kind (the bench's counterpart of the hypothesis strategy)."""
    makers: list[Callable[[], Event]] = [
        lambda: ("run", rng.randint(1, 80)),
        lambda: ("late", rng.randint(1, 5)),
        lambda: ("lost", rng.randint(1, 30)),
        # RSI_OFF to RSI_ON takes at least one cycle without a datagram (a clock IPOC shows it)
        lambda: ("pause", rng.randint(1, 300), rng.choice(IPOC_POLICIES)),
        lambda: ("reboot", rng.randint(timeout_cycles, 3 * timeout_cycles)),
        lambda: ("replay", rng.randint(1, 200)),
        lambda: ("absurd", rng.choice(("delay", "ipoc", "axis"))),
    ]
    return [rng.choice(makers)() for _ in range(count)]


# --- named scenarios over UDP (wall clock, 4 ms) ------------------------------------------


def _rsi_off_on(pause_s: float) -> Callable[[PlantCell], None]:
    def scenario(cell: PlantCell) -> None:
        cell.controller.rsi_off_on(pause_s)
        cell.run_cycles(SETTLE_CYCLES)

    return scenario


def _replays(cell: PlantCell) -> None:
    old = cell.controller.recent_datagrams[0]
    for _ in range(5):
        cell.controller.inject(old)
        time.sleep(0.01)  # mid-cycle
        cell.run_cycles(3)


def _absurd_delay(cell: PlantCell) -> None:
    template = cell.controller.recent_datagrams[-1].decode()
    start = template.index('<Delay D="') + len('<Delay D="')
    end = template.index('"', start)
    cell.controller.inject((template[:start] + "2147483648" + template[end:]).encode())
    cell.run_cycles(100)


def reordered_receive_list_config():
    """The shipped Ethernet config with the AKorr elements listed A3, A2, A1, A6, A5, A4."""
    text = DEPLOY_CONFIG.read_text()
    lines = text.splitlines()
    korr = [i for i, line in enumerate(lines) if 'TAG="AKorr.A' in line]
    order = [2, 1, 0, 5, 4, 3]
    reordered = [lines[korr[k]] for k in order]
    for index, line in zip(korr, reordered):
        lines[index] = line
    return parse_ethernet_config("\n".join(lines).encode(), source="reordered AKorr list")


#: name -> (controller settings, ethernet config factory or None, the scenario after settling)
UDP_SCENARIOS: dict[str, tuple[RobotRsiSettings, Callable | None, Callable[[PlantCell], None]]] = {
    "steady (no boundary)": (RobotRsiSettings(), None, lambda cell: cell.run_cycles(SETTLE_CYCLES)),
    **{
        f"RSI_OFF 300 ms RSI_ON, IPOC {policy.value}": (
            RobotRsiSettings(ipoc_across_sessions=policy, ipoc_step=4),
            None,
            _rsi_off_on(0.3),
        )
        for policy in IpocAcrossSessions
    },
    **{
        f"RSI_OFF 600 ms RSI_ON (past Timeout), IPOC {policy.value}": (
            RobotRsiSettings(ipoc_across_sessions=policy, ipoc_step=4),
            None,
            _rsi_off_on(0.6),
        )
        for policy in IpocAcrossSessions
    },
    "controller reboot (1 s, IPOC restarts)": (
        RobotRsiSettings(ipoc_across_sessions=IpocAcrossSessions.RESTART),
        None,
        _rsi_off_on(1.0),
    ),
    "5 replayed datagrams mid-session": (RobotRsiSettings(), None, _replays),
    "one <Delay D=2147483648>": (RobotRsiSettings(), None, _absurd_delay),
    "CorrAct echo wired, RSI_OFF 300 ms RSI_ON, IPOC clock": (
        RobotRsiSettings(ipoc_step=4),
        lambda: load_ethernet_config(CORRACT_CONFIG),
        _rsi_off_on(0.3),
    ),
    "RECEIVE list A3, A2, A1, A6, A5, A4": (
        RobotRsiSettings(),
        reordered_receive_list_config,
        lambda cell: cell.run_cycles(SETTLE_CYCLES),
    ),
}


def run_udp_scenario(name: str) -> dict[str, object]:
    """Settle, run the named scenario, and report what the robot applied."""
    settings, ethernet_factory, scenario = UDP_SCENARIOS[name]
    ethernet = ethernet_factory() if ethernet_factory is not None else None
    cell = start_plant_cell(robot=replace(settings, ipoc_start=10_000), ethernet=ethernet)
    try:
        cell.run_cycles(SETTLE_CYCLES)
        settled_deg = [round(float(v), 4) for v in cell.controller.applied_correction_deg]
        scenario(cell)
        cell.run_cycles(20)
        stats = cell.controller.stats
        return {
            "worst_step_deg": max(stats.max_correction_step_deg),
            "correction_before_deg": settled_deg,
            "correction_after_deg": [round(float(v), 4) for v in cell.controller.applied_correction_deg],
            "robot_sessions": stats.sessions,
            "gateway_sessions": cell.loop.counters["sessions"],
            "cycles": stats.cycles,
            "replies_ok": stats.replies_ok,
            "late": stats.late,
            "faulty": stats.faulty,
            "stale_replies": stats.stale_replies,
            "replies_to_injected": stats.replies_to_injected,
            "stopped": stats.stop_reason.value if stats.stopped else None,
            "settled_after": cell.pd.settled,
            "unanswered_by_gateway": cell.loop.counters["unsure"] + cell.loop.counters["reordered"],
            "loop_alive": cell.loop_alive,
        }
    finally:
        cell.close()
