"""The error-budget loader: the shipped file, and clear errors for bad files."""

from __future__ import annotations

import re
import tomllib

import numpy as np
import pytest

from sim_devices.budget import SHIPPED_BUDGET_PATH, BudgetError, load_budget, parse_budget

SHIPPED_TEXT = SHIPPED_BUDGET_PATH.read_text(encoding="utf-8")


def _edit(pattern: str, replacement: str) -> str:
    text, count = re.subn(pattern, replacement, SHIPPED_TEXT, count=1, flags=re.MULTILINE)
    assert count == 1, pattern
    return text


def test_shipped_budget_loads_with_its_values() -> None:
    budget = load_budget()
    assert budget.seed == 3 and budget.meta.name == "shipped"
    assert budget.protocol.box_size_mm == (500.0, 1000.0, 800.0)
    assert budget.protocol.n_samples == 200 and budget.protocol.n_validation == 100
    assert budget.kriging.trend == "linear" and budget.kriging.theta_bounds == (1e-3, 1e2)
    assert budget.compliance.stiffness_Nm_rad[1] == 5e6
    assert budget.compliance.load_corrected_mastering is True
    np.testing.assert_allclose(budget.backlash.lost_motion_deg[:2], [0.5 / 60, 1.0 / 60])
    assert budget.transmission.cycles_per_rev[5] == (2.0, 37.0)
    assert budget.gratings.calib_steps == 60 and budget.gratings.resolution_nm == 50.0


def test_shipped_copy_matches_the_shared_reference_values() -> None:
    # The package ships its own copy; every key of it is read (no key left over).
    data = tomllib.loads(SHIPPED_TEXT)
    budget = load_budget()
    for section, table in data.items():
        for key, value in table.items():
            got = getattr(getattr(budget, section), key)
            if isinstance(value, list):
                np.testing.assert_allclose(np.asarray(got, float), np.asarray(value, float))
            else:
                assert got == value, (section, key)


def test_seed_override_and_streams_are_repeatable() -> None:
    a = load_budget(seed=11)
    b = parse_budget(SHIPPED_TEXT, seed=11)
    assert a.seed == 11
    assert a.rng("geometry").normal(size=4).tolist() == b.rng("geometry").normal(size=4).tolist()
    assert a.rng("geometry").normal() != a.rng("backlash").normal()
    assert load_budget().rng("geometry").normal() != a.rng("geometry").normal()


def test_unknown_key_names_section_and_key() -> None:
    text = _edit(r"^sigma_mm = 0.010", "sigma_mm = 0.010\nsigma_um = 10.0")
    with pytest.raises(BudgetError, match=r"\[tracker\] unknown key\(s\) sigma_um"):
        parse_budget(text)


def test_unknown_section_and_missing_key() -> None:
    with pytest.raises(BudgetError, match=r"unknown section\(s\) \[extra\]"):
        parse_budget(SHIPPED_TEXT + "\n[extra]\nx = 1\n")
    text = _edit(r"^n_starts = 30.*$", "")
    with pytest.raises(BudgetError, match=r"\[kriging\] missing key\(s\) n_starts"):
        parse_budget(text)


def test_wrong_type_is_named() -> None:
    text = _edit(r"^n_samples = 200", 'n_samples = "200"')
    with pytest.raises(BudgetError, match=r"\[protocol\] n_samples: expected an integer, got '200'"):
        parse_budget(text)
    text = _edit(r"^load_corrected_mastering = true", "load_corrected_mastering = 1")
    with pytest.raises(BudgetError, match=r"\[compliance\] load_corrected_mastering: expected true or false"):
        parse_budget(text)


def test_wrong_list_length_is_named() -> None:
    text = _edit(r"^zero_sigma_deg = \[[^\]]*\]", "zero_sigma_deg = [0.01, 0.01, 0.01]")
    with pytest.raises(BudgetError, match=r"\[geometry\] zero_sigma_deg: expected a list of 6 numbers, got 3"):
        parse_budget(text)
    text = _edit(r"^cycles_per_rev = .*$", "cycles_per_rev = [[2.0], [2.0], [2.0], [2.0], [2.0], [2.0]]")
    with pytest.raises(BudgetError, match=r"\[transmission\] amp_deg and cycles_per_rev must have the same shape"):
        parse_budget(text)


def test_out_of_range_and_bad_choice() -> None:
    text = _edit(r"^a2_balancer_fraction = 0.8", "a2_balancer_fraction = 1.5")
    with pytest.raises(BudgetError, match=r"\[compliance\] a2_balancer_fraction: expected a value <= 1"):
        parse_budget(text)
    text = _edit(r'^trend = "linear"', 'trend = "cubic"')
    with pytest.raises(BudgetError, match=r"\[kriging\] trend: 'cubic' is not one of"):
        parse_budget(text)
