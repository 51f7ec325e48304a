"""Process helpers for the gateway's children."""

from __future__ import annotations

import ctypes
import ctypes.util
import multiprocessing
import os
import signal

_PR_SET_PDEATHSIG = 1


def die_with_parent(signum: int = signal.SIGTERM) -> None:
    """Ask the kernel to send `signum` to this process when its parent dies (Linux).

    A SIGKILLed supervisor cannot stop its children; without this they would run on,
    orphaned, holding the RSI port and the adapters. A parent that died before this call
    (while the child was still importing) is caught too: the multiprocessing parent's pid is
    compared with the actual parent, which is then init or a subreaper.
    """
    spawner = multiprocessing.parent_process()
    parent = spawner.pid if spawner is not None and spawner.pid else os.getppid()
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signum, 0, 0, 0)
    except OSError:
        return
    if os.getppid() != parent:  # the parent died before the request took effect
        os.kill(os.getpid(), signum)
