"""Property: over random sequences of sessions, pauses, reboots, losses, replays and absurd
datagrams, every value the robot takes is within limits.step_deg of what it applied before, and
the gateway keeps answering. Virtual time (sim_devices/virtual_krc.py), the real CycleLoop and codec."""

from __future__ import annotations

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
import pytest

from sim.plant_cell import STEP_DEG, virtual_plant
from sim.session_scenarios import play
from sim_devices.virtual_krc import worst_step

TIMEOUT_CYCLES = 100


def make_krc(seed: int):
    return virtual_plant(seed, timeout_cycles=TIMEOUT_CYCLES)


EVENTS = st.one_of(
    st.tuples(st.just("run"), st.integers(1, 80)),
    st.tuples(st.just("late"), st.integers(1, 5)),  # our replies reach the robot too late
    st.tuples(st.just("lost"), st.integers(1, 30)),  # datagrams lost on the way to the gateway
    # RSI_OFF to RSI_ON takes at least one cycle without a datagram (a clock IPOC shows the gap)
    st.tuples(st.just("pause"), st.integers(1, 300), st.sampled_from(["clock", "restart", "jump"])),
    st.tuples(st.just("reboot"), st.integers(TIMEOUT_CYCLES, 3 * TIMEOUT_CYCLES)),
    st.tuples(st.just("replay"), st.integers(1, 200)),
    st.tuples(st.just("absurd"), st.sampled_from(["delay", "ipoc", "axis"])),
)


@pytest.mark.slow
@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(events=st.lists(EVENTS, min_size=1, max_size=12), seed=st.integers(0, 2**16))
def test_every_value_the_robot_takes_is_within_the_step_limit(events, seed):
    krc = make_krc(seed)
    for _ in range(60):  # converge first: the correction carries something that could jump
        krc.cycle()
    play(krc, events)
    taken_before = krc.side.replies_taken
    for _ in range(60):
        krc.cycle()
    assert worst_step(krc.side) <= STEP_DEG + 1e-12, (krc.side, events)
    # the gateway keeps answering: at most a couple of cycles to confirm a new session
    assert krc.side.replies_taken - taken_before >= 55, (krc.side, events)


def test_the_scenarios_reach_every_boundary():
    """The property above is not vacuous: the named scenarios happen and corrections are large."""
    krc = make_krc(1)
    for _ in range(200):
        krc.cycle()
    assert abs(krc.total_deg[0] + 0.2) < 0.01  # converged: a jump back would be 0.2 deg
    play(
        krc,
        [
            ("pause", 75, "clock"),
            ("run", 100),
            ("pause", 75, "restart"),
            ("run", 100),
            ("pause", 20, "jump"),
            ("run", 100),
            ("replay", 50),
            ("run", 5),
            ("reboot", 250),
            ("run", 100),
        ],
    )
    assert krc.side.sessions == 5 and krc.loop.counters["sessions"] == 5
    assert worst_step(krc.side) <= STEP_DEG + 1e-12
