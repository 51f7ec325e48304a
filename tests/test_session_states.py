"""IPOC sessions and the derived gateway state."""

import pytest

from gateway.session import IpocEvent, IpocTracker
from gateway.states import GatewayState, StateMachine


@pytest.mark.parametrize("step", [1, 4, 12])
def test_learns_any_step_and_counts_gaps(step):
    tracker = IpocTracker()
    base = 4_208_155
    assert tracker.observe(base)[0] is IpocEvent.NEW_SESSION
    assert tracker.observe(base + step)[0] is IpocEvent.NEXT
    assert tracker.step == step
    assert tracker.observe(base + 4 * step) == (IpocEvent.GAP, 2)
    assert tracker.observe(base + 4 * step) == (IpocEvent.DUPLICATE, 0)
    assert tracker.observe(base + 2 * step) == (IpocEvent.REORDERED, 0)
    assert tracker.observe(base + 5 * step) == (IpocEvent.NEXT, 0)
    c = tracker.counters
    assert (c.sessions, c.gaps, c.lost_cycles, c.duplicates, c.reordered) == (1, 1, 2, 1, 1)


def test_first_difference_spanning_a_loss_is_corrected():
    tracker = IpocTracker()
    tracker.observe(100)
    tracker.observe(108)  # two cycles of 4 lost? step not known yet: learned as 8
    assert tracker.observe(112)[0] is IpocEvent.NEXT
    assert tracker.step == 4
    assert tracker.observe(124) == (IpocEvent.GAP, 2)


def test_restart_backwards_or_far_ahead_is_a_new_session():
    tracker = IpocTracker(max_gap_cycles=100)
    tracker.observe(50_000)
    tracker.observe(50_004)
    assert tracker.observe(12)[0] is IpocEvent.NEW_SESSION
    tracker.observe(16)
    assert tracker.observe(16 + 4 * 101)[0] is IpocEvent.NEW_SESSION
    assert tracker.counters.sessions == 3


def test_state_is_derived_and_transitions_reported_once():
    seen = []
    machine = StateMachine(fault_after_degraded_cycles=3, on_transition=lambda a, b, why: seen.append((a, b)))
    assert machine.cycle(True) is GatewayState.PASSIVE
    machine.cycle(False)  # not armed: degradation does not count
    assert machine.state is GatewayState.PASSIVE and machine.degraded_cycles == 0
    machine.arm()
    assert machine.state is GatewayState.ARMED
    assert machine.cycle(False, "stale J2") is GatewayState.DEGRADED
    assert machine.cycle(True) is GatewayState.ARMED
    machine.cycle(False)
    machine.cycle(False)
    assert machine.cycle(False) is GatewayState.FAULT
    assert "degraded for 3 cycles" in machine.fault_reason
    assert machine.cycle(True) is GatewayState.FAULT  # latched
    machine.set_lost(True)
    assert machine.state is GatewayState.FAULT  # fault outranks lost
    machine.reset()
    assert machine.state is GatewayState.LOST
    machine.set_lost(False)
    assert machine.state is GatewayState.PASSIVE  # reset disarms: going live again is a decision
    S = GatewayState
    assert seen == [(S.PASSIVE, S.ARMED), (S.ARMED, S.DEGRADED), (S.DEGRADED, S.ARMED), (S.ARMED, S.DEGRADED),
                    (S.DEGRADED, S.FAULT), (S.FAULT, S.LOST), (S.LOST, S.PASSIVE)]
