"""LoopSettings from a cell file and the robot's own Ethernet config: corrections by axis name,
DEF_Delay for ABSOLUTE, the Stop channel, the applied-correction echo and the robot's Timeout."""

from __future__ import annotations

import math
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest

from drivers.options import ConfigError
from gateway.config import DEFAULT_ROBOT_MODEL, parse_config
from control.robot_description import (
    ROBOT_MODELS,
    description_to_urdf,
    joint_limits_deg,
    kr210_r2700_extra_description,
)
from gateway.loop.robot_model import robot_description
from gateway.loop.settings import loop_settings, safety_limits
from rsi.sen_reply import SenBuilder
from tests.support.paths import REPO_ROOT

SEND_DEFAULT = ("DEF_RIst", "DEF_AIPos", "DEF_ASPos", "DEF_Delay")


def ethernet_xml(
    send: tuple[str, ...] = SEND_DEFAULT,
    axes: tuple[str, ...] = ("A1", "A2", "A3", "A4", "A5", "A6"),
    user_send: str = "",
    holdon: int = 1,
    stop: bool = True,
) -> str:
    send_xml = "".join(
        f'<ELEMENT TAG="{tag}" TYPE="{"LONG" if tag == "DEF_Delay" else "DOUBLE"}" INDX="INTERNAL"/>' for tag in send
    )
    receive = "".join(
        f'<ELEMENT TAG="AKorr.{axis}" TYPE="DOUBLE" INDX="{i}" HOLDON="{holdon}"/>' for i, axis in enumerate(axes, 1)
    )
    if stop:
        receive += '<ELEMENT TAG="Stop" TYPE="BOOL" INDX="20" HOLDON="1"/>'
    return (
        "<ROOT><CONFIG><IP_NUMBER>10.0.0.1</IP_NUMBER><PORT>59152</PORT><SENTYPE>ImFree</SENTYPE>"
        f"<ONLYSEND>FALSE</ONLYSEND></CONFIG><SEND><ELEMENTS>{send_xml}{user_send}</ELEMENTS></SEND>"
        f"<RECEIVE><ELEMENTS>{receive}</ELEMENTS></RECEIVE></ROOT>"
    )


def cell(tmp_path: Path, xml: str | None, rsi: dict | None = None, control_mode: str = "feedback"):
    rsi_table = {"robot_ip": "10.0.0.2", "settled_tag": "", **(rsi or {})}
    if xml is not None:
        (tmp_path / "robot.xml").write_text(xml)
        rsi_table["ethernet_config"] = "robot.xml"
    return parse_config({"rsi": rsi_table, "control": {"mode": control_mode}}, source=tmp_path / "cell.toml")


def test_a_shuffled_receive_list_fills_each_axis_by_name(tmp_path: Path) -> None:
    settings = loop_settings(cell(tmp_path, ethernet_xml(axes=("A3", "A2", "A1", "A6", "A5", "A4"))))
    builder = SenBuilder(settings.sen_layout)
    assert builder.corrected_joints == (3, 2, 1, 6, 5, 4)
    assert b'A3="0.300000" A2="0.200000" A1="0.100000"' in builder.build_axes((0.1, 0.2, 0.3, 0.4, 0.5, 0.6), "1")
    subset = loop_settings(cell(tmp_path, ethernet_xml(axes=("A1", "A2", "A3"))))
    assert SenBuilder(subset.sen_layout).corrected_joints == (1, 2, 3)


def test_absolute_corrections_need_def_delay(tmp_path: Path) -> None:
    no_delay = ethernet_xml(send=("DEF_RIst", "DEF_AIPos", "DEF_ASPos"))
    with pytest.raises(ConfigError) as caught:
        loop_settings(cell(tmp_path, no_delay))
    assert caught.value.key == "rsi.ethernet_config" and "DEF_Delay" in str(caught.value)
    # Reading and tracing only (no corrections), or RELATIVE mode: allowed; the loop is told.
    assert loop_settings(cell(tmp_path, no_delay, control_mode="none")).delay_in_rob is False
    relative = loop_settings(
        cell(tmp_path, ethernet_xml(send=("DEF_AIPos", "DEF_ASPos"), holdon=0), rsi={"mode": "relative"})
    )
    assert relative.delay_in_rob is False
    assert loop_settings(cell(tmp_path, ethernet_xml())).delay_in_rob is True
    assert loop_settings(cell(tmp_path, None)).delay_in_rob is True  # no file: nothing to check


