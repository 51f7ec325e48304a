"""The robot's own `RSI_EthernetConfig.xml`, read into typed objects, and consistency checks.

Both peers read the same file the controller loads, so SENTYPE, port, element names and the
HOLDON of each correction channel cannot silently disagree. Parsing uses expat with the DTD
refused (no entity expansion, no external fetches) and a size cap.

Why one module past 500 lines: `EthernetConfig` (260 lines) is the file's one model, and what it
derives (the reply layout, the robot's SEND layout, the HOLDON checks) reads the same elements
the hardened reader below builds.
"""

from __future__ import annotations

import ipaddress
import re
import xml.parsers.expat
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Mapping, NoReturn

from rsi.elements import (
    AXIS_ATTRIBUTES,
    CORRECTION_ATTRIBUTES,
    DEFAULT_APPLIED_CORRECTION_ELEMENT,
    JOINT_CORRECTION_ELEMENTS,
    CorrectionMode,
    RsiDataType,
    TextElementSpec,
    correction_joints,
)
from rsi.rob_layout import RobLayout, UserElementSpec
from rsi.sen_reply import SenLayout

__all__ = [
    "BUILTIN_SEND_ELEMENTS",
    "ConfigElement",
    "CorrectionMode",
    "EthernetConfig",
    "EthernetConfigError",
    "EthernetConfigMismatch",
    "load_ethernet_config",
    "parse_ethernet_config",
]

MAX_CONFIG_BYTES = 1 << 20
MAX_CHANNEL_INDEX = 64

#: Built-in SEND tags and the `<Rob>` element each produces.
BUILTIN_SEND_ELEMENTS: Mapping[str, str] = {
    "DEF_RIst": "RIst",
    "DEF_RSol": "RSol",
    "DEF_AIPos": "AIPos",
    "DEF_ASPos": "ASPos",
    "DEF_EIPos": "EIPos",
    "DEF_Delay": "Delay",
}

_NAME = r"[A-Za-z_][A-Za-z0-9_\-]*"
_TAG_RE = re.compile(rf"({_NAME})(?:\.({_NAME}))?", re.ASCII)
_SENTYPE_RE = re.compile(r"[A-Za-z_][A-Za-z0-9_.\-]*", re.ASCII)


class EthernetConfigError(ValueError):
    """The Ethernet config file is unreadable, unsafe or inconsistent in itself."""


class EthernetConfigMismatch(ValueError):
    """The gateway's settings disagree with the Ethernet config; `problems` explains each."""

    def __init__(self, problems: list[str]) -> None:
        super().__init__("RSI Ethernet config does not fit the gateway settings:\n  - " + "\n  - ".join(problems))
        self.problems = problems


@dataclass(frozen=True)
class ConfigElement:
    """One `<ELEMENT>` of the SEND or RECEIVE list."""

    tag: str
    data_type: RsiDataType
    index: int | None  # channel number 1..64, None for INDX="INTERNAL"
    holdon: bool | None  # None when the attribute is absent

    @property
    def element_name(self) -> str:
        """The XML element this TAG maps to ("AKorr" for "AKorr.A1", "Stop" for "Stop")."""
        return self.tag.split(".", 1)[0]

    @property
    def attribute_name(self) -> str | None:
        """The XML attribute this TAG maps to ("A1" for "AKorr.A1"), None for text elements."""
        parts = self.tag.split(".", 1)
        return parts[1] if len(parts) == 2 else None

    @property
    def is_builtin(self) -> bool:
        """A DEF_ tag filled by the controller itself."""
        return self.tag.startswith("DEF_")


