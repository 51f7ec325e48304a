"""The robot-side KRL skeleton: well-formed blocks, declared data, and agreement with the RSI XML."""

from __future__ import annotations

import re

from control.joints import JOINT_NUMBERS, axis_name
from control.robot_description import KR210_HOME_DEG, kr210_joint_limits_deg
from gateway.config import load_config
from rsi.ethernet_config import load_ethernet_config
from tests.support.paths import REPO_ROOT

KRL = REPO_ROOT / "deploy" / "krl"
SRC = (KRL / "hilgw_points.src").read_text()
DAT = (KRL / "hilgw_points.dat").read_text()


def _code_lines(text: str) -> list[str]:
    lines = []
    for line in text.splitlines():
        code = line.split(";", 1)[0].strip()
        if code and not code.startswith("&"):
            lines.append(code)
    return lines


def test_src_blocks_are_balanced():
    pairs = {"DEF": "END", "DEFFCT": "ENDFCT", "IF": "ENDIF", "FOR": "ENDFOR", "WHILE": "ENDWHILE"}
    stack: list[str] = []
    for line in _code_lines(SRC):
        word = line.split()[0].split("(")[0].upper()
        if word in pairs:
            stack.append(word)
        elif word in pairs.values():
            assert stack and pairs[stack.pop()] == word, f"unbalanced {word} at {line!r}"
    assert stack == []


def _dat_declarations() -> dict[str, str]:
    return {name: kind for kind, name in re.findall(r"^DECL\s+(\w+)\s+(\w+)", DAT, re.M)}


def test_every_hgw_variable_the_program_uses_is_declared_in_the_dat():
    declared = set(_dat_declarations())
    used = set(re.findall(r"\bHGW_\w+", "\n".join(_code_lines(SRC))))
    assert used - declared == set()


def test_point_list_is_complete_and_numeric():
    count = int(re.search(r"^DECL INT HGW_N_POINTS=(\d+)", DAT, re.M).group(1))
    size = int(re.search(r"^DECL AXIS HGW_PT\[(\d+)\]", DAT, re.M).group(1))
    points = {int(i): body for i, body in re.findall(r"^HGW_PT\[(\d+)\]=\{([^}]*)\}", DAT, re.M)}
    assert 1 <= count <= size == 50
    assert set(range(1, count + 1)) <= set(points)
    for index, body in points.items():
        axes = dict(item.split() for item in body.split(","))
        assert sorted(axes) == ["A1", "A2", "A3", "A4", "A5", "A6"], index
        lower, upper = kr210_joint_limits_deg()
        assert all(low <= float(axes[axis_name(j)]) <= high for j, low, high in zip(JOINT_NUMBERS, lower, upper)), index
    assert points[1] == ",".join(f"{axis_name(j)} {home}" for j, home in zip(JOINT_NUMBERS, KR210_HOME_DEG))


def test_program_mode_matches_the_xml_and_the_example_cell():
    ethernet = load_ethernet_config(KRL / "RSI_EthernetConfig.xml")
    cell = load_config(KRL.parent / "examples" / "cell.toml")
    assert "RSI_ON(#ABSOLUTE, #IPO_FAST)" in SRC
    assert cell.rsi.mode == "absolute" and cell.rsi.cycle_ms == 4
    assert set(ethernet.holdon("AKorr").values()) == {True}
    channels = {element.tag: element.index for element in ethernet.receive}
    # The README's wiring table: AKorr 1..6, Stop 7, Settled 8.
    assert [channels[f"AKorr.A{i}"] for i in range(1, 7)] == [1, 2, 3, 4, 5, 6]
    assert channels["Stop"] == 7 and channels["Settled"] == 8
    readme = (KRL / "README.md").read_text()
    assert "`Stop` 7, `Settled` 8" in readme and "Timeout `100`" in readme
    assert cell.rsi.timeout_packets == 100
