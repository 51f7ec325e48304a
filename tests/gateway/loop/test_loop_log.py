"""The loop's log never blocks on its stream (stderr is the journal under systemd): a writer
thread does the writes, and when it is stuck messages are dropped and counted."""

from __future__ import annotations

import io
import os
import re
import select
import time

from gateway.loop.process import LogHandOff
from tests.support.waiting import wait_for


def test_messages_reach_the_stream_in_order():
    stream = io.StringIO()
    log = LogHandOff(stream, prefix="p: ")
    for k in range(5):
        log(f"message {k}")
    wait_for(lambda: stream.getvalue().count("\n") == 5, timeout_s=5, what="the writes")
    log.close()
    assert stream.getvalue() == "".join(f"p: message {k}\n" for k in range(5)) and log.dropped == 0


def test_a_blocked_stream_never_blocks_the_caller_and_drops_are_reported():
    read_end, write_end = os.pipe()
    stream = os.fdopen(write_end, "w", buffering=1)
    os.set_blocking(write_end, True)
    log = LogHandOff(stream, prefix="", capacity=16)
    try:
        # Nobody reads the pipe: the writer thread blocks once the pipe's buffer is full.
        started = time.perf_counter()
        slowest_s = 0.0
        for k in range(20_000):
            before = time.perf_counter()
            log(f"message {k:05d} " + "x" * 100)
            slowest_s = max(slowest_s, time.perf_counter() - before)
        elapsed_s = time.perf_counter() - started
        assert log.dropped > 0  # 2 MB of messages cannot all fit a 64 KiB pipe and 16 slots
        assert slowest_s < 0.05 and elapsed_s < 2.0, (slowest_s, elapsed_s)
        dropped = log.dropped
        # The reader comes back: what was kept arrives, then the count of what was not (in one
        # or more lines: the writer may have caught up for a moment in between).
        text = ""
        deadline = time.monotonic() + 10

        def reported() -> int:
            return sum(
                int(n) for n in re.findall(r"^(\d+) messages dropped \(the log writer fell behind\)$", text, re.M)
            )

        while reported() < dropped and time.monotonic() < deadline:
            if select.select([read_end], [], [], 0.2)[0]:
                text += os.read(read_end, 1 << 20).decode()
        assert reported() == dropped
        assert text.startswith("message 00000 ")
    finally:
        log.close(timeout_s=1.0)
        stream.close()
        os.close(read_end)