@dataclass(frozen=True)
class EthernetConfig:
    """The content of one RSI_EthernetConfig.xml."""

    ip_number: str
    port: int
    sentype: str
    only_send: bool
    send: tuple[ConfigElement, ...]
    receive: tuple[ConfigElement, ...]
    source: str = field(default="<memory>", compare=False)

    # ---- robot -> PC -------------------------------------------------------------------

    def rob_element_names(self) -> tuple[str, ...]:
        """The `<Rob>` elements in send order (built-ins mapped, user elements grouped)."""
        names: list[str] = []
        for element in self.send:
            name = BUILTIN_SEND_ELEMENTS.get(element.tag)
            if name is None:
                name = element.element_name
                if element.is_builtin:
                    name = name[len("DEF_") :]
            if name not in names:
                names.append(name)
        return tuple(names)

    def rob_layout(
        self,
        *,
        type_attribute: str = "Type",
        type_name: str = "KUKA",
        attribute_order: str = "natural",
        decimals: int | None = 6,
        applied_correction_element: str | None = DEFAULT_APPLIED_CORRECTION_ELEMENT,
    ) -> RobLayout:
        """The `<Rob>` shape a controller loading this file sends (for the emulator).

        When the SEND list has channels `applied_correction_element`.A1..A6 (the AXISCORR
        output), the layout marks that element so RobBuilder fills it from
        `applied_correction_deg`. Raises EthernetConfigError for DEF_ tags whose exact output
        shape is not known here (DEF_Tech.*), rather than inventing one.
        """
        applied = None
        if (
            applied_correction_element is not None
            and self.applied_correction_attributes(applied_correction_element) is not None
        ):
            applied = applied_correction_element
        user: dict[str, list[ConfigElement]] = {}
        for element in self.send:
            if element.tag in BUILTIN_SEND_ELEMENTS:
                continue
            if element.is_builtin:
                raise EthernetConfigError(
                    f"{self.source}: SEND tag {element.tag!r} is not emulated (only "
                    f"{', '.join(BUILTIN_SEND_ELEMENTS)} and user channels)"
                )
            user.setdefault(element.element_name, []).append(element)
        specs = []
        for name, elements in user.items():
            attributes = tuple(
                TextElementSpec(e.attribute_name, e.data_type) for e in elements if e.attribute_name is not None
            )
            text = [e for e in elements if e.attribute_name is None]
            specs.append(UserElementSpec(name, attributes, text[0].data_type if text else None))
        return RobLayout(
            self.rob_element_names(), tuple(specs), type_attribute, type_name, attribute_order, decimals, applied
        )

    @property
    def sends_delay(self) -> bool:
        """The SEND list has DEF_Delay: `<Rob>` carries the robot's late-reply count."""
        return any(element.tag == "DEF_Delay" for element in self.send)

    def applied_correction_attributes(
        self, element: str = DEFAULT_APPLIED_CORRECTION_ELEMENT
    ) -> tuple[str, ...] | None:
        """The axes (A1..A6, file order) of the SEND channels `element`.Ax that echo the axis
        correction the robot applies (its AXISCORR output), None when the file has none.

        Raises EthernetConfigError when such a channel is not DOUBLE, not an axis A1..A6, or
        the element is also sent as a text channel.
        """
        channels = [e for e in self.send if e.element_name == element and not e.is_builtin]
        if not channels:
            return None
        where = f"{self.source}: SEND list, applied-correction element {element}"
        names: list[str] = []
        for channel in channels:
            name = channel.attribute_name
            if name not in AXIS_ATTRIBUTES:
                raise EthernetConfigError(
                    f"{where}: {channel.tag} must be {element}.A1 .. {element}.A6 (the AXISCORR output, deg)"
                )
            if channel.data_type is not RsiDataType.DOUBLE:
                raise EthernetConfigError(f'{where}: {channel.tag} must be TYPE="DOUBLE"')
            names.append(name)
        return tuple(names)

    # ---- PC -> robot -------------------------------------------------------------------

    def correction_elements(self) -> dict[str, tuple[ConfigElement, ...]]:
        """RECEIVE channels of known correction elements (AKorr, AK, RKorr, EKorr, EK)."""
        found: dict[str, list[ConfigElement]] = {}
        for element in self.receive:
            if element.element_name in CORRECTION_ATTRIBUTES and element.attribute_name:
                found.setdefault(element.element_name, []).append(element)
        return {name: tuple(elements) for name, elements in found.items()}

    @property
    def correction_tag(self) -> str:
        """The single correction element of the RECEIVE list.

        Raises EthernetConfigError when there is none or more than one (then pass the tag
        explicitly to the methods that take one).
        """
        tags = list(self.correction_elements())
        if len(tags) != 1:
            raise EthernetConfigError(
                f"{self.source}: expected exactly one correction element in RECEIVE "
                f"(one of {', '.join(CORRECTION_ATTRIBUTES)}), found {tags or 'none'}"
            )
        return tags[0]

    def correction_attributes(self, tag: str | None = None) -> tuple[str, ...]:
        """Attribute names of the correction element in file order, e.g. A1..A6."""
        tag = tag or self.correction_tag
        elements = self.correction_elements().get(tag)
        if not elements:
            raise EthernetConfigError(f"{self.source}: RECEIVE has no {tag}.* elements")
        return tuple(e.attribute_name for e in elements)  # type: ignore[misc]

    def corrected_joints(self, tag: str | None = None) -> tuple[int, ...]:
        """The 1-based joint of each correction channel, in RECEIVE order (AKorr.A3 -> 3).

        Raises EthernetConfigError naming the file's RECEIVE list when the element is not a
        joint correction (RKorr, EKorr, EK) or an attribute is not an axis A1..A6.
        """
        tag = tag or self.correction_tag
        try:
            return correction_joints(tag, self.correction_attributes(tag), f"{self.source}: RECEIVE list")
        except ValueError as exc:
            raise EthernetConfigError(str(exc)) from None

    def holdon(self, tag: str | None = None) -> dict[str, bool | None]:
        """HOLDON per attribute of the correction element (None when the file omits it)."""
        tag = tag or self.correction_tag
        return {
            e.attribute_name: e.holdon  # type: ignore[misc]
            for e in self.correction_elements().get(tag, ())
        }

    def receive_text_elements(self) -> tuple[ConfigElement, ...]:
        """RECEIVE channels that are text elements (`<Stop>1</Stop>`), DEF_EStr as EStr."""
        return tuple(e for e in self.receive if e.attribute_name is None)

    def receive_text_types(self) -> dict[str, RsiDataType]:
        """`<Sen>` text element name -> TYPE, as parse_sen wants them."""
        return {_sen_text_name(e): e.data_type for e in self.receive_text_elements()}

    def sen_layout(
        self,
        *,
        decimals: int = 6,
        stop_tag: str | None = "Stop",
        settled_tag: str | None = "Settled",
        correction_tag: str | None = None,
        send_other_text_elements: bool = True,
    ) -> SenLayout:
        """The `<Sen>` shape that fits this file.

        `stop_tag`/`settled_tag` are used only if the RECEIVE list has them; other text
        channels (not DEF_EStr) become `text_elements` when `send_other_text_elements`.
        """
        tag = correction_tag or self.correction_tag
        self.corrected_joints(tag)  # joint corrections only, each axis once
        texts = {e.tag: e for e in self.receive_text_elements()}
        stop = stop_tag if stop_tag in texts else None
        settled = settled_tag if settled_tag in texts else None
        others = tuple(
            TextElementSpec(name, element.data_type)
            for name, element in texts.items()
            if send_other_text_elements and name not in (stop, settled) and not element.is_builtin
        )
        return SenLayout(self.sentype, tag, self.correction_attributes(tag), decimals, stop, settled, others)

    # ---- consistency with the gateway's own settings ----------------------------------

    def check_against(
        self,
        mode: CorrectionMode,
        *,
        sentype: str | None = None,
        port: int | None = None,
        correction_tag: str | None = None,
        stop_tag: str | None = None,
        settled_tag: str | None = None,
        require_delay: bool | None = None,
    ) -> None:
        """Refuse settings that do not fit this file, with an explanation per problem.

        Checks: ONLYSEND must be FALSE; the correction element exists and is a joint
        correction (AKorr/AK); each correction channel's HOLDON is explicit and safe for `mode`
        (ABSOLUTE needs 1, RELATIVE 0); SENTYPE, port and tag names given by the gateway
        config match the file; DEF_Delay is in the SEND list when `require_delay` (None: when
        `mode` is ABSOLUTE; pass False when the gateway only reads and sends no corrections).
        Raises EthernetConfigMismatch listing every problem found.
        """
        problems: list[str] = []
        if require_delay is None:
            require_delay = mode is CorrectionMode.ABSOLUTE
        if require_delay and not self.sends_delay:
            problems.append(
                "DEF_Delay: the SEND list lacks it; with ABSOLUTE corrections a Delay that goes down "
                "is how the gateway sees an RSI restart whose IPOC runs on (the robot's correction is "
                "back at 0, resending the old total would be one jump). Add "
                '<ELEMENT TAG="DEF_Delay" TYPE="LONG" INDX="INTERNAL"/>'
            )
        if self.only_send:
            problems.append(
                "ONLYSEND is TRUE: the robot expects no replies, so corrections cannot be sent; set ONLYSEND to FALSE"
            )
        if sentype is not None and sentype != self.sentype:
            problems.append(
                f"SENTYPE: gateway uses {sentype!r}, the robot's file says {self.sentype!r}; "
                "every reply would count as faulty"
            )
        if port is not None and port != self.port:
            problems.append(f"PORT: gateway listens on {port}, the robot sends to {self.port}")
        corrections = self.correction_elements()
        tag = correction_tag
        if tag is None:
            if len(corrections) == 1:
                tag = next(iter(corrections))
            else:
                problems.append(
                    f"correction element: RECEIVE has {list(corrections) or 'none'}; "
                    "configure exactly one or name it in the gateway config"
                )
        if tag is not None and tag not in corrections:
            problems.append(
                f"correction element: gateway sends <{tag}>, the robot's RECEIVE list has "
                f"{list(corrections) or 'no correction element'}"
            )
        elif tag is not None:
            if tag not in JOINT_CORRECTION_ELEMENTS:
                problems.append(
                    f"correction element: the RECEIVE list's <{tag}> is not a joint correction; "
                    f"the gateway sends joint corrections only: "
                    f"{' or '.join(JOINT_CORRECTION_ELEMENTS)} with attributes A1..A6"
                )
            for element in corrections[tag]:
                problems.extend(_holdon_problems(mode, element))
        texts = {e.tag for e in self.receive_text_elements()}
        for what, name in (("stop", stop_tag), ("settled", settled_tag)):
            if name is not None and name not in texts:
                problems.append(
                    f"{what} element <{name}>: not in the robot's RECEIVE list "
                    f"(text channels there: {sorted(texts) or 'none'})"
                )
        if problems:
            raise EthernetConfigMismatch(problems)


