"""The systemd units under deploy/systemd: their content, and `systemd-analyze verify` where present."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

from tests.support.paths import REPO_ROOT
from tests.support.systemd_units import parse_unit

SYSTEMD_DIR = REPO_ROOT / "deploy" / "systemd"
UNITS = ("hil-gateway.service", "hil-gateway-can0.service", "hil-gateway-vcan0.service")
SYSTEMD_ANALYZE = shutil.which("systemd-analyze")


def test_no_trailing_comments_on_value_lines():
    # systemd takes "2s # comment" as the value and rejects it (silently ignoring the setting).
    for name in UNITS:
        for number, line in enumerate((SYSTEMD_DIR / name).read_text().splitlines(), 1):
            if "=" in line and not line.lstrip().startswith(("#", ";")):
                assert not re.search(r"\s#", line), f"{name}:{number}: trailing comment: {line!r}"


def test_main_unit_has_the_required_settings():
    unit = parse_unit((SYSTEMD_DIR / "hil-gateway.service").read_text())
    service = unit["Service"]
    assert service["Type"] == ["notify"]
    assert service["NotifyAccess"] == ["main"]
    assert service["WatchdogSec"] == ["2s"]
    assert service["LimitMEMLOCK"] == ["infinity"]
    assert int(service["LimitRTPRIO"][0]) >= 80  # the example cell asks for priority 80
    assert set(service["AmbientCapabilities"][0].split()) == {"CAP_SYS_NICE", "CAP_IPC_LOCK", "CAP_NET_BIND_SERVICE"}
    assert set(service["CapabilityBoundingSet"][0].split()) == {"CAP_SYS_NICE", "CAP_IPC_LOCK", "CAP_NET_BIND_SERVICE"}
    assert service["RestrictRealtime"] == ["no"]
    assert service["ProtectSystem"] == ["strict"]
    assert service["ReadWritePaths"] == ["/var/lib/hil-gateway"]
    assert set(service["RestrictAddressFamilies"][0].split()) == {
        "AF_UNIX",
        "AF_INET",
        "AF_INET6",
        "AF_NETLINK",
        "AF_CAN",
    }
    assert service["Restart"] == ["on-failure"]
    assert service["ExecStart"] == ["/opt/hil-gateway/venv/bin/hilgw run --config /etc/hil-gateway/cell.toml"]
    assert "CPUAffinity" in service and service["NoNewPrivileges"] == ["yes"]
    assert int(unit["Unit"]["StartLimitBurst"][0]) > 1 and "StartLimitIntervalSec" in unit["Unit"]


def test_can0_unit_sets_the_bit_rate():
    unit = parse_unit((SYSTEMD_DIR / "hil-gateway-can0.service").read_text())
    starts = unit["Service"]["ExecStart"]
    assert any("type can bitrate ${CAN_BITRATE}" in s for s in starts)
    assert "CAN_BITRATE=500000" in unit["Service"]["Environment"]
    assert starts[-1].endswith("can0 up")


def _verify(tmp_path: Path, name: str, text: str) -> subprocess.CompletedProcess:
    path = tmp_path / name
    path.write_text(text)
    return subprocess.run(
        [SYSTEMD_ANALYZE, "verify", "--man=no", str(path)], capture_output=True, text=True, timeout=30
    )


def _own_errors(result: subprocess.CompletedProcess, name: str) -> list[str]:
    # On a machine not booted with systemd, verify also prints noise about the manager and
    # other units; only lines about this unit's own file count.
    return [line for line in (result.stdout + result.stderr).splitlines() if name in line]


def _runnable_copy(name: str) -> str:
    text = (SYSTEMD_DIR / name).read_text()
    # verify checks that ExecStart= exists; the product is not installed at /opt here.
    return text.replace("/opt/hil-gateway/venv/bin/hilgw", shutil.which("true") or "/bin/true")


@pytest.mark.skipif(SYSTEMD_ANALYZE is None, reason="systemd-analyze not installed")
@pytest.mark.parametrize("name", UNITS)
def test_systemd_analyze_verify(tmp_path, name):
    result = _verify(tmp_path, name, _runnable_copy(name))
    assert result.returncode == 0, result.stderr
    assert _own_errors(result, name) == []


@pytest.mark.skipif(SYSTEMD_ANALYZE is None, reason="systemd-analyze not installed")
def test_verify_would_catch_a_trailing_comment(tmp_path):
    # Proves the check above can fail: the classic mistake is reported against the unit's line.
    broken = _runnable_copy("hil-gateway.service").replace("WatchdogSec=2s", "WatchdogSec=2s # two seconds")
    result = _verify(tmp_path, "hil-gateway.service", broken)
    assert any("WatchdogSec" in line or "sec value" in line for line in _own_errors(result, "hil-gateway.service"))
