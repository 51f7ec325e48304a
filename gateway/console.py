"""Lines for the operator at the terminal: information on stdout, hidden by `hilgw -q`; debug
lines only with `hilgw -v`. Warnings and errors are not printed here: they go to stderr always.

The level is the `hilgw` logger's own (cli.main sets it from -v/-q); a process started by the
supervisor has it in HILGW_LOG_LEVEL. Unset (a module run directly, a test), information shows.
"""

from __future__ import annotations

import logging
import os

LOGGER_NAME = "hilgw"
LEVEL_VARIABLE = "HILGW_LOG_LEVEL"


def level() -> int:
    """The level lines must reach to be printed (logging.INFO unless -v or -q said otherwise)."""
    own = logging.getLogger(LOGGER_NAME).level
    if own != logging.NOTSET:
        return own
    named = logging.getLevelName(os.environ.get(LEVEL_VARIABLE, "INFO").upper())
    return named if isinstance(named, int) else logging.INFO


def info(message: str) -> None:
    """An information line on stdout (not with -q)."""
    if level() <= logging.INFO:
        print(message, flush=True)


def debug(message: str) -> None:
    """A debug line on stdout (only with -v)."""
    if level() <= logging.DEBUG:
        print(message, flush=True)
