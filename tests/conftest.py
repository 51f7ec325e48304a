"""Shared pytest configuration: the one rule that marks tests slow without a decorator."""

from __future__ import annotations

import pytest
from hypothesis import is_hypothesis_test

#: A property test drawing this many examples or more is a long property run: `slow`, so
#: `make test-quick` leaves it out (`make test` runs it with all its examples).
LONG_PROPERTY_RUN_EXAMPLES = 150


@pytest.hookimpl(tryfirst=True)  # before `-m "not slow"` deselects by marker
def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        test = getattr(item, "obj", None)
        if test is None or not is_hypothesis_test(test):
            continue
        settings = getattr(test, "_hypothesis_internal_use_settings", None)  # what @settings gave
        if settings is not None and settings.max_examples >= LONG_PROPERTY_RUN_EXAMPLES:
            item.add_marker(pytest.mark.slow)
