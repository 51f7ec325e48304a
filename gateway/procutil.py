"""Process helpers for the gateway's children."""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import multiprocessing
import os
import signal
import sys
import types
from typing import Iterator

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


@contextlib.contextmanager
def without_main_import() -> Iterator[None]:
    """Start spawned children inside this block without re-importing the parent's `__main__`.

    A "spawn" child first imports the parent's main module (as `__mp_main__`) before it runs
    its target. The gateway's targets live in small importable modules and need nothing from
    it, but a heavy main (a bench or test runner importing numpy, scipy and the control stack)
    made every driver-host restart cost seconds, during which the gateway held. Only the
    preparation data of `Process.start()` reads `sys.modules["__main__"]`, so a bare stand-in
    for the duration of the start makes the child skip that import.
    """
    main = sys.modules.get("__main__")
    sys.modules["__main__"] = types.ModuleType("__main__")
    try:
        yield
    finally:
        if main is not None:
            sys.modules["__main__"] = main


def descendants(pid: int) -> list[int]:
    """Every process below `pid` (children, grandchildren, ...), from /proc (Linux; [] elsewhere)."""
    parents: dict[int, list[int]] = {}
    try:
        entries = os.listdir("/proc")
    except OSError:
        return []
    for entry in entries:
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat", "rb") as stat:
                # the name may hold spaces and parentheses: the fields follow the last ')'
                fields = stat.read().rsplit(b")", 1)[1].split()
        except (OSError, IndexError):
            continue  # gone meanwhile
        parents.setdefault(int(fields[1]), []).append(int(entry))
    found: list[int] = []
    frontier = [pid]
    while frontier:
        children = parents.get(frontier.pop(), [])
        found.extend(children)
        frontier.extend(children)
    return found


def pin_process_tree(cpus: set[int] | frozenset[int], pid: int | None = None) -> int:
    """Restrict every thread of `pid` (default: this process) and of all its descendants to
    `cpus`; threads and processes started later inherit it. Returns how many threads were
    pinned (0 where the platform has no sched_setaffinity). Threads that exit meanwhile are
    skipped."""
    if not hasattr(os, "sched_setaffinity"):
        return 0
    root = os.getpid() if pid is None else pid
    pinned = 0
    for process in [root, *descendants(root)]:
        try:
            threads = [int(t) for t in os.listdir(f"/proc/{process}/task")]
        except OSError:
            continue
        for thread in threads:
            try:
                os.sched_setaffinity(thread, cpus)  # a Linux thread id works as a pid here
                pinned += 1
            except OSError:
                continue
    return pinned