def test_stop_on_fault_needs_the_stop_channel_of_the_robots_file(tmp_path: Path) -> None:
    assert loop_settings(cell(tmp_path, ethernet_xml(), rsi={"stop_on_fault": True})).stop_on_fault
    with pytest.raises(ConfigError) as caught:
        loop_settings(cell(tmp_path, ethernet_xml(stop=False), rsi={"stop_on_fault": True}))
    # The cell's default stop_tag gives way to a file without the channel; stop_on_fault then has none.
    assert caught.value.key == "rsi.stop_on_fault" and "Stop text channel" in str(caught.value)


def test_timeout_packets_becomes_the_session_timeout(tmp_path: Path) -> None:
    assert loop_settings(cell(tmp_path, ethernet_xml(), rsi={"timeout_packets": 37})).session_timeout_cycles == 37


CORR_ACT = "".join(f'<ELEMENT TAG="CorrAct.A{i}" TYPE="DOUBLE" INDX="{6 + i}"/>' for i in range(1, 7))


def test_applied_correction_element_auto_explicit_and_refused(tmp_path: Path) -> None:
    assert loop_settings(cell(tmp_path, ethernet_xml(user_send=CORR_ACT))).applied_correction_element == "CorrAct"
    assert loop_settings(cell(tmp_path, ethernet_xml())).applied_correction_element is None
    assert loop_settings(cell(tmp_path, None)).applied_correction_element is None
    assert (
        loop_settings(cell(tmp_path, None, rsi={"applied_correction_element": "AxCorr"})).applied_correction_element
        == "AxCorr"
    )
    renamed = CORR_ACT.replace("CorrAct", "AxCorr")
    assert (
        loop_settings(
            cell(tmp_path, ethernet_xml(user_send=renamed), rsi={"applied_correction_element": "AxCorr"})
        ).applied_correction_element
        == "AxCorr"
    )
    with pytest.raises(ConfigError) as caught:
        loop_settings(cell(tmp_path, ethernet_xml(), rsi={"applied_correction_element": "AxCorr"}))
    assert caught.value.key == "rsi.applied_correction_element"
    bad = CORR_ACT.replace('TAG="CorrAct.A6"', 'TAG="CorrAct.X"')
    with pytest.raises(ConfigError, match="CorrAct.X must be CorrAct.A1"):
        loop_settings(cell(tmp_path, ethernet_xml(user_send=bad)))


def test_safety_joint_limits_come_from_the_cells_robot_model(tmp_path: Path) -> None:
    limits = safety_limits(cell(tmp_path, None))
    robot = kr210_r2700_extra_description()
    assert limits.joint_min_deg == tuple(j.lower_deg for j in robot.joints)
    assert limits.joint_max_deg == tuple(j.upper_deg for j in robot.joints)
    assert cell(tmp_path, None).robot.model == DEFAULT_ROBOT_MODEL == "kr210_r2700_extra"  # the default [robot]
    assert ROBOT_MODELS[DEFAULT_ROBOT_MODEL] is kr210_r2700_extra_description


def robot_cell(tmp_path: Path, robot: dict, urdf_text: str | None = None):
    if urdf_text is not None:
        (tmp_path / "robot.urdf").write_text(urdf_text)
    document = {"rsi": {"robot_ip": "10.0.0.2", "settled_tag": ""}, "control": {"mode": "feedback"}, "robot": robot}
    return parse_config(document, source=tmp_path / "cell.toml")