def _sen_text_name(element: ConfigElement) -> str:
    return element.tag[len("DEF_") :] if element.is_builtin else element.tag


def _holdon_problems(mode: CorrectionMode, element: ConfigElement) -> list[str]:
    if element.holdon is None:
        return [
            f"{element.tag}: HOLDON is not set; set it explicitly "
            f"({1 if mode is CorrectionMode.ABSOLUTE else 0} for {mode.value} mode)"
        ]
    if mode is CorrectionMode.ABSOLUTE and not element.holdon:
        return [
            f"{element.tag}: HOLDON=0 with ABSOLUTE correction: after one late reply the robot "
            "uses 0, i.e. jumps back towards the start pose in one cycle; set HOLDON=1"
        ]
    if mode is CorrectionMode.RELATIVE and element.holdon:
        return [
            f"{element.tag}: HOLDON=1 with RELATIVE correction: every late cycle repeats the "
            "last increment, so the axis keeps drifting; set HOLDON=0"
        ]
    return []


# --------------------------------------------------------------------------------------
# Safe XML reading


@dataclass
class XmlNode:
    name: str
    attributes: dict[str, str]
    children: list["XmlNode"] = field(default_factory=list)
    text_parts: list[str] = field(default_factory=list)

    @property
    def text(self) -> str:
        return "".join(self.text_parts).strip()


