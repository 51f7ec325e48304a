"""Only the loop keeps the service's capabilities: side processes drop all but their own at
their start, and children started inside children_without_capabilities() inherit none."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from gateway.ops.procutil import CAP_IPC_LOCK, CAP_NET_BIND_SERVICE, CAP_SYS_NICE
from gateway.ops.side_processes import SideProcess
from tests.support.waiting import wait_for
from tests.support.paths import REPO_ROOT


def cap_eff(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("CapEff:"):
            return int(line.split()[1], 16)
    raise AssertionError(f"no CapEff in /proc/{pid}/status")


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root: only a root child starts with capabilities here")
@pytest.mark.parametrize("keep, expected", [((), 0), ((CAP_NET_BIND_SERVICE,), 1 << CAP_NET_BIND_SERVICE)])
def test_side_processes_drop_their_capabilities_at_start(keep, expected):
    assert cap_eff(os.getpid()) & (1 << CAP_SYS_NICE)  # we have them to lose
    helper = SideProcess("probe", time.sleep, (30,), keep_capabilities=keep)
    helper.start()
    try:
        wait_for(
            lambda: cap_eff(helper.process.pid) == expected,
            timeout_s=30,
            what=f"CapEff {expected:#x} in the side process",
        )
    finally:
        helper.stop(timeout_s=2.0)


def test_drop_is_a_no_op_without_capabilities_and_works_as_root():
    code = (
        "import sys; from gateway.ops.procutil import drop_capabilities; ok = drop_capabilities(); "
        "print(ok, open('/proc/self/status').read().split('CapEff:')[1].split()[0])"
    )
    result = subprocess.run(
        [sys.executable, "-c", code],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=60,
        env=dict(os.environ, PYTHONPATH=str(REPO_ROOT)),
    )
    assert result.stdout.split() == ["True", "0000000000000000"], result.stderr


_AMBIENT_PROBE = """
import multiprocessing, sys, time
from gateway.ops.procutil import ambient_capabilities, children_without_capabilities
def cap_eff(pid):
    # start() returns right after the fork; the capabilities are the exec()'s once the new
    # interpreter runs.
    deadline = time.monotonic() + 30
    while b"spawn_main" not in open(f"/proc/{pid}/cmdline", "rb").read() and time.monotonic() < deadline:
        time.sleep(0.01)
    for line in open(f"/proc/{pid}/status"):
        if line.startswith("CapEff:"):
            return int(line.split()[1], 16)
context = multiprocessing.get_context("spawn")
with children_without_capabilities():
    plain = context.Process(target=time.sleep, args=(20,), daemon=True)
    plain.start()
loop_like = context.Process(target=time.sleep, args=(20,), daemon=True)
loop_like.start()
print(cap_eff(plain.pid), cap_eff(loop_like.pid), sorted(ambient_capabilities()))
plain.kill(); loop_like.kill()
"""


#: The probe needs only the standard library and gateway.ops.procutil; the user nobody may not be
#: able to reach the test's own interpreter (a pyenv under /root), the system's it can.
SYSTEM_PYTHON = shutil.which("python3", path="/usr/bin:/bin")


@pytest.mark.skipif(
    os.geteuid() != 0 or shutil.which("setpriv") is None or SYSTEM_PYTHON is None,
    reason="needs root, setpriv (util-linux) and /usr/bin/python3 to run as a user with ambient capabilities",
)
def test_a_service_user_s_children_get_no_capabilities_but_the_loop_keeps_them():
    """As under systemd: an unprivileged user holding SYS_NICE and IPC_LOCK as ambient caps."""
    caps = "+sys_nice,+ipc_lock"
    result = subprocess.run(
        [
            "setpriv",
            "--reuid=65534",
            "--regid=65534",
            "--clear-groups",
            f"--inh-caps={caps}",
            f"--ambient-caps={caps}",
            SYSTEM_PYTHON,
            "-c",
            _AMBIENT_PROBE,
        ],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=60,
        env={"PATH": os.environ.get("PATH", "/usr/bin:/bin"), "PYTHONPATH": str(REPO_ROOT)},
    )
    assert result.returncode == 0, result.stderr
    plain, loop_like, ambient_after = result.stdout.split(maxsplit=2)
    wanted = (1 << CAP_SYS_NICE) | (1 << CAP_IPC_LOCK)
    assert int(plain) == 0  # a driver host or the trace writer
    assert int(loop_like) == wanted  # the loop
    assert ambient_after.strip() == str(sorted([CAP_IPC_LOCK, CAP_SYS_NICE]))  # raised again afterwards


def test_drop_capabilities_keeps_only_what_it_is_asked_to_in_this_process():
    # In a child of ours (never in the test process itself: dropping cannot be undone).
    code = (
        f"from gateway.ops.procutil import drop_capabilities; drop_capabilities([{CAP_SYS_NICE}]); "
        "print(int(open('/proc/self/status').read().split('CapEff:')[1].split()[0], 16))"
    )
    result = subprocess.run(
        [sys.executable, "-c", code],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=60,
        env=dict(os.environ, PYTHONPATH=str(REPO_ROOT)),
    )
    assert int(result.stdout) == cap_eff(os.getpid()) & (1 << CAP_SYS_NICE), result.stderr
