"""LoopSettings from a cell file and the robot's own Ethernet config: corrections by axis name,
DEF_Delay for ABSOLUTE, the Stop channel, the applied-correction echo and the robot's Timeout."""

from __future__ import annotations

from pathlib import Path

import pytest

from drivers.options import ConfigError
from gateway.config import parse_config
from control.kinematics import kr210_r2700_extra_description
from gateway.loop.settings import loop_settings, safety_limits
from rsi.codec import SenBuilder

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
    assert caught.value.key == "rsi.ethernet_config" and "stop element <Stop>" in str(caught.value)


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
    # the KR210 R2700 extra's joint table (kr210.md)
    assert limits.joint_min_deg == (-185.0, -140.0, -120.0, -350.0, -125.0, -350.0)
    assert limits.joint_max_deg == (185.0, -5.0, 155.0, 350.0, 125.0, 350.0)
