"""E201 position reads in step with a lockstep controller: one read per device per cycle.

In lockstep, virtual time only advances when the gateway has answered, so a driver polling
on the wall clock at 2 kHz reads the same frozen state many times a cycle (each read costs
both processes CPU), and the cell must still wait until a read of the new state has reached
the gateway. Here the cell's own thread serves the adapters' links (taken over from their
serving threads, `E201Emulator.take_link`) and holds each position read until the next
cycle:

    after the axis step of cycle k:  answer the read each device holds with state k
    then wait until each device asks again: its driver has published state k
    (the driver writes its next command only after publishing) and that read is held

So the gateway sees every cycle's state, a fraction of a cycle old as on a real cell, at one
read per device per cycle. The bytes are the adapter's own (`E201Device.respond`); set-up
commands (power, clock) are answered at once. The driver's reply timeout must cover a held
read: a whole gateway cycle on the wall clock.
"""

from __future__ import annotations

import select
import time
from dataclasses import dataclass, field
from typing import Sequence

from drivers.e201_protocol import READ_FORMATTED, READ_POSITION
from sim_devices.e201 import E201Emulator, E201Link

_READS = (READ_POSITION, READ_FORMATTED)


@dataclass
class _Served:
    emulator: E201Emulator
    link: E201Link
    held: list[bytes] = field(default_factory=list)
    answered: bool = False  # a read was answered with this cycle's state
    gone: bool = False  # the link failed: not waited for until it reads again


class E201LockstepServer:
    """Serves the links of `emulators` from the caller's thread (see the module docstring)."""

    def __init__(self, emulators: Sequence[E201Emulator]) -> None:
        self._emulators = list(emulators)
        self._served: list[_Served] = []
        self.reads_answered = 0
        self.timeouts = 0  # cycles in which some device did not ask again in time

    def engage(self, timeout_s: float = 1.0) -> list[E201Emulator]:
        """Take every link over; returns the emulators whose link could not be taken (no
        host connected): their own threads keep serving them."""
        left = []
        for emulator in self._emulators:
            link = emulator.take_link(timeout_s)
            if link is None:
                left.append(emulator)
            else:
                self._served.append(_Served(emulator, link))
        return left

    @property
    def engaged(self) -> int:
        return len(self._served)

    def cycle(self, timeout_s: float) -> bool:
        """Answer the held reads with the current state and wait until every device has
        asked again (False after `timeout_s`: a silent host must not stop the robot)."""
        self.answer_held()
        return self.wait_until_asked(timeout_s)

    def answer_held(self) -> None:
        """The first half of `cycle`: answer each held read with the current state."""
        for s in self._served:
            s.answered = s.gone = False
            if s.held:
                self._answer(s, s.held.pop(0))

    def wait_until_asked(self, timeout_s: float) -> bool:
        """The second half of `cycle`: wait until every device has been answered with the
        current state and has asked again."""
        pending = [s for s in self._served if not (s.answered and s.held)]
        deadline = time.monotonic() + timeout_s
        while pending:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                self.timeouts += 1
                return False
            by_fd = {s.link.fd: s for s in pending}
            try:
                readable, _, _ = select.select(list(by_fd), [], [], remaining)
            except (OSError, ValueError):  # a descriptor closed under us (unplug)
                readable = []
                for s in pending:
                    s.gone = True
            for fd in readable:
                self._take(by_fd[fd])
            pending = [s for s in pending if not s.gone and not (s.answered and s.held)]
        return True

    def _take(self, s: _Served) -> None:
        try:
            data = s.link.read()
        except OSError:
            data = b""
        if not data:
            s.gone = True  # the host closed the link (it re-opens it); wait for it next cycle
            return
        s.gone = False
        for command in s.link.splitter.feed(data):
            if command in _READS and s.answered:
                s.held.append(command)
            else:
                self._answer(s, command)

    def _answer(self, s: _Served, command: bytes) -> None:
        device = s.emulator.device
        reply = device.respond(command)
        if not reply:
            return  # an injected no-reply: the driver times out and asks again
        delay_s = device.faults.slow_reply_ms / 1000.0
        if delay_s > 0:
            time.sleep(delay_s)
        try:
            s.link.write(reply)
        except OSError:
            s.gone = True
            return
        if command in _READS:
            s.answered = True
            self.reads_answered += 1

    def release(self) -> None:
        """Answer what is held (so no driver waits out its timeout) and give the links back."""
        for s in self._served:
            while s.held:
                self._answer(s, s.held.pop(0))
            s.emulator.give_back_link()
        self._served.clear()
