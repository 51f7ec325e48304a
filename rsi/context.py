"""The robot's RSI context (`.rsix` of RSIVisual, or `.rsi.xml` of RSI 3/4): the parameters the
gateway must agree with, read with the same hardened reader as the Ethernet config.

Only three objects are read: AXISCORR (LowerLimA1..A6, UpperLimA1..A6: the band the robot
clamps each axis correction to, deg), AXISCORRMON (MaxA1..A6: the correction at which the
robot stops, deg) and ETHERNET (Timeout: late replies before RSI stops; ConfigFile: the
Ethernet config it loads). Every other object and RSIVisual's embedded object catalogue
(`BlueprintCollections`) are ignored. Facts and sources: docs/rsi-codec.md, "The robot's files".

Two shapes are read:
- `.rsix` (RSI 5, RSIVisual): `<RsiContext><RsiObjects><RsiObject ObjType="AxisCorr" ObjId=..>`
  with `<Parameters><Parameter Name=.. ParamId=.. ParamValue=..>`;
- `.rsi.xml` (RSI 3/4): `<RSIObjects><RSIObject ObjType="AXISCORR" ObjID=..>` with
  `<Parameter Name=.. ParamID=.. ParamValue=..>`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

from rsi.elements import AXIS_ATTRIBUTES, RSI_LONG_MAX
from rsi.ethernet_config import XmlNode, read_robot_file, read_safe_tree

__all__ = ["RsiContext", "RsiContextError", "load_rsi_context", "parse_rsi_context"]


class RsiContextError(ValueError):
    """The RSI context file is unreadable, unsafe, or its parameters are not what RSI takes."""


@dataclass(frozen=True)
class RsiContext:
    """What the gateway reads of one RSI context. None where the context has no such object."""

    #: AXISCORR band per axis name ("A1".."A6"): (lower, upper) in deg.
    axiscorr_deg: Mapping[str, tuple[float, float]] | None
    #: AXISCORRMON MaxAx per axis name, deg.
    axiscorrmon_deg: Mapping[str, float] | None
    #: ETHERNET Timeout (late replies before RSI stops).
    ethernet_timeout: int | None
    #: ETHERNET ConfigFile, the Ethernet config's file name on the controller.
    ethernet_config_file: str | None
    source: str = "<memory>"


def _objects(root: XmlNode, source: str) -> list[XmlNode]:
    if root.name == "RsiContext":  # RSI 5: the objects sit in one <RsiObjects>
        holders = [c for c in root.children if c.name == "RsiObjects"]
        if len(holders) != 1:
            raise RsiContextError(f"{source}: <RsiContext> must contain exactly one <RsiObjects>, found {len(holders)}")
        root = holders[0]
    elif root.name not in ("RSIObjects", "RsiObjects"):
        raise RsiContextError(f"{source}: root element is <{root.name}>, expected <RsiContext> or <RSIObjects>")
    return [c for c in root.children if c.name.lower() == "rsiobject"]


def _parameters(node: XmlNode, where: str) -> dict[str, str]:
    values: dict[str, str] = {}
    for holder in (c for c in node.children if c.name == "Parameters"):
        for parameter in (c for c in holder.children if c.name == "Parameter"):
            name, value = parameter.attributes.get("Name"), parameter.attributes.get("ParamValue")
            if not name or value is None:
                raise RsiContextError(f"{where}: a <Parameter> needs Name and ParamValue")
            if name in values:
                raise RsiContextError(f"{where}: parameter {name} given twice")
            values[name] = value
    return values


def _number(values: Mapping[str, str], name: str, where: str) -> float:
    text = values.get(name)
    if text is None:
        raise RsiContextError(f"{where}: parameter {name} is missing")
    try:
        number = float(text)
    except ValueError:
        raise RsiContextError(f"{where}: {name}={text!r} is not a number") from None
    if not math.isfinite(number) or abs(number) > 1e6:
        raise RsiContextError(f"{where}: {name}={text!r} is not a finite angle in deg")
    return number


def parse_rsi_context(data: bytes, source: str = "<memory>") -> RsiContext:
    """Parse the bytes of a `.rsix` / `.rsi.xml`; raises RsiContextError naming object and parameter."""
    root = read_safe_tree(data, source, RsiContextError)
    by_type: dict[str, list[tuple[str, dict[str, str]]]] = {}
    for node in _objects(root, source):
        kind = node.attributes.get("ObjType", "").upper()
        object_id = node.attributes.get("ObjId") or node.attributes.get("ObjID") or kind
        where = f"{source}: {kind} object {object_id}"
        if kind in ("AXISCORR", "AXISCORRMON", "ETHERNET"):
            by_type.setdefault(kind, []).append((where, _parameters(node, where)))
    for kind, found in by_type.items():
        if len(found) > 1:
            raise RsiContextError(
                f"{source}: {len(found)} {kind} objects; the gateway can check one (name the context with one)"
            )
    axiscorr = None
    if "AXISCORR" in by_type:
        where, values = by_type["AXISCORR"][0]
        axiscorr = {}
        for axis in AXIS_ATTRIBUTES:
            lower, upper = _number(values, f"LowerLim{axis}", where), _number(values, f"UpperLim{axis}", where)
            if lower > upper:
                raise RsiContextError(f"{where}: LowerLim{axis}={lower:g} is above UpperLim{axis}={upper:g}")
            axiscorr[axis] = (lower, upper)
    axiscorrmon = None
    if "AXISCORRMON" in by_type:
        where, values = by_type["AXISCORRMON"][0]
        axiscorrmon = {axis: _number(values, f"Max{axis}", where) for axis in AXIS_ATTRIBUTES}
    timeout, config_file = None, None
    if "ETHERNET" in by_type:
        where, values = by_type["ETHERNET"][0]
        text = values.get("Timeout")
        if text is not None:
            if not (text.isascii() and text.isdigit() and int(text) <= RSI_LONG_MAX):
                raise RsiContextError(f"{where}: Timeout={text!r}, expected 0..{RSI_LONG_MAX}")
            timeout = int(text)
        config_file = values.get("ConfigFile")
    return RsiContext(axiscorr, axiscorrmon, timeout, config_file, source)


def load_rsi_context(path: str | Path) -> RsiContext:
    """Read and parse a `.rsix` / `.rsi.xml` file."""
    path = Path(path)
    return parse_rsi_context(read_robot_file(path, RsiContextError), str(path))
