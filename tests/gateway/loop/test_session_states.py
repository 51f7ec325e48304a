"""IPOC sessions and the derived gateway state."""

import pytest

from gateway.loop.session_judge import ANSWERED, SessionJudge, Verdict
from gateway.loop.states import GatewayState, StateMachine


CYCLE_NS = 4_000_000


def judge_at(timeout_cycles=100):
    return SessionJudge(timeout_cycles=timeout_cycles, cycle_ns=CYCLE_NS)


class Robot:
    """Feeds a judge the way a KRC numbers its datagrams: one per cycle, Delay cumulative."""

    def __init__(self, judge, ipoc=4_208_155, step=4, delay=0):
        self.judge, self.ipoc, self.step, self.delay, self.now = judge, ipoc, step, delay, 0

    def send(self, answer=True, skip=0):
        """One datagram after `skip` datagrams the gateway never saw; returns the judgement."""
        self.ipoc += self.step * (skip + 1)
        self.now += CYCLE_NS * (skip + 1)
        self.delay += skip  # the robot counted each datagram we never saw
        verdict = self.judge.observe(self.ipoc, self.delay, self.now)
        if verdict[0] in ANSWERED and answer:
            self.judge.answered()
        else:
            self.delay += 1  # the robot counts the cycle it got no reply for
        return verdict


@pytest.mark.parametrize("step", [1, 4, 12])
def test_learns_any_step_counts_gaps_and_drops_duplicates_and_stale(step):
    judge = judge_at()
    base = 4_208_155
    assert judge.observe(base, 0, 0)[0] is Verdict.NEW_SESSION
    judge.answered()
    assert judge.observe(base + step, 0, CYCLE_NS) == (Verdict.NEXT, 0, True)
    judge.answered()
    assert judge.step == step
    # two datagrams lost on the way: the robot counted both late
    assert judge.observe(base + 4 * step, 2, 4 * CYCLE_NS) == (Verdict.GAP, 2, True)
    assert judge.observe(base + 4 * step, 2, 4 * CYCLE_NS)[0] is Verdict.DUPLICATE
    assert judge.observe(base + 2 * step, 0, 4 * CYCLE_NS)[0] is Verdict.STALE
    c = judge.counters
    assert (c.sessions, c.gaps, c.lost_cycles, c.duplicates, c.stale) == (1, 1, 2, 1, 1)


def test_delay_tells_whether_the_robot_took_our_last_reply():
    robot = Robot(judge_at())
    assert robot.send()[0] is Verdict.NEW_SESSION
    assert robot.send() == (Verdict.NEXT, 0, True)
    robot.send(answer=False)  # we did not answer: the robot held, Delay + 1
    assert robot.send() == (Verdict.NEXT, 0, False)
    # our reply arrived late: the robot counted it and kept what it had
    robot.delay += 1
    assert robot.send() == (Verdict.NEXT, 0, False)
    assert robot.send(skip=3) == (Verdict.GAP, 3, True)
    assert robot.judge.counters.reply_not_taken == 1


@pytest.mark.parametrize("variant", ["ipoc runs on", "ipoc restarts low", "ipoc jumps ahead"])
def test_rsi_off_on_after_a_short_pause_is_a_new_session(variant):
    robot = Robot(judge_at())
    for _ in range(50):
        robot.send()
    robot.now += 300_000_000  # RSI_OFF, 300 ms, RSI_ON: shorter than the Timeout (400 ms)
    robot.delay = 0  # Delay restarts with the session
    if variant == "ipoc runs on":
        robot.ipoc += 300  # a millisecond clock: 4 per 4 ms cycle
    else:
        robot.ipoc = 1000 if variant == "ipoc restarts low" else robot.ipoc + 10**9
    first = robot.send()
    # Alone, it could be a replay or a forgery (Delay went down, the IPOC jumped): not answered.
    assert first[0] in (Verdict.STALE, Verdict.UNSURE)
    assert robot.send()[0] is Verdict.NEW_SESSION  # it goes on, the old session does not


def test_one_forged_datagram_does_not_end_the_session():
    robot = Robot(judge_at(), delay=5)
    for _ in range(20):
        robot.send()
    # The next IPOC with an absurd Delay, then with Delay gone down to 0: neither is trusted.
    assert robot.judge.observe(robot.ipoc + robot.step, 2**31 - 1, robot.now + 1)[0] is Verdict.UNSURE
    assert robot.send() == (Verdict.NEXT, 0, True)
    robot.judge.observe(robot.ipoc + robot.step, 0, robot.now + 1)
    assert robot.send() == (Verdict.NEXT, 0, True)
    assert robot.judge.counters.sessions == 1


def test_a_replay_never_starts_a_session_while_the_session_runs():
    robot = Robot(judge_at())
    for _ in range(20):
        robot.send()
    old = robot.ipoc - 40
    assert robot.judge.observe(old, 0, robot.now + 1)[0] is Verdict.STALE
    assert robot.send() == (Verdict.NEXT, 0, True)  # the live session goes on
    assert robot.judge.observe(old + 4, 1, robot.now + 1)[0] is Verdict.STALE  # the replay's next: still stale
    assert robot.judge.counters.sessions == 1


def test_silence_of_a_timeout_or_a_timeout_of_missed_cycles_ends_the_session():
    robot = Robot(judge_at(timeout_cycles=10))
    for _ in range(5):
        robot.send()
    robot.now += 10 * CYCLE_NS  # silent for the Timeout: the robot has stopped
    assert robot.send()[0] is Verdict.NEW_SESSION
    robot.send()
    assert robot.send(skip=10)[0] is Verdict.NEW_SESSION  # the IPOC says Timeout cycles went by


def test_a_restarted_loop_does_not_know_the_session_until_a_timeout_passed():
    judge = judge_at()
    judge.resume(0)
    assert judge.observe(5000, 3, CYCLE_NS)[0] is Verdict.RESUMED
    judge = judge_at()
    judge.resume(0)
    assert judge.observe(5000, 3, 100 * CYCLE_NS)[0] is Verdict.NEW_SESSION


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
    assert seen == [
        (S.PASSIVE, S.ARMED),
        (S.ARMED, S.DEGRADED),
        (S.DEGRADED, S.ARMED),
        (S.ARMED, S.DEGRADED),
        (S.DEGRADED, S.FAULT),
        (S.FAULT, S.LOST),
        (S.LOST, S.PASSIVE),
    ]
