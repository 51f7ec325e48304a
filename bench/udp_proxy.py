"""A UDP proxy between the emulated controller and the gateway that injects network faults.

The controller sends to the proxy's front port; the proxy forwards each <Rob> from its own
back socket (so the gateway sees one robot address) and relays the replies. Knobs (set at any
time, thread-safe enough for single assignments): drop the next N robot datagrams, delay
replies, duplicate or reorder robot datagrams, and `inject()` arbitrary bytes from the robot's
address (the back socket) for hostile-XML tests.
"""

from __future__ import annotations

import heapq
import selectors
import socket
import threading
import time


class UdpProxy:
    """Start with `start()`; `front_port` is where the controller sends; `close()` ends it."""

    def __init__(self, gateway: tuple[str, int], host: str = "127.0.0.1") -> None:
        self.gateway = gateway
        self.front = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.front.bind((host, 0))
        self.back = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.back.bind((host, 0))
        self.front_port = self.front.getsockname()[1]
        self.drop_next = 0  # robot datagrams still to drop
        self.reply_delay_ns = 0
        self.duplicate = False
        self.reorder = False
        self.forwarded = self.dropped = self.duplicated = self.reordered = self.replies = 0
        self._held: bytes | None = None
        self._controller: tuple[str, int] | None = None
        self._delayed: list[tuple[int, int, bytes]] = []
        self._sequence = 0
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, name="udp-proxy", daemon=True)

    def start(self) -> UdpProxy:
        self._thread.start()
        return self

    def inject(self, data: bytes) -> None:
        """Send bytes to the gateway from the robot's address, as the robot would."""
        with self._lock:
            self.back.sendto(data, self.gateway)

    def clear(self) -> None:
        self.drop_next = 0
        self.reply_delay_ns = 0
        self.duplicate = self.reorder = False

    def _forward(self, data: bytes) -> None:
        with self._lock:
            self.back.sendto(data, self.gateway)
        self.forwarded += 1

    def _from_controller(self, data: bytes) -> None:
        if self.drop_next > 0:
            self.drop_next -= 1
            self.dropped += 1
            return
        if self.reorder:
            if self._held is None:
                self._held = data
                return
            self._forward(data)
            self._forward(self._held)  # the older one arrives second
            self._held = None
            self.reordered += 1
            return
        if self._held is not None:
            self._forward(self._held)
            self._held = None
        self._forward(data)
        if self.duplicate:
            self._forward(data)
            self.duplicated += 1

    def _run(self) -> None:
        selector = selectors.DefaultSelector()
        selector.register(self.front, selectors.EVENT_READ, "front")
        selector.register(self.back, selectors.EVENT_READ, "back")
        while not self._stop.is_set():
            timeout = 0.05
            if self._delayed:
                timeout = max(0.0, (self._delayed[0][0] - time.monotonic_ns()) / 1e9)
            for key, _ in selector.select(timeout):
                try:
                    data, source = key.fileobj.recvfrom(65535)
                except OSError:
                    continue
                if key.data == "front":
                    self._controller = source
                    self._from_controller(data)
                elif source == self.gateway and self._controller is not None:
                    self.replies += 1
                    if self.reply_delay_ns:
                        self._sequence += 1
                        heapq.heappush(self._delayed, (time.monotonic_ns() + self.reply_delay_ns, self._sequence, data))
                    else:
                        self.front.sendto(data, self._controller)
            now = time.monotonic_ns()
            while self._delayed and self._delayed[0][0] <= now:
                _, _, data = heapq.heappop(self._delayed)
                if self._controller is not None:
                    self.front.sendto(data, self._controller)
        selector.close()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.front.close()
        self.back.close()
