"""Start and stop the status server and the metrics exporter beside the loop (for the supervisor).

Each runs in its own process so its Python threads, HTTP and Modbus traffic never share the
loop's GIL. They are started with the "spawn" method: a fresh interpreter that inherits no
threads, locks or real-time settings from the supervisor. They only read the status block
(and the status server posts commands when allowed), so they can be restarted at any time.
"""

from __future__ import annotations

import multiprocessing
from dataclasses import dataclass, field
from typing import Any, Callable

from gateway.config import CellConfig


@dataclass
class SideProcess:
    """One helper process: its name, how to start it, and the running process."""

    name: str
    target: Callable[..., None]
    args: tuple[Any, ...]
    process: Any = None
    restarts: int = 0
    _context: Any = field(default_factory=lambda: multiprocessing.get_context("spawn"), repr=False)

    def start(self) -> None:
        self.process = self._context.Process(target=self.target, args=self.args, name=f"hilgw-{self.name}",
                                             daemon=True)
        self.process.start()

    def alive(self) -> bool:
        return self.process is not None and self.process.is_alive()

    def stop(self, timeout_s: float = 5.0) -> int | None:
        """SIGTERM, wait, then SIGKILL if needed; returns the exit code."""
        if self.process is None:
            return None
        if self.process.is_alive():
            self.process.terminate()
            self.process.join(timeout_s)
            if self.process.is_alive():
                self.process.kill()
                self.process.join(timeout_s)
        return self.process.exitcode


def side_processes(cell: CellConfig, block_name: str) -> list[SideProcess]:
    """The helpers the cell file enables ([status] and [metrics]), not started yet."""
    from gateway import metrics, plc_status

    helpers = []
    if cell.status.enabled:
        helpers.append(SideProcess("plc-status", plc_status.run_process, (block_name, cell.status)))
    if cell.metrics.enabled:
        joints = tuple(sorted(e.joint for e in cell.encoders)) or tuple(range(1, 7))
        helpers.append(SideProcess("metrics", metrics.run_process, (block_name, cell.metrics, joints)))
    return helpers


def restart_dead(helpers: list[SideProcess], max_restarts: int = 10) -> list[str]:
    """Restart helpers that died (call from the supervisor's housekeeping); returns their names."""
    restarted = []
    for helper in helpers:
        if helper.process is not None and not helper.alive() and helper.restarts < max_restarts:
            helper.restarts += 1
            helper.start()
            restarted.append(helper.name)
    return restarted
