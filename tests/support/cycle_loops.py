"""LoopSettings of the in-process CycleLoop tests: the robot on loopback, 4 ms, gratings on A1..A3."""

from __future__ import annotations

from typing import Any

from gateway.loop.cycle import LoopSettings
from rsi.elements import CorrectionMode
from rsi.sen_reply import SenLayout

ROBOT_ADDRESS = ("127.0.0.1", 6008)


def loop_settings(**overrides: Any) -> LoopSettings:
    """Settings of a loop that never binds a socket (port 0); `overrides` replace any field."""
    fields: dict[str, Any] = {
        "robot_ip": ROBOT_ADDRESS[0],
        "listen": "127.0.0.1",
        "port": 0,
        "mode": CorrectionMode.ABSOLUTE,
        "cycle_ms": 4,
        "sen_layout": SenLayout(sentype="ImFree", stop_tag="Stop", settled_tag="Settled"),
        "grating_joints": (1, 2, 3),
    }
    fields.update(overrides)
    return LoopSettings(**fields)
