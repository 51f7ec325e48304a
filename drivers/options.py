"""Declarative option specs for drivers and configuration sections, and the error they raise.

One mechanism validates both `open_encoder(mapping)` and the TOML cell file, so every error
names the key, the value and what was expected, the same way everywhere.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Mapping

REQUIRED: Any = object()


class ConfigError(ValueError):
    """A configuration value is missing or wrong. The message names key, value and expectation."""

    def __init__(self, key: str, value: object, expected: str) -> None:
        self.key = key
        self.value = value
        self.expected = expected
        shown = "(missing)" if value is REQUIRED or value is None else repr(value)
        super().__init__(f"{key} = {shown}: expected {expected}")


@dataclass(frozen=True)
class Option:
    """One key: its type(s), default (REQUIRED if none), description, and an optional check.

    `check(value)` returns None when the value is fine, else the expectation text.
    """

    kind: type | tuple[type, ...]
    default: Any = REQUIRED
    help: str = ""
    check: Callable[[Any], str | None] | None = None
    choices: tuple[Any, ...] | None = None

    def expected(self) -> str:
        if self.choices:
            return "one of " + ", ".join(repr(c) for c in self.choices)
        kinds = self.kind if isinstance(self.kind, tuple) else (self.kind,)
        text = " or ".join(_KIND_NAMES.get(k, k.__name__) for k in kinds)
        return f"{text} ({self.help})" if self.help else text


_KIND_NAMES = {int: "an integer", float: "a number", str: "a string", bool: "true/false", list: "a list"}


def in_range(low: float, high: float) -> Callable[[Any], str | None]:
    def check(value: Any) -> str | None:
        return None if low <= value <= high else f"a value in {low}..{high}"

    return check


def positive(value: Any) -> str | None:
    return None if value > 0 else "a value > 0"


def non_negative(value: Any) -> str | None:
    return None if value >= 0 else "a value >= 0"


def _coerce(key: str, option: Option, value: Any) -> Any:
    kinds = option.kind if isinstance(option.kind, tuple) else (option.kind,)
    # TOML integers are fine where a float is expected; bools are never numbers.
    if isinstance(value, bool) and bool not in kinds:
        raise ConfigError(key, value, option.expected())
    if float in kinds and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if not isinstance(value, kinds):
        raise ConfigError(key, value, option.expected())
    if option.choices is not None and value not in option.choices:
        raise ConfigError(key, value, option.expected())
    if option.check is not None:
        problem = option.check(value)
        if problem:
            raise ConfigError(key, value, problem)
    return value


def parse_options(
    where: str, spec: Mapping[str, Option], values: Mapping[str, Any], *, allow_unknown: bool = False
) -> dict[str, Any]:
    """Validate `values` against `spec`; returns a dict with every key of the spec filled in."""
    if not isinstance(values, Mapping):
        raise ConfigError(where, values, "a table of keys")
    prefix = f"{where}." if where else ""
    if not allow_unknown:
        for key in values:
            if key not in spec:
                raise ConfigError(f"{prefix}{key}", values[key], "no such key; known: " + ", ".join(sorted(spec)))
    result: dict[str, Any] = {}
    for key, option in spec.items():
        if key in values:
            result[key] = _coerce(f"{prefix}{key}", option, values[key])
        elif option.default is REQUIRED:
            raise ConfigError(f"{prefix}{key}", REQUIRED, option.expected())
        else:
            result[key] = option.default
    return result