def test_a_cell_with_a_urdf_takes_its_joint_limits_and_geometry(tmp_path: Path) -> None:
    kr210 = kr210_r2700_extra_description()
    narrower = (replace(kr210.joints[0], lower_deg=-170.0, upper_deg=160.0),) + kr210.joints[1:]
    urdf = description_to_urdf(replace(kr210, joints=narrower, name="narrow KR210"))
    config = robot_cell(tmp_path, {"urdf": "robot.urdf"}, urdf)
    limits = safety_limits(config)
    assert limits.joint_min_deg[0] == pytest.approx(-170.0) and limits.joint_max_deg[0] == pytest.approx(160.0)
    assert limits.joint_min_deg[1:] == pytest.approx(joint_limits_deg(kr210)[0][1:])
    description = robot_description(config)
    assert description.name == "narrow KR210"
    assert description.joints[0].origin_xyz_mm == pytest.approx(kr210.joints[0].origin_xyz_mm)


@pytest.mark.parametrize(
    "robot, urdf_joints, key, fragment",
    [
        ({"model": "kr1000"}, None, "robot.model", "one of kr210_r2700_extra"),
        ({"model": "kr210_r2700_extra", "urdf": "robot.urdf"}, 6, "robot.model", "no model next to robot.urdf"),
        ({"tip_link": "flange"}, None, "robot.tip_link", "no tip_link without robot.urdf"),
        ({"urdf": "robot.urdf", "tip_link": " "}, 6, "robot.tip_link", "URDF link of the flange"),
        ({"urdf": "missing.urdf"}, None, "robot.urdf", "a readable URDF"),
        ({"urdf": "robot.urdf", "tip_link": "wrist"}, 6, "robot.urdf", "'wrist' is not the child of any URDF joint"),
        ({"urdf": "robot.urdf"}, 5, "robot.urdf", "6 revolute joints (A1..A6) up to 'tool0'; the chain has 5"),
        ({"urdf": "robot.urdf"}, "unbounded", "robot.urdf", "finite <limit>"),
        ({"robot": "kr210"}, None, "robot.robot", "no such key"),
    ],
)
def test_robot_errors_name_the_key(tmp_path: Path, robot: dict, urdf_joints, key: str, fragment: str) -> None:
    kr210 = kr210_r2700_extra_description()
    urdf_text = None
    if urdf_joints == "unbounded":
        joints = kr210.joints[:5] + (replace(kr210.joints[5], lower_deg=-math.inf, upper_deg=math.inf),)
        urdf_text = description_to_urdf(replace(kr210, joints=joints))
    elif urdf_joints is not None:
        urdf_text = description_to_urdf(replace(kr210, joints=kr210.joints[:urdf_joints]))
    with pytest.raises(ConfigError) as caught:
        safety_limits(robot_cell(tmp_path, robot, urdf_text))
    assert caught.value.key == key and fragment in str(caught.value)


def test_safety_limits_and_the_cell_file_need_no_pinocchio() -> None:
    """The safety stage and the robot's limits are light: only the compensator's kinematics loads Pinocchio."""
    example = REPO_ROOT / "deploy" / "examples" / "cell.toml"
    code = (
        "import sys\nimport gateway.loop.safety\nfrom gateway.config import load_config\n"
        f"load_config({str(example)!r})\nprint('numpy' in sys.modules, 'pinocchio' in sys.modules)\n"
        "import gateway.loop.settings\nprint('pinocchio' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["False", "False", "False"]


def test_a_feedback_cell_starts_without_pinocchio(tmp_path: Path) -> None:
    """`hilgw run` in mode feedback imports no kinematics: only the error map (Kriging modes) needs it."""
    example = REPO_ROOT / "deploy" / "examples" / "cell.toml"
    text = example.read_text()
    cell = tmp_path / "cell.toml"
    assert 'mode = "feedback" ' in text  # the shipped example runs feedback until a model is fitted
    cell.write_text(text)
    code = (
        "import sys\nimport gateway.ops.supervisor\nfrom gateway.config import load_config\n"
        "from gateway.loop.control_setup import build_compensator\n"
        f"build_compensator(load_config({str(cell)!r}))\nprint('pinocchio' in sys.modules)"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert result.stdout.split() == ["False"]
