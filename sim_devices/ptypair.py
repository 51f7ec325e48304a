"""Two pseudo-terminals joined back to back, like `socat pty pty`: a null-modem cable.

Whatever is written to `a_path` is read from `b_path` and vice versa. Each end is the slave
side of its own pty, so both can be opened by name (pyserial, pymodbus) with no real port.
"""

from __future__ import annotations

import os
import select
import threading
import tty


class PtyPair:
    """A relay thread copying bytes between the master sides of two ptys."""

    def __init__(self) -> None:
        self._masters: list[int] = []
        self._slaves: list[int] = []
        paths = []
        for _ in range(2):
            master, slave = os.openpty()
            tty.setraw(slave)  # raw: no echo, no CR/LF translation, binary-safe
            tty.setraw(master)
            self._masters.append(master)
            self._slaves.append(slave)  # held open so the master never sees EOF between clients
            paths.append(os.ttyname(slave))
        self.a_path, self.b_path = paths
        self.bytes_relayed = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._relay, name="ptypair", daemon=True)

    def start(self) -> PtyPair:
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        for fd in self._masters + self._slaves:
            try:
                os.close(fd)
            except OSError:
                pass

    def __enter__(self) -> PtyPair:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _relay(self) -> None:
        a, b = self._masters
        peer = {a: b, b: a}
        while not self._stop.is_set():
            readable, _, _ = select.select([a, b], [], [], 0.05)
            for fd in readable:
                try:
                    data = os.read(fd, 4096)
                except OSError:
                    continue  # EIO while no one holds that end open
                if data:
                    os.write(peer[fd], data)
                    self.bytes_relayed += len(data)
