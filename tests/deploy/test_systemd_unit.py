"""The hardened service unit: resource limits, no restart loop on a start-up error, a runtime
directory, and the exposure score of `systemd-analyze security --offline=yes`."""

from __future__ import annotations

import re
import shutil
import subprocess

import pytest

from tests.support.paths import REPO_ROOT
from tests.support.systemd_units import parse_unit

UNIT = REPO_ROOT / "deploy" / "systemd" / "hil-gateway.service"
SYSTEMD_ANALYZE = shutil.which("systemd-analyze")
#: systemd-analyze's 0-10 exposure scale; the unit scored 2.5 with systemd 252 (Debian 12).
#: Most of what is left is needed: the network, real-time scheduling, memory locking, serial
#: devices, /proc/net (the port owner is looked up there), capset in the syscall filter.
MAX_EXPOSURE = 3.0


def test_resource_limits_restart_policy_and_directories():
    service = parse_unit(UNIT.read_text())["Service"]
    assert service["RestartPreventExitStatus"] == ["2"]  # `hilgw run`: 2 = config / start-up error
    assert service["MemoryMax"] == ["2G"] and int(service["TasksMax"][0]) >= 64
    assert service["RuntimeDirectory"] == ["hil-gateway"] and service["StateDirectory"] == ["hil-gateway"]
    assert service["RuntimeDirectoryMode"] == ["0755"]
    assert "ProcSubset" not in service  # /proc/net/udp names the holder of a busy RSI port


@pytest.mark.skipif(SYSTEMD_ANALYZE is None, reason="systemd-analyze not installed (package systemd)")
def test_exposure_score_within_the_threshold(tmp_path):
    copy = tmp_path / UNIT.name
    copy.write_text(UNIT.read_text().replace("/opt/hil-gateway/venv/bin/hilgw", shutil.which("true") or "/bin/true"))
    result = subprocess.run(
        [
            SYSTEMD_ANALYZE,
            "security",
            "--offline=yes",
            f"--threshold={int(MAX_EXPOSURE * 10)}",
            "--no-pager",
            str(copy),
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    match = re.search(r"Overall exposure level for \S+: (\d+(?:\.\d+)?)", result.stdout + result.stderr)
    if match is None and "--offline" in result.stderr:
        pytest.skip(f"this systemd-analyze has no --offline: {result.stderr.strip()[:200]}")
    assert match, result.stdout + result.stderr
    assert float(match.group(1)) <= MAX_EXPOSURE, result.stdout
    assert result.returncode == 0, result.stdout + result.stderr  # --threshold: the tool agrees


@pytest.mark.skipif(SYSTEMD_ANALYZE is None, reason="systemd-analyze not installed (package systemd)")
def test_the_threshold_can_fail(tmp_path):
    # The same unit without its hardening scores far worse: the check above is not vacuous.
    text = "\n".join(
        line
        for line in UNIT.read_text().splitlines()
        if not line.startswith(
            (
                "Protect",
                "Restrict",
                "SystemCall",
                "Capability",
                "NoNewPrivileges",
                "Private",
                "DevicePolicy",
                "LockPersonality",
            )
        )
    )
    copy = tmp_path / UNIT.name
    copy.write_text(text.replace("/opt/hil-gateway/venv/bin/hilgw", shutil.which("true") or "/bin/true"))
    result = subprocess.run(
        [
            SYSTEMD_ANALYZE,
            "security",
            "--offline=yes",
            f"--threshold={int(MAX_EXPOSURE * 10)}",
            "--no-pager",
            str(copy),
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    match = re.search(r"Overall exposure level for \S+: (\d+(?:\.\d+)?)", result.stdout + result.stderr)
    if match is None:
        pytest.skip("no exposure score printed")
    assert float(match.group(1)) > MAX_EXPOSURE and result.returncode != 0
