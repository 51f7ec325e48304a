"""Files that matter are replaced atomically: a write that fails at any step leaves the old
file as it was and no temporary file behind (models, calibrations, campaign files)."""

from __future__ import annotations

import os
import stat

import numpy as np
import pytest

from control import atomic_file
from control.atomic_file import write_bytes_atomic, write_text_atomic
from control.grating_cal import GratingCalibration, load_calibrations, save_calibrations
from control.kriging import Kriging
from campaign.files import PlanTable, read_plan_csv, write_krl_points, write_plan_csv, write_tracker_csv


def _power_cut(*args, **kwargs):
    raise OSError("power cut")


def _names(directory):
    return sorted(p.name for p in directory.iterdir())


def test_write_replaces_content_and_keeps_the_usual_mode(tmp_path):
    path = tmp_path / "file.txt"
    write_text_atomic(path, "one\r\n")
    write_text_atomic(path, "two\n")
    assert path.read_bytes() == b"two\n" and _names(tmp_path) == ["file.txt"]
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~umask
    write_bytes_atomic(path, b"\x00\x01", mode=0o600)
    assert path.read_bytes() == b"\x00\x01" and stat.S_IMODE(path.stat().st_mode) == 0o600 & ~umask


@pytest.mark.parametrize("step", ["replace", "fsync", "write"])
def test_a_failure_at_any_step_leaves_the_old_file_and_no_temp(tmp_path, monkeypatch, step):
    path = tmp_path / "model.npz"
    path.write_bytes(b"old content")
    if step == "write":
        data = object()  # not bytes: the write itself raises (TypeError), after the temp file exists
        expected = TypeError
    else:
        monkeypatch.setattr(atomic_file.os, step, _power_cut)
        data, expected = b"new content", OSError
    with pytest.raises(expected):
        write_bytes_atomic(path, data)  # type: ignore[arg-type]
    assert path.read_bytes() == b"old content" and _names(tmp_path) == ["model.npz"]


def _kriging() -> Kriging:
    rng = np.random.default_rng(3)
    x = rng.uniform(-1, 1, (12, 2))
    y = np.column_stack([np.sin(x[:, 0]) + x[:, 1], np.cos(x[:, 1])])
    return Kriging(regression="constant", n_starts=1).fit(x, y, theta=[1.0, 1.0])


def _plan() -> PlanTable:
    return PlanTable(("R001",), np.zeros((1, 6)), np.zeros((1, 3)), np.zeros((1, 3)), ("samples",), ("random",), {})


SAVES = {
    "kriging model": lambda path: _kriging().save(path),
    "grating calibration": lambda path: save_calibrations(path, [GratingCalibration(1, 1000.0, 5.0)]),
    "plan csv": lambda path: write_plan_csv(path, _plan()),
    "krl points": lambda path: write_krl_points(path, ["R001"], np.zeros((1, 6))),
    "tracker csv": lambda path: write_tracker_csv(path, ["R001"], np.zeros((1, 3))),
}


@pytest.mark.parametrize("what", sorted(SAVES))
def test_project_files_are_written_atomically(tmp_path, monkeypatch, what):
    path = tmp_path / "file"
    SAVES[what](path)  # a good first version
    good = path.read_bytes()
    monkeypatch.setattr(atomic_file.os, "replace", _power_cut)
    with pytest.raises(OSError, match="power cut"):
        SAVES[what](path)
    assert path.read_bytes() == good and _names(tmp_path) == ["file"]


def test_saved_files_still_load(tmp_path):
    model = _kriging()
    model.save(tmp_path / "model.npz")
    assert np.allclose(Kriging.load(tmp_path / "model.npz").predict([[0.1, 0.2]]), model.predict([[0.1, 0.2]]))
    save_calibrations(tmp_path / "cal.json", [GratingCalibration(2, 1000.0, 5.0)])
    assert load_calibrations(tmp_path / "cal.json")[2].counts_per_deg == 1000.0
    write_plan_csv(tmp_path / "plan.csv", _plan())
    assert read_plan_csv(tmp_path / "plan.csv").names == ("R001",)
    write_krl_points(tmp_path / "points.dat", ["R001"], np.zeros((1, 6)))
    assert b"\r\n" in (tmp_path / "points.dat").read_bytes() and b"\r\r" not in (tmp_path / "points.dat").read_bytes()