def read_safe_tree(data: bytes, source: str, error: type[ValueError] = EthernetConfigError) -> XmlNode:
    """The element tree of an RSI XML file (Ethernet config or context) read with expat: a DTD,
    entities and processing instructions are refused, the size is capped; `error` is raised."""
    if len(data) > MAX_CONFIG_BYTES:
        raise error(f"{source}: {len(data)} bytes exceeds {MAX_CONFIG_BYTES}")
    parser = xml.parsers.expat.ParserCreate()
    parser.SetParamEntityParsing(xml.parsers.expat.XML_PARAM_ENTITY_PARSING_NEVER)
    stack: list[XmlNode] = []
    roots: list[XmlNode] = []

    def refuse(what: str) -> Callable[..., NoReturn]:
        def handler(*_args: object) -> NoReturn:
            raise error(f"{source}: {what} is not allowed in an RSI config file")

        return handler

    def start(name: str, attributes: dict[str, str]) -> None:
        node = XmlNode(name, attributes)
        (stack[-1].children if stack else roots).append(node)
        stack.append(node)

    def end(_name: str) -> None:
        stack.pop()

    def text(data_text: str) -> None:
        if stack:
            stack[-1].text_parts.append(data_text)

    parser.StartDoctypeDeclHandler = refuse("a DTD (<!DOCTYPE>)")
    parser.EntityDeclHandler = refuse("an entity declaration")
    parser.ExternalEntityRefHandler = refuse("an external entity")
    parser.ProcessingInstructionHandler = refuse("a processing instruction")
    parser.StartElementHandler = start
    parser.EndElementHandler = end
    parser.CharacterDataHandler = text
    try:
        parser.Parse(data, True)
    except xml.parsers.expat.ExpatError as exc:
        raise error(f"{source}: not well-formed XML: {exc}") from None
    return roots[0]


