"""Process helpers: the process tree below a pid, and pinning all of its threads."""

import multiprocessing as mp
import os
import threading
import time

import pytest

from gateway.ops.procutil import descendants, pin_process_tree

pytestmark = pytest.mark.skipif(
    not hasattr(os, "sched_setaffinity") or not os.path.isdir("/proc"), reason="needs Linux /proc and sched_setaffinity"
)


def _parent_of_a_sleeper(started) -> None:
    child = mp.get_context("fork").Process(target=time.sleep, args=(30,))
    child.start()
    started.set()
    child.join()


def test_every_thread_and_descendant_is_pinned_and_later_threads_inherit_it():
    allowed = os.sched_getaffinity(0)
    target = {min(allowed)}
    started, release = mp.get_context("spawn").Event(), threading.Event()
    process = mp.get_context("spawn").Process(target=_parent_of_a_sleeper, args=(started,))
    waiting = threading.Thread(target=release.wait)
    waiting.start()
    process.start()
    try:
        assert started.wait(30)
        tree = descendants(os.getpid())
        grandchildren = descendants(process.pid)
        assert process.pid in tree and len(grandchildren) == 1 and grandchildren[0] in tree
        assert pin_process_tree(target) >= 4  # our threads, the child, the grandchild
        for pid in [process.pid, *grandchildren, waiting.native_id, threading.get_native_id()]:
            assert os.sched_getaffinity(pid) == target
        later = []
        thread = threading.Thread(target=lambda: later.append(os.sched_getaffinity(0)))
        thread.start()
        thread.join()
        assert later == [target]
    finally:
        release.set()
        waiting.join()
        for pid in descendants(process.pid):
            os.kill(pid, 9)
        process.join(10)
        pin_process_tree(allowed)  # every thread of this test process free again


def test_a_process_without_children_has_no_descendants():
    assert descendants(2**22 + 12345) == []
