"""A python-can bus that plays a scripted CAN transcript, in the style of canopen's own tests.

The script is a list of ("tx" | "rx", can_id, hex data). Frames the code under test sends
are recorded; while they match the next "tx" line, the "rx" lines after it are delivered.
After a mismatch nothing more is answered, so the test sees exactly where it diverged.
"""

from __future__ import annotations

import queue
import threading
from typing import Sequence

import can

Line = tuple[str, int, str]


def frame(can_id: int, hex_data: str) -> tuple[int, bytes]:
    return can_id, bytes.fromhex(hex_data)


class ScriptedBus(can.BusABC):
    """Answers the code under test from a transcript."""

    def __init__(self, script: Sequence[Line], channel: str = "scripted", **kwargs: object) -> None:
        self._script = list(script)
        self._position = 0
        self.sent: list[tuple[int, bytes]] = []
        self.diverged: str | None = None
        self._rx: queue.Queue[can.Message] = queue.Queue()
        self._lock = threading.Lock()
        self.channel_info = channel
        super().__init__(channel=channel)
        self._release_rx()

    @property
    def expected_tx(self) -> list[tuple[int, bytes]]:
        return [frame(can_id, data) for kind, can_id, data in self._script if kind == "tx"]

    @property
    def finished(self) -> bool:
        return self._position >= len(self._script)

    def inject(self, can_id: int, hex_data: str) -> None:
        """Deliver a frame now, outside the script (device-initiated traffic)."""
        self._rx.put(can.Message(arbitration_id=can_id, data=bytes.fromhex(hex_data), is_extended_id=False))

    def _release_rx(self) -> None:
        while self._position < len(self._script) and self._script[self._position][0] == "rx":
            _, can_id, data = self._script[self._position]
            self.inject(can_id, data)
            self._position += 1

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        sent = (msg.arbitration_id, bytes(msg.data))
        with self._lock:
            self.sent.append(sent)
            if self.diverged or self.finished:
                return
            kind, can_id, data = self._script[self._position]
            if kind == "tx" and frame(can_id, data) == sent:
                self._position += 1
                self._release_rx()
            else:
                self.diverged = f"expected {kind} {can_id:#x} {data}, got {sent[0]:#x} {sent[1].hex()}"

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        try:
            return self._rx.get(timeout=timeout if timeout is not None else 1.0), False
        except queue.Empty:
            return None, False

    def shutdown(self) -> None:
        super().shutdown()