def _child(node: XmlNode, name: str, source: str) -> XmlNode:
    found = [c for c in node.children if c.name == name]
    if len(found) != 1:
        raise EthernetConfigError(f"{source}: <{node.name}> must contain exactly one <{name}>, found {len(found)}")
    return found[0]


def _elements(root: XmlNode, section: str, source: str) -> tuple[ConfigElement, ...]:
    holder = _child(_child(root, section, source), "ELEMENTS", source)
    result: list[ConfigElement] = []
    seen_tags: set[str] = set()
    seen_indices: set[int] = set()
    for node in holder.children:
        where = f"{source}: {section} element {node.attributes.get('TAG', '?')!r}"
        if node.name != "ELEMENT":
            raise EthernetConfigError(f"{source}: unexpected <{node.name}> in {section}/ELEMENTS")
        unknown = set(node.attributes) - {"TAG", "TYPE", "INDX", "HOLDON"}
        if unknown:
            raise EthernetConfigError(f"{where}: unknown attribute(s) {sorted(unknown)}")
        tag = node.attributes.get("TAG", "")
        if _TAG_RE.fullmatch(tag) is None:
            raise EthernetConfigError(f"{where}: TAG must be 'Name' or 'Name.Attr'")
        if tag in seen_tags:
            raise EthernetConfigError(f"{where}: TAG repeated")
        seen_tags.add(tag)
        type_text = node.attributes.get("TYPE", "")
        try:
            data_type = RsiDataType(type_text.upper())
        except ValueError:
            raise EthernetConfigError(f"{where}: TYPE={type_text!r}, expected BOOL, STRING, LONG or DOUBLE") from None
        index_text = node.attributes.get("INDX", "")
        index: int | None
        if index_text.upper() == "INTERNAL":
            index = None
        elif index_text.isascii() and index_text.isdigit() and 1 <= int(index_text) <= MAX_CHANNEL_INDEX:
            index = int(index_text)
            if index in seen_indices:
                raise EthernetConfigError(f"{where}: INDX {index} used twice in {section}")
            seen_indices.add(index)
        else:
            raise EthernetConfigError(f"{where}: INDX={index_text!r}, expected INTERNAL or 1..{MAX_CHANNEL_INDEX}")
        if tag.startswith("DEF_") != (index is None):
            raise EthernetConfigError(f'{where}: DEF_ tags need INDX="INTERNAL" and other tags a channel number')
        holdon_text = node.attributes.get("HOLDON")
        if holdon_text not in (None, "0", "1"):
            raise EthernetConfigError(f"{where}: HOLDON={holdon_text!r}, expected 0 or 1")
        holdon = None if holdon_text is None else holdon_text == "1"
        element = ConfigElement(tag, data_type, index, holdon)
        if (
            section == "RECEIVE"
            and element.element_name in CORRECTION_ATTRIBUTES
            and element.attribute_name is not None
        ):
            allowed = CORRECTION_ATTRIBUTES[element.element_name]
            if element.attribute_name not in allowed:
                raise EthernetConfigError(f"{where}: {element.element_name} takes attributes {' '.join(allowed)}")
            if data_type is not RsiDataType.DOUBLE:
                raise EthernetConfigError(f"{where}: a correction channel must be DOUBLE")
        result.append(element)
    return tuple(result)


