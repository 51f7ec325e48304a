"""udev rules and the nftables snippet: `nft -c` where nft exists, a structural reading always."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

from tests.support.paths import REPO_ROOT

DEPLOY = REPO_ROOT / "deploy"
RULES = DEPLOY / "udev" / "99-hil-gateway.rules"
NFT_FILE = DEPLOY / "nftables" / "hil-gateway.nft"
NFT = shutil.which("nft")

# The udev rule grammar: comma-separated KEY[{attr}] OP "value"; match keys use == or !=.
_PAIR = re.compile(r'\s*([A-Z_]+)(?:\{([^}]+)\})?\s*(==|!=|\+=|-=|:=|=)\s*"([^"]*)"\s*(?:,|$)')
MATCH_KEYS = {"ACTION", "SUBSYSTEM", "KERNEL", "KERNELS", "SUBSYSTEMS", "ATTR", "ATTRS", "ENV", "DRIVERS"}
ASSIGN_KEYS = {"GROUP", "MODE", "SYMLINK", "NAME", "ENV", "IMPORT", "TAG", "GOTO", "LABEL", "OWNER", "ATTR"}


def parse_rules(text: str) -> list[list[tuple[str, str | None, str, str]]]:
    rules = []
    for number, line in enumerate(text.splitlines(), 1):
        stripped = line.strip()
        if not stripped or stripped.startswith("#"):
            continue
        pairs, position = [], 0
        while position < len(stripped):
            match = _PAIR.match(stripped, position)
            assert match, f"line {number}: cannot parse at {stripped[position:]!r}"
            key, attribute, operator, value = match.groups()
            if operator in ("==", "!="):
                assert key in MATCH_KEYS, f"line {number}: {key} is not a match key"
            else:
                assert key in ASSIGN_KEYS, f"line {number}: {key} cannot be assigned"
            pairs.append((key, attribute, operator, value))
            position = match.end()
        rules.append(pairs)
    return rules


def _value(rule, key, attribute=None, operator="=="):
    return next((v for k, a, o, v in rule if k == key and a == attribute and o == operator), None)


def test_udev_rules_parse_and_name_the_e201():
    rules = parse_rules(RULES.read_text())
    e201 = [r for r in rules if _value(r, "ATTRS", "idVendor") == "0483"]
    assert len(e201) == 1
    rule = e201[0]
    assert _value(rule, "ATTRS", "idProduct") == "5740"
    assert _value(rule, "ATTRS", "product") == "E201 USB Encoder Interface"
    assert _value(rule, "GROUP", operator="=") == "hilgw" and _value(rule, "MODE", operator="=") == "0660"
    assert _value(rule, "SYMLINK", operator="+=") == "hilgw-e201-$env{ID_SERIAL_SHORT}"
    assert _value(rule, "ENV", "ID_MM_DEVICE_IGNORE", "=") == "1"
    # The per-joint names the example cell file uses exist as templates.
    links = {_value(r, "SYMLINK", operator="+=") for r in rules}
    assert {"hilgw-e201-a1", "hilgw-e201-a2", "hilgw-e201-a3"} <= links
    labels = [_value(r, "LABEL", operator="=") for r in rules]
    gotos = [_value(r, "GOTO", operator="=") for r in rules]
    assert set(filter(None, gotos)) <= set(filter(None, labels))


def test_udev_parser_rejects_a_broken_rule():
    with pytest.raises(AssertionError):
        parse_rules('SUBSYSTEM=="tty", ATTRS{idVendor}=0483')  # unquoted value
    with pytest.raises(AssertionError):
        parse_rules('GROUP=="hilgw"')  # GROUP is not a match key


def _defines(text: str) -> dict[str, str]:
    return dict(re.findall(r"^define\s+(\w+)\s*=\s*(.+?)\s*$", text, re.M))


def test_nft_snippet_structure():
    text = NFT_FILE.read_text()
    defines = _defines(text)
    assert defines["RSI_PORT"] == "59152" and defines["STATUS_PORT"] == "502" and defines["METRICS_PORT"] == "9810"
    assert {"ROBOT_NIC", "ROBOT_IP", "MGMT_NIC", "MGMT_NET"} <= set(defines)
    rules = [line.strip() for line in text.splitlines() if line.strip() and not line.strip().startswith("#")]
    accept_rsi = rules.index("iifname $ROBOT_NIC ip saddr $ROBOT_IP udp dport $RSI_PORT accept")
    drop_rsi = rules.index("udp dport $RSI_PORT counter drop")
    accept_mgmt = rules.index("iifname $MGMT_NIC ip saddr $MGMT_NET tcp dport { $STATUS_PORT, $METRICS_PORT } accept")
    drop_mgmt = rules.index("tcp dport { $STATUS_PORT, $METRICS_PORT } counter drop")
    assert accept_rsi < drop_rsi and accept_mgmt < drop_mgmt
    assert text.count("{") == text.count("}")


def test_nft_values_match_the_example_cell():
    from gateway.config import load_config

    config = load_config(DEPLOY / "examples" / "cell.toml")
    defines = _defines(NFT_FILE.read_text())
    assert int(defines["RSI_PORT"]) == config.rsi.port
    assert defines["ROBOT_IP"] == config.rsi.robot_ip
    assert int(defines["STATUS_PORT"]) == config.status.port
    assert int(defines["METRICS_PORT"]) == config.metrics.port


def _nft_check(path: Path) -> subprocess.CompletedProcess:
    return subprocess.run([NFT, "-c", "-f", str(path)], capture_output=True, text=True, timeout=30)


@pytest.mark.skipif(NFT is None, reason="nft not installed (apt-get install nftables to check the syntax)")
def test_nft_check_accepts_the_snippet(tmp_path):
    result = _nft_check(NFT_FILE)
    if result.returncode != 0 and "Operation not permitted" in result.stderr:
        pytest.skip("nft -c needs CAP_NET_ADMIN here")
    assert result.returncode == 0, result.stderr
    broken = tmp_path / "broken.nft"
    broken.write_text(NFT_FILE.read_text().replace("dport $RSI_PORT accept", "dport $RSI_PORTX accept"))
    result = _nft_check(broken)
    assert result.returncode != 0 and "RSI_PORTX" in result.stderr
