"""Grating calibration on readings from the twin's scale model (the shipped error budget)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from control.grating_cal import (
    GratingCalibration,
    calibrate_grating,
    calibrations_from_json,
    calibrations_to_json,
    joint_angles_deg,
    load_calibrations,
    save_calibrations,
)

RESOLUTION_MM = 50e-6


def scale_counts(q_deg, radius_mm=350.0, ecc_mm=0.0, oval_mm=0.0, phase_e=0.4, phase_o=1.1, cte_ppm_K=0.0, dt_K=0.0):
    """s(q) = r (1 + cte dT) q + e sin(q - phi_e) + o sin(2q - phi_o); counts = floor(s / res)."""
    q = np.radians(np.asarray(q_deg, dtype=float))
    s = radius_mm * (1 + cte_ppm_K * 1e-6 * dt_K) * q + ecc_mm * np.sin(q - phase_e) + oval_mm * np.sin(2 * q - phase_o)
    return np.floor(s / RESOLUTION_MM)


def test_ideal_scale_gives_its_true_counts_per_degree() -> None:
    angles = -95.0 + np.arange(61)
    report = calibrate_grating(scale_counts(angles), start_deg=-95.0, joint=1)
    true_cpd = 350.0 * math.pi / 180 / RESOLUTION_MM
    assert report.calibration.counts_per_deg == pytest.approx(true_cpd, abs=0.05)
    assert report.counts_per_deg_mean_difference == pytest.approx(true_cpd, abs=1.0 / 60 + 1e-9)
    np.testing.assert_allclose(
        report.calibration.counts_to_deg(scale_counts([-90.0, -60.3])), [-90.0, -60.3], atol=2e-5
    )
    assert report.calibration.joint == 1 and report.calibration.n_steps == 60


def test_estimates_match_direct_formulas() -> None:
    angles = 12.0 + np.arange(61)
    counts = scale_counts(angles, ecc_mm=0.03, oval_mm=0.005)
    report = calibrate_grating(counts, start_deg=12.0)
    slope, intercept = np.polyfit(angles, counts, 1)
    assert report.counts_per_deg_least_squares == pytest.approx(slope, rel=1e-12)
    assert report.calibration.zero_counts == pytest.approx(intercept, rel=1e-9, abs=1e-3)
    assert report.counts_per_deg_mean_difference == pytest.approx((counts[-1] - counts[0]) / 60.0, rel=1e-14)
    np.testing.assert_allclose(report.residuals_counts, counts - (intercept + slope * angles), atol=1e-3)
    np.testing.assert_allclose(report.step_counts_per_deg, np.diff(counts), rtol=0)
    md = calibrate_grating(counts, start_deg=12.0, method="mean_difference").calibration
    assert md.counts_per_deg == report.counts_per_deg_mean_difference


def test_eccentricity_stays_in_the_residuals() -> None:
    angles = -100.0 + np.arange(61)
    counts = scale_counts(angles, ecc_mm=0.03, oval_mm=0.005)
    report = calibrate_grating(counts, start_deg=-100.0)
    bound_deg = math.degrees((0.03 + 0.005) / 350.0)  # largest arc error as an angle
    assert 1e-4 < report.calibration.residual_rms_deg < bound_deg
    # applying the calibration to its own readings reproduces the commanded angles up to
    # the residuals
    np.testing.assert_allclose(report.calibration.counts_to_deg(counts) - angles, report.residuals_deg, atol=1e-12)
    assert np.max(np.abs(report.residuals_deg)) < 2 * bound_deg


def test_temperature_correction_undoes_expansion() -> None:
    angles = -95.0 + np.arange(61)
    cal = calibrate_grating(scale_counts(angles), start_deg=-95.0, cte_ppm_K=10.1).calibration
    warm = scale_counts([-70.0], cte_ppm_K=10.1, dt_K=5.0)
    assert abs(cal.counts_to_deg(warm[0]) - -70.0) > 3e-3  # uncorrected: 50 ppm of 70 deg
    assert cal.counts_to_deg(warm[0], delta_temperature_K=5.0) == pytest.approx(-70.0, abs=2e-5)
    assert cal.deg_to_counts(cal.counts_to_deg(123456.0, 5.0), 5.0) == pytest.approx(123456.0)


def test_scalar_converter_equals_counts_to_deg_to_the_bit() -> None:
    angles = -95.0 + np.arange(61)
    cal = calibrate_grating(scale_counts(angles), start_deg=-95.0, cte_ppm_K=10.1).calibration
    rng = np.random.default_rng(4)
    for dt_K in (0.0, 5.0):
        convert = cal.scalar_converter(dt_K)
        for counts in rng.integers(-(2**25), 2**25, 200).tolist():
            assert convert(counts) == cal.counts_to_deg(counts, dt_K)


def test_refuses_bad_readings() -> None:
    with pytest.raises(ValueError, match="at least 2 readings"):
        calibrate_grating([5.0], start_deg=0.0)
    with pytest.raises(ValueError, match=r"readings_counts\[2\] is nan"):
        calibrate_grating([0.0, 1.0, np.nan], start_deg=0.0)
    with pytest.raises(ValueError, match="counts per degree is 0"):
        calibrate_grating([7.0, 7.0, 7.0], start_deg=0.0)
    with pytest.raises(ValueError, match="readings 1 -> 2"):
        calibrate_grating([0.0, 100.0, 50.0, 300.0], start_deg=0.0)


def test_calibration_file_round_trip(tmp_path) -> None:
    cals = [GratingCalibration(joint=j, counts_per_deg=1000.0 + j, zero_counts=5.0 * j, n_steps=60) for j in (3, 1, 2)]
    path = tmp_path / "gratings.json"
    save_calibrations(path, cals)
    doc = json.loads(path.read_text())
    assert doc["format_version"] == 2 and [entry["joint"] for entry in doc["joints"]] == [1, 2, 3]
    loaded = load_calibrations(path)
    assert sorted(loaded) == [1, 2, 3] and loaded[2] == cals[2]
    angles = joint_angles_deg(loaded, {1: 2007.0, 3: 3018.0})
    np.testing.assert_allclose(angles[[0, 2]], [2.0, 3003.0 / 1003.0])
    assert np.isnan(angles[1]) and np.all(np.isnan(angles[3:]))
    with pytest.raises(KeyError, match="joint 5"):
        joint_angles_deg(loaded, {5: 1.0})
    doc = json.loads(calibrations_to_json(cals))
    doc["format_version"] = 9
    with pytest.raises(ValueError, match=r"cal\.json: .*format_version 9 .*reads format_version 1 .*2 \(joint numbers"):
        calibrations_from_json(json.dumps(doc), source="cal.json")
    path.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match=f"{path}: .*format_version 9"):
        load_calibrations(path)
    doc["format_version"] = 2
    doc["joints"][0]["gain"] = 1
    with pytest.raises(ValueError, match=r"joints\[0\]: unknown keys \['gain'\]"):
        calibrations_from_json(json.dumps(doc))
    with pytest.raises(ValueError, match="duplicate joint"):
        calibrations_to_json([cals[0], cals[0]])
    with pytest.raises(ValueError, match="joint 0 is not a joint number"):
        calibrations_to_json([GratingCalibration(joint=0, counts_per_deg=1.0, zero_counts=0.0)])


#: A format_version 1 file as the gateway wrote it before joints were numbered from 1: "joint" 0 is A1.
VERSION_1_FILE = """{
  "format": "hilgw-grating-calibration",
  "format_version": 1,
  "joints": [
    {"joint": 0, "counts_per_deg": 122173.0, "zero_counts": 12.5, "method": "least_squares",
     "n_steps": 60, "step_deg": 1.0, "residual_rms_deg": 0.0001, "cte_ppm_K": 0.0},
    {"joint": 2, "counts_per_deg": -98000.0, "zero_counts": -3.0, "method": "mean_difference",
     "n_steps": 60, "step_deg": 1.0, "residual_rms_deg": 0.0002, "cte_ppm_K": 10.1}
  ]
}
"""


def test_a_version_1_file_is_read_with_its_zero_based_joints_as_joint_numbers(tmp_path) -> None:
    path = tmp_path / "old.json"
    path.write_text(VERSION_1_FILE)
    loaded = load_calibrations(path)
    assert sorted(loaded) == [1, 3]  # A1 and A3
    assert loaded[1].joint == 1 and loaded[1].counts_per_deg == 122173.0
    assert loaded[3].joint == 3 and loaded[3].method == "mean_difference" and loaded[3].cte_ppm_K == 10.1
    # written back, it is a version 2 file with the same joints
    save_calibrations(tmp_path / "new.json", loaded.values())
    assert load_calibrations(tmp_path / "new.json") == loaded
    assert json.loads((tmp_path / "new.json").read_text())["format_version"] == 2
    bad = json.loads(VERSION_1_FILE)
    bad["joints"][1]["joint"] = 6  # 0-based 6 would be a seventh joint
    with pytest.raises(ValueError, match=r"joints\[1\]: joint 6 is not one of format_version 1's 0-based"):
        calibrations_from_json(json.dumps(bad))


def test_calibrating_a_zero_based_joint_is_refused() -> None:
    with pytest.raises(ValueError, match="joints count from 1"):
        calibrate_grating([0.0, 100.0, 200.0], start_deg=0.0, joint=0)