def parse_ethernet_config(data: bytes, source: str = "<memory>") -> EthernetConfig:
    """Parse the bytes of an RSI_EthernetConfig.xml; raises EthernetConfigError naming the key."""
    root = read_safe_tree(data, source)
    if root.name != "ROOT":
        raise EthernetConfigError(f"{source}: root element is <{root.name}>, expected <ROOT>")
    config = _child(root, "CONFIG", source)
    ip_text = _child(config, "IP_NUMBER", source).text
    try:
        ipaddress.IPv4Address(ip_text)
    except ValueError:
        raise EthernetConfigError(f"{source}: IP_NUMBER={ip_text!r} is not an IPv4 address") from None
    port_text = _child(config, "PORT", source).text
    if not (port_text.isascii() and port_text.isdigit() and 1 <= int(port_text) <= 65535):
        raise EthernetConfigError(f"{source}: PORT={port_text!r}, expected 1..65535")
    sentype = _child(config, "SENTYPE", source).text
    if _SENTYPE_RE.fullmatch(sentype) is None:
        raise EthernetConfigError(f"{source}: SENTYPE={sentype!r} is not a plain name")
    only_send_text = _child(config, "ONLYSEND", source).text.upper()
    if only_send_text not in ("TRUE", "FALSE"):
        raise EthernetConfigError(f"{source}: ONLYSEND={only_send_text!r}, expected TRUE or FALSE")
    return EthernetConfig(
        ip_number=ip_text,
        port=int(port_text),
        sentype=sentype,
        only_send=only_send_text == "TRUE",
        send=_elements(root, "SEND", source),
        receive=_elements(root, "RECEIVE", source),
        source=source,
    )


def read_robot_file(path: Path, error: type[ValueError] = EthernetConfigError) -> bytes:
    """The bytes of one of the robot's files; `error` names the path when it cannot be read."""
    try:
        return path.read_bytes()
    except OSError as exc:
        raise error(f"{path}: cannot read: {exc}") from None


def load_ethernet_config(path: str | Path) -> EthernetConfig:
    """Read and parse an RSI_EthernetConfig.xml file."""
    path = Path(path)
    return parse_ethernet_config(read_robot_file(path), str(path))
