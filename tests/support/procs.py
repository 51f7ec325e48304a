"""Child-process helpers for cross-process tests: start an emulator CLI, learn its address."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time
from contextlib import contextmanager
from typing import Iterator

from tests.support.paths import REPO_ROOT

_ADDRESS = re.compile(r"(socket://[0-9.]+:\d+|tcp://[0-9.]+:\d+|/dev/pts/\d+|/\S+)")


@contextmanager
def child(
    module: str, *args: str, ready_word: str = "listening", timeout_s: float = 15.0
) -> Iterator[tuple[subprocess.Popen, str]]:
    """Run `python -m module args...`; yield (process, the address its first ready line names)."""
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        [sys.executable, "-m", module, *args],
        cwd=REPO_ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        deadline = time.monotonic() + timeout_s
        address = ""
        seen: list[str] = []
        while time.monotonic() < deadline:
            line = proc.stdout.readline()  # type: ignore[union-attr]
            if not line:
                break
            seen.append(line)
            if ready_word in line:
                match = _ADDRESS.search(line.split(ready_word, 1)[1])
                address = match.group(1) if match else ""
                break
        if not address:
            proc.kill()
            raise RuntimeError(f"{module} did not report its address: {''.join(seen)!r}")
        yield proc, address
    finally:
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(5.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        if proc.stdout is not None:
            proc.stdout.close()
