"""Attach to the loop's StatusBlock from a process that is not the block's owner.

`StatusBlock.attach` goes through `gateway.ipc.shm.attach_untracked`, so a reader started on its
own never unlinks the loop's live block when it exits. Kept as the readers' entry point.
A block of another layout (an older loop) raises gateway.ipc.status_block.StatusLayoutError.
"""

from __future__ import annotations

from gateway.ipc.status_block import StatusBlock


def attach_status_block(name: str) -> StatusBlock:
    """StatusBlock.attach(name): never handed to this process's resource tracker."""
    return StatusBlock.attach(name)
