"""The cell-file checks `hilgw run` makes before anything starts, in one place.

`hilgw config check`, the supervisor and the loop process all go through `check_cell_for_run`,
so a file that `config check` passes is one `run` accepts: the robot's Ethernet config and
reply layout, the robot model and its joint limits, the grating calibration, and the Kriging
model against the mode and the grating joints. Each failure is a ConfigError naming the key.
"""

from __future__ import annotations

from gateway.config import CellConfig
from gateway.loop.control_setup import angle_converters, build_compensator
from gateway.loop.cycle import LoopSettings
from gateway.loop.settings import loop_settings, safety_limits


def check_cell_for_run(config: CellConfig) -> LoopSettings:
    """Everything `hilgw run` derives from the cell file, built once and thrown away but the settings."""
    settings = loop_settings(config)
    safety_limits(config)
    angle_converters(config)
    build_compensator(config)
    return settings
