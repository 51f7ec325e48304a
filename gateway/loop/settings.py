"""LoopSettings from the cell file, checked against the robot's own RSI_EthernetConfig.xml.

Reading the file the robot loads keeps both ends consistent: SENTYPE, port, the correction
element (joint corrections only, filled by axis name), its HOLDON against the mode, the
Stop/Settled channels, DEF_Delay for ABSOLUTE mode and the applied-correction echo.
"""

from __future__ import annotations

from drivers.options import ConfigError
from gateway.config import CellConfig
from rsi.ethernet_config import EthernetConfig, EthernetConfigError, EthernetConfigMismatch, load_ethernet_config
from gateway.loop.cycle import LoopSettings
from rsi.elements import DEFAULT_APPLIED_CORRECTION_ELEMENT, CorrectionMode
from rsi.sen_reply import SenLayout
from gateway.loop.safety import SafetyLimits
from gateway.loop.robot_model import robot_description
from control.robot_description import joint_limits_deg

#: Control modes that send corrections (the others only read and trace).
CORRECTING_CONTROL_MODES = ("similarity", "feedback", "feedback+kriging")


def robot_ethernet_config(config: CellConfig) -> EthernetConfig | None:
    """The robot's Ethernet config named by rsi.ethernet_config, None when the cell names none."""
    if not config.rsi.ethernet_config:
        return None
    path = config.resolve(config.rsi.ethernet_config)
    try:
        return load_ethernet_config(path)
    except (OSError, EthernetConfigError) as exc:
        raise ConfigError("rsi.ethernet_config", str(path), f"a readable RSI Ethernet config ({exc})") from exc


def sen_layout(config: CellConfig, ethernet: EthernetConfig | None = None) -> SenLayout:
    """The reply shape: from the Ethernet config when the cell names one, else from [rsi]."""
    rsi = config.rsi
    mode = CorrectionMode(rsi.mode)
    stop_tag = rsi.stop_tag or None
    settled_tag = rsi.settled_tag or None
    ethernet = ethernet or robot_ethernet_config(config)
    if ethernet is None:
        return SenLayout(rsi.sentype, rsi.correction_tag, stop_tag=stop_tag, settled_tag=settled_tag)
    try:
        # ABSOLUTE corrections need DEF_Delay; a gateway that only reads and traces does not.
        require_delay = mode is CorrectionMode.ABSOLUTE and config.control.mode in CORRECTING_CONTROL_MODES
        ethernet.check_against(
            mode,
            sentype=rsi.sentype,
            port=rsi.port,
            correction_tag=rsi.correction_tag,
            stop_tag=stop_tag,
            settled_tag=settled_tag,
            require_delay=require_delay,
        )
        return ethernet.sen_layout(
            stop_tag=stop_tag,
            settled_tag=settled_tag,
            correction_tag=rsi.correction_tag,
            send_other_text_elements=False,
        )
    except (EthernetConfigMismatch, EthernetConfigError) as exc:  # e.g. a RECEIVE list that is no joint correction
        raise ConfigError("rsi.ethernet_config", ethernet.source, f"a file that fits the cell: {exc}") from exc


def applied_correction_element(config: CellConfig, ethernet: EthernetConfig | None) -> str | None:
    """rsi.applied_correction_element, or CorrAct when it is empty and the robot's SEND list has it."""
    named = config.rsi.applied_correction_element
    if ethernet is None:
        return named or None
    try:
        attributes = ethernet.applied_correction_attributes(named or DEFAULT_APPLIED_CORRECTION_ELEMENT)
    except EthernetConfigError as exc:
        raise ConfigError("rsi.ethernet_config", ethernet.source, f"a file that fits the cell: {exc}") from exc
    if attributes is None and named:
        raise ConfigError(
            "rsi.applied_correction_element",
            named,
            f"an element of the robot's SEND list ({ethernet.source}) with channels {named}.A1..A6, or empty",
        )
    return (named or DEFAULT_APPLIED_CORRECTION_ELEMENT) if attributes is not None else None


def loop_settings(config: CellConfig) -> LoopSettings:
    rsi, control = config.rsi, config.control
    ethernet = robot_ethernet_config(config)
    layout = sen_layout(config, ethernet)  # also refuses ABSOLUTE corrections without DEF_Delay
    # No file: nothing to check against, assumed (the loop still sees whether <Delay> comes).
    delay_in_rob = True if ethernet is None else ethernet.sends_delay
    # Bounded in gateway.config (<= 10 000 ms), so the ns value stays far inside int64.
    stale_ms = max((e.options["stale_after_ms"] for e in config.encoders), default=20.0)
    return LoopSettings(
        robot_ip=rsi.robot_ip,
        listen=rsi.listen,
        port=rsi.port,
        mode=CorrectionMode(rsi.mode),
        cycle_ms=rsi.cycle_ms,
        sen_layout=layout,
        grating_joints=tuple(sorted(e.joint for e in config.encoders)),
        stale_after_ns=int(stale_ms * 1e6),
        lost_after_cycles=rsi.lost_after_cycles,
        standstill_cycles=control.standstill_cycles,
        fault_after_degraded_cycles=config.limits.degraded_fault_cycles,
        stop_on_fault=rsi.stop_on_fault,
        aspos_includes_correction=rsi.aspos_includes_correction,
        # Gratings are checked against AIPos: a disagreement beyond the total correction the
        # gateway may apply (plus 0.1 deg) is nothing it could fix, so the sample is wrong (an
        # old position delivered late, a frozen readhead, a wrong zero); no count change over
        # 0.002 deg of motion is a frozen value (about 30 counts even at 50 nm, 100 mm radius).
        max_disagreement_deg=config.limits.total_deg + 0.1,
        frozen_motion_deg=config.limits.frozen_motion_deg,
        # Only modes that drive joints from their gratings are gated by grating health.
        gated_joints=None if control.mode in ("feedback", "feedback+kriging") else (),
        applied_correction_element=applied_correction_element(config, ethernet),
        session_timeout_cycles=rsi.timeout_packets,
        delay_in_rob=delay_in_rob,
    )


def safety_limits(config: CellConfig) -> SafetyLimits:
    """The cell's correction limits; the joint limits are those of the robot model the cell uses."""
    limits = config.limits
    joint_min_deg, joint_max_deg = joint_limits_deg(robot_description(config))
    return SafetyLimits(
        step_deg=limits.step_deg,
        total_deg=limits.total_deg,
        joint_margin_deg=limits.joint_margin_deg,
        joint_min_deg=joint_min_deg,
        joint_max_deg=joint_max_deg,
    )
