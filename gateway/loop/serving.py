"""The socket around the cycle: CycleLoop.serve receives, drains to the newest datagram, answers, sends.

`SocketServing` is the part of `gateway.loop.cycle.CycleLoop` that touches the socket; the cycle
itself (`CycleLoop.handle`) takes bytes, so tests drive it without one.
"""

from __future__ import annotations

import socket
from typing import TYPE_CHECKING, Callable

from gateway.loop.counters import C_DRAINED, C_INTERNAL, C_REPLIES, C_WRONG_SOURCE, LoopCounters
from gateway.loop.states import StateMachine

if TYPE_CHECKING:
    from gateway.loop.cycle import LoopSettings

#: At most this many queued datagrams are read per cycle: a flood cannot keep the loop draining.
MAX_DRAIN_PER_CYCLE = 64
_RECV_BUFFER = 65536


class SocketServing:
    """bind() and serve() of CycleLoop: the cycle (handle) and what follows it (after_reply) on a UDP socket."""

    # Set by CycleLoop; read here. handle, after_reply, after_silence and _survive are CycleLoop's.
    settings: LoopSettings
    counters: LoopCounters
    machine: StateMachine
    robot_port: int | None
    clock_ns: Callable[[], int]

    def bind(self) -> socket.socket:
        # No SO_REUSEADDR: with it another local process could bind the same port and receive
        # the robot's datagrams (on UDP, any user's process).
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind((self.settings.listen, self.settings.port))
        return sock

    def serve(self, sock: socket.socket, should_stop: Callable[[], bool]) -> None:
        """Answer datagrams on `sock` until `should_stop()`; counts silence as LOST."""
        settings = self.settings
        cycle_s = settings.cycle_ms / 1000.0
        # Two buffers: while draining a backlog, the newest datagram from the robot is kept in
        # one while the next is read into the other.
        buffers = (bytearray(_RECV_BUFFER), bytearray(_RECV_BUFFER))
        views = (memoryview(buffers[0]), memoryview(buffers[1]))
        current = 0
        silent_cycles = 0
        c = self.counters.values
        sock.settimeout(cycle_s)
        recv_into = sock.recvfrom_into
        clock = self.clock_ns
        while not should_stop():
            try:
                size, address = recv_into(buffers[current])
            except socket.timeout:
                silent_cycles += 1
                if silent_cycles >= settings.lost_after_cycles:
                    self.machine.set_lost(True, f"no packet for {silent_cycles} cycles")
                self.after_silence()
                continue
            except OSError:
                continue
            recv_ns = clock()
            silent_cycles = 0
            # Answer only the newest: a backlog answered in order keeps every reply late. But a
            # datagram from another sender never displaces the robot's: a flood from elsewhere
            # would otherwise leave the robot unanswered until its RSI Timeout.
            sock.setblocking(False)
            try:
                for _ in range(MAX_DRAIN_PER_CYCLE):
                    try:
                        newer_size, newer_address = recv_into(buffers[1 - current])
                    except (BlockingIOError, InterruptedError):
                        break
                    if not self._from_robot(newer_address) and self._from_robot(address):
                        c[C_WRONG_SOURCE] += 1
                        continue
                    current = 1 - current
                    size, address = newer_size, newer_address
                    c[C_DRAINED] += 1
                    recv_ns = clock()
            finally:
                sock.settimeout(cycle_s)
            try:
                reply = self.handle(views[current][:size], address, recv_ns)
            except Exception as exc:  # noqa: BLE001 - a bug must become a hold, never a dead loop
                c[C_INTERNAL] += 1
                self.machine.fault(f"cycle failed: {exc!r}")
                self._survive(exc)
                continue
            if reply is None:
                continue
            try:
                sock.sendto(reply, address)
            except OSError:
                c[C_INTERNAL] += 1
                continue
            send_ns = clock()
            c[C_REPLIES] += 1
            self.after_reply(recv_ns, send_ns)

    def _from_robot(self, address: tuple[str, int]) -> bool:
        """The robot's address, and the session's port once there is a session."""
        return address[0] == self.settings.robot_ip and (self.robot_port is None or address[1] == self.robot_port)
