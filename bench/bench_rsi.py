"""Cost per packet of the RSI codec against ElementTree / pyexpat baselines.

`python -m bench.bench_rsi [--iterations N] [--out FILE]`. Every call is timed on its own
(perf_counter_ns) so p50/p99 are per packet; cases of one group run in alternating blocks so
machine load hits them alike; the timer's own cost is reported (not subtracted). GC is
disabled inside the timed loops, as the loop process will freeze it. Writes JSON to
bench/results/rsi.json.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import platform
import sys
import time
import xml.etree.ElementTree as ElementTree
import xml.parsers.expat
from pathlib import Path
from typing import Callable

import numpy as np

from control.joints import JOINT_NUMBERS, axis_name
from rsi.elements import RsiDataType, TextElementSpec
from rsi.rob_layout import RobLayout, UserElementSpec
from rsi.rob_parser import RobParser, parse_rob
from rsi.robot_side import RobBuilder
from rsi.sen_reply import SenBuilder, SenLayout
from rsi.xml_scan import DEFAULT_MAX_ELEMENTS

RESULTS = Path(__file__).resolve().parent / "results" / "rsi.json"

REFERENCE_PACKET = (
    b'<Rob Type="KUKA"><RIst X="1765.0" Y="0.0" Z="1784.0" A="0.0" B="90.0" C="0.0"/>'
    b'<AIPos A1="0.0" A2="-90.0" A3="90.0" A4="0.0" A5="0.0" A6="0.0"/>'
    b'<ASPos A1="0.0" A2="-90.0" A3="90.0" A4="0.0" A5="0.0" A6="0.0"/>'
    b'<Delay D="0"/><IPOC>4208155</IPOC></Rob>'
)


def full_packet() -> bytes:
    """A ~700 B packet: every built-in element plus user channels, realistic numbers."""
    digital = tuple(TextElementSpec(f"o{i}", RsiDataType.BOOL) for i in range(1, 5))
    tech = tuple(TextElementSpec(f"C1{i}", RsiDataType.DOUBLE) for i in range(1, 5))
    layout = RobLayout(
        elements=("RIst", "RSol", "AIPos", "ASPos", "EIPos", "Delay", "Digout", "Tech", "ProgStatus"),
        user_elements=(
            UserElementSpec("Digout", digital),
            UserElementSpec("Tech", tech),
            UserElementSpec("ProgStatus", (), RsiDataType.LONG),
        ),
        decimals=6,
    )
    return RobBuilder(layout).build(
        4208155123,
        rist_mm_deg=(1765.123456, -12.345678, 1784.5, 0.123456, 89.987654, -0.5),
        rsol_mm_deg=(1765.123999, -12.345001, 1784.499, 0.123401, 89.987699, -0.500001),
        aipos_deg=(0.012345, -90.123456, 90.234567, -0.345678, 0.456789, 12.567891),
        aspos_deg=(0.012346, -90.123455, 90.234566, -0.345677, 0.456788, 12.567890),
        eipos_deg_or_mm=(1500.25, 0.0, 0.0, 0.0, 0.0, 0.0),
        delay_count=3,
        user_values={"Digout.o1": 1, "Tech.C11": 0.25, "ProgStatus": 3},
    )


def deploy_packet() -> bytes:
    """What a controller loading deploy/krl/RSI_EthernetConfig.xml sends (about 440 B)."""
    pose = (1765.123456, -12.345678, 1784.5, 0.123456, 89.987654, -0.5)
    axes = (0.012345, -90.123456, 90.234567, -0.345678, 0.456789, 12.567891)
    layout = RobLayout(elements=("RIst", "RSol", "AIPos", "ASPos", "Delay"), decimals=6)
    return RobBuilder(layout).build(
        4208155123, rist_mm_deg=pose, rsol_mm_deg=pose, aipos_deg=axes, aspos_deg=axes, delay_count=0
    )


def etree_parse(datagram: bytes) -> tuple:
    """Baseline: the DOM route most drivers take, doing the same extraction work."""
    root = ElementTree.fromstring(datagram)
    values = {}
    ipoc = None
    for child in root:
        if child.tag == "IPOC":
            ipoc = int(child.text)
        elif child.tag in ("RIst", "RSol", "AIPos", "ASPos", "EIPos"):
            values[child.tag] = tuple(float(v) for v in child.attrib.values())
        elif child.tag == "Delay":
            values["Delay"] = int(child.attrib["D"])
    return ipoc, values


def make_expat_parse() -> Callable[[bytes], tuple]:
    """Baseline: raw pyexpat with handlers (a new parser per packet, as expat requires)."""
    numeric = {"RIst", "RSol", "AIPos", "ASPos", "EIPos"}

    def parse(datagram: bytes) -> tuple:
        values: dict = {}
        state = {"in_ipoc": False, "ipoc": ""}

        def start(name, attributes):
            if name in numeric:
                values[name] = tuple(float(v) for v in attributes.values())
            elif name == "IPOC":
                state["in_ipoc"] = True

        def end(name):
            if name == "IPOC":
                state["in_ipoc"] = False

        def text(data):
            if state["in_ipoc"]:
                state["ipoc"] += data

        parser = xml.parsers.expat.ParserCreate()
        parser.StartElementHandler = start
        parser.EndElementHandler = end
        parser.CharacterDataHandler = text
        parser.Parse(datagram, True)
        return int(state["ipoc"]), values

    return parse


def etree_build(correction, ipoc_text: str) -> bytes:
    """Baseline: building the reply as an element tree."""
    root = ElementTree.Element("Sen", Type="ImFree")
    ElementTree.SubElement(root, "AKorr", {axis_name(joint): f"{v:.6f}" for joint, v in zip(JOINT_NUMBERS, correction)})
    ElementTree.SubElement(root, "Stop").text = "0"
    ElementTree.SubElement(root, "Settled").text = "1"
    ElementTree.SubElement(root, "IPOC").text = ipoc_text
    return ElementTree.tostring(root)


def time_calls(function: Callable[[], object], iterations: int) -> np.ndarray:
    """Per-call durations in microseconds."""
    return time_interleaved({"f": function}, iterations)["f"]


def time_interleaved(
    cases: dict[str, Callable[[], object]], iterations: int, block: int = 250
) -> dict[str, np.ndarray]:
    """Per-call durations (us) of several cases, measured in alternating blocks so that
    load changes on a shared machine hit every case alike."""
    for function in cases.values():
        for _ in range(min(500, iterations)):
            function()
    samples = {name: np.empty(iterations, dtype=np.int64) for name in cases}
    clock = time.perf_counter_ns
    gc.disable()
    try:
        for first in range(0, iterations, block):
            last = min(iterations, first + block)
            for name, function in cases.items():
                out = samples[name]
                for index in range(first, last):
                    start = clock()
                    function()
                    out[index] = clock() - start
    finally:
        gc.enable()
    return {name: values / 1000.0 for name, values in samples.items()}


def summarize(name: str, size_bytes: int, samples_us: np.ndarray) -> dict:
    return {
        "name": name,
        "bytes": size_bytes,
        "iterations": int(samples_us.size),
        "p50_us": round(float(np.percentile(samples_us, 50)), 2),
        "p99_us": round(float(np.percentile(samples_us, 99)), 2),
        "mean_us": round(float(samples_us.mean()), 2),
        "min_us": round(float(samples_us.min()), 2),
    }


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark, print a table, write JSON."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int, default=20000)
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args(argv)

    packets = {"reference_249B": REFERENCE_PACKET, "deploy_config_444B": deploy_packet(), "full_700B": full_packet()}
    expat_parse = make_expat_parse()
    rows = []
    for label, packet in packets.items():
        fast = RobParser()
        fast.prepare(packet)
        generic = RobParser(learn=False)
        expected = fast.parse(packet)
        assert generic.parse(packet) == expected and parse_rob(packet) == expected
        assert etree_parse(packet)[0] == expected.ipoc == expat_parse(packet)[0]
        cases = {
            f"parse_rob[{label}] (learned layout)": lambda p=packet: fast.parse(p),
            f"parse_rob[{label}] (generic scanner)": lambda p=packet: generic.parse(p),
            f"parse_rob[{label}] (first datagram: generic + learning)": lambda p=packet: RobParser().parse(p),
            f"baseline ElementTree[{label}]": lambda p=packet: etree_parse(p),
            f"baseline pyexpat handlers[{label}]": lambda p=packet: expat_parse(p),
        }
        for name, samples in time_interleaved(cases, args.iterations).items():
            rows.append(summarize(name, len(packet), samples))

    # Worst case the caps allow: DEFAULT_MAX_ELEMENTS user elements with long attribute
    # values up to the 4 KiB size cap (accepted, so the whole generic path runs).
    hostile = b'<Rob Type="KUKA">'
    per_element = (4096 - 40) // (DEFAULT_MAX_ELEMENTS - 1)
    for index in range(DEFAULT_MAX_ELEMENTS - 1):
        head = b'<U%d v="' % index
        hostile += head + b"x" * (per_element - len(head) - 3) + b'"/>'
    hostile += b"<IPOC>1</IPOC></Rob>"
    hostile_parser = RobParser(learn=False)
    assert len(hostile_parser.parse(hostile).user_elements) == DEFAULT_MAX_ELEMENTS - 1
    rows.append(
        summarize(
            f"parse_rob worst case ({DEFAULT_MAX_ELEMENTS} elements, generic)",
            len(hostile),
            time_calls(lambda: hostile_parser.parse(hostile), max(500, args.iterations // 10)),
        )
    )

    builder = SenBuilder(SenLayout("ImFree", stop_tag="Stop", settled_tag="Settled"))
    correction = np.array([0.000123, -0.00035, 0.00002, 0.0, -1.5e-5, 0.0])
    correction_list = correction.tolist()
    reply = builder.build(correction_list, "4208155123", settled=True)
    build_cases = {
        "build_sen SenBuilder (list of float)": lambda: builder.build(correction_list, "4208155123", settled=True),
        "build_sen SenBuilder (numpy array)": lambda: builder.build(correction, "4208155123", settled=True),
        "baseline ElementTree build": lambda: etree_build(correction_list, "4208155123"),
    }
    for name, samples in time_interleaved(build_cases, args.iterations).items():
        rows.append(summarize(name, len(reply), samples))
    rows.append(summarize("timer overhead (empty call)", 0, time_calls(lambda: None, args.iterations)))

    result = {
        "benchmark": "rsi_codec",
        "command": "python -m bench.bench_rsi " + " ".join(argv or sys.argv[1:]),
        "python": sys.version.split()[0],
        "expat": xml.parsers.expat.EXPAT_VERSION,
        "platform": platform.platform(),
        "cpus": os.cpu_count(),
        "load_average": os.getloadavg(),
        "gc_disabled_while_timing": True,
        "rows": rows,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    width = max(len(row["name"]) for row in rows)
    print(f"{'case':<{width}}  bytes    p50 us   p99 us  mean us")
    for row in rows:
        print(
            f"{row['name']:<{width}}  {row['bytes']:5d}  {row['p50_us']:8.2f} {row['p99_us']:8.2f}"
            f" {row['mean_us']:8.2f}"
        )
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
