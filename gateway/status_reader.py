"""Attach to the loop's StatusBlock from a process that is not the block's owner.

Python < 3.13 registers every SharedMemory it opens, attached or created, with the process's
resource tracker, and the tracker unlinks all registered segments when that process exits.
A status server or exporter started on its own (not forked from the supervisor) would then
delete the loop's live status block on exit. Attaching through here unregisters the segment
again, so only the owner (the supervisor) ever unlinks it. (Python 3.13 has track=False.)
"""

from __future__ import annotations

from multiprocessing import resource_tracker

from gateway.status_block import StatusBlock


def attach_status_block(name: str) -> StatusBlock:
    """StatusBlock.attach(name) without handing the segment to this process's resource tracker."""
    block = StatusBlock.attach(name)
    shm = block._shm  # the block keeps its SharedMemory private; this is the one place that needs it
    try:
        resource_tracker.unregister(shm._name, "shared_memory")  # the name as registered (with "/")
    except Exception:  # no tracker running in this process: nothing to undo
        pass
    return block
