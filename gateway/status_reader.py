"""Attach to the loop's StatusBlock from a process that is not the block's owner.

Python < 3.13 registers every SharedMemory it opens, attached or created, with the resource
tracker, and the tracker unlinks every registered segment when its process tree ends. A
status server or exporter started on its own (not from the supervisor) gets a tracker of its
own, which would delete the loop's live status block when the reader exits. Attaching
through here skips that registration (what Python 3.13's `track=False` does), so only the
owner (the supervisor) ever unlinks the block, whichever way the reader was started.
"""

from __future__ import annotations

import contextlib
from multiprocessing import resource_tracker
from typing import Iterator

from gateway.status_block import StatusBlock


@contextlib.contextmanager
def _untracked_shared_memory() -> Iterator[None]:
    # multiprocessing.shared_memory calls resource_tracker.register(name, "shared_memory") in
    # SharedMemory.__init__; skip exactly that while attaching (the process is single-threaded
    # here, so nothing else registers in between).
    original = resource_tracker.register

    def register(name: str, rtype: str) -> None:
        if rtype != "shared_memory":
            original(name, rtype)

    resource_tracker.register = register
    try:
        yield
    finally:
        resource_tracker.register = original


def attach_status_block(name: str) -> StatusBlock:
    """StatusBlock.attach(name) without handing the segment to a resource tracker."""
    with _untracked_shared_memory():
        return StatusBlock.attach(name)
