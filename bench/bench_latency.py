"""RSI latency: the full gateway against the floor of this machine, in one run.

The emulated controller sends <Rob> every 4 ms on absolute deadlines, in its own process:
(a) to the full gateway: three grating joints on live driver paths (E201 over a pty,
    CiA 406 through the CAN hub, Modbus over TCP), armed, tracing on;
(b) to a bare responder that only swaps the IPOC into a fixed reply (the floor).
The two alternate in blocks, so drift of a shared VM hits both alike. The encoder emulators
run during both, so the machine carries the same load.

Reports, per side: service time (receive to send inside the responder) and round trip (the
controller's send to the reply's kernel arrival) as p50/p99/p99.9/max, late replies
(> 4 ms) and the ratios gateway/floor.

    python -m bench.bench_latency [--seconds 60] [--block-s 15]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import re
import socket
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.common import percentiles_us, write_result
from control.joints import joint_index
from control.robot_description import KR210_HOME_DEG

CYCLE_S = 0.004


def bare_responder(port_queue, stop, result_queue) -> None:
    """Only swaps the IPOC: the least any RSI endpoint in Python can do on this machine."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(0.05)
    port_queue.put(sock.getsockname()[1])
    ipoc = re.compile(rb"<IPOC>(\d+)</IPOC>")
    template = (
        b'<Sen Type="ImFree"><AKorr A1="0.000000" A2="0.000000" A3="0.000000" A4="0.000000" '
        b'A5="0.000000" A6="0.000000"/><Stop>0</Stop><Settled>0</Settled><IPOC>%s</IPOC></Sen>'
    )
    service = []
    buffer = bytearray(65536)
    while not stop.is_set():
        try:
            size, address = sock.recvfrom_into(buffer)
        except socket.timeout:
            continue
        start = time.monotonic_ns()
        match = ipoc.search(buffer, 0, size)
        if match:
            sock.sendto(template % match.group(1), address)
            service.append(time.monotonic_ns() - start)
    sock.close()
    result_queue.put(service)


def controller_block(ethernet_config: str, port: int, seconds: float, result_queue) -> None:
    """One RSI session of `seconds` at 4 ms wall clock against 127.0.0.1:port."""
    from rsi.ethernet_config import load_ethernet_config
    from sim_devices.robot_rsi import EmulatedRobotController, RobotRsiSettings

    settings = RobotRsiSettings(
        gateway_host="127.0.0.1",
        gateway_port=port,
        cycle_s=CYCLE_S,
        lockstep=False,
        record_round_trips=True,
        timeout_count=10**9,
        ipoc_start=int(time.time() * 1000) % 10**9,
    )
    with EmulatedRobotController(load_ethernet_config(ethernet_config), settings) as controller:
        stats = controller.run_cycles(int(seconds / CYCLE_S))
    result_queue.put(
        {
            "cycles": stats.cycles,
            "late": stats.late,
            "faulty": stats.faulty,
            "overruns": stats.send_overruns,
            "round_trip_ns": list(stats.round_trip_ns),
        }
    )


def encoder_farm(ready_queue, stop) -> None:
    """The three grating paths at fixed angles, as their own process (like real adapters)."""
    from sim_devices.cell import CellSpec, EmulatedCell

    with EmulatedCell(
        CellSpec(
            gateway_port=1,
            paths={1: "e201-pty", 2: "cia406", 3: "modbus"},
            angle_source_factory=lambda joint, _c: lambda a=KR210_HOME_DEG[joint_index(joint)]: a,
        )
    ) as cell:
        ready_queue.put(cell.encoders)
        while not stop.is_set():
            time.sleep(0.1)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=60.0, help="per side")
    parser.add_argument("--block-s", type=float, default=15.0)
    args = parser.parse_args()
    from gateway.ops.supervisor import Gateway
    from gateway.trace.read import read_trace

    ctx = mp.get_context("spawn")
    tmp = Path(tempfile.mkdtemp(prefix="hilgw-bench-latency-"))
    stop = ctx.Event()
    farm_ready = ctx.Queue()
    farm = ctx.Process(target=encoder_farm, args=(farm_ready, stop), daemon=True)
    farm.start()
    encoders = farm_ready.get(timeout=60)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        gateway_port = probe.getsockname()[1]
    xml = (Path(__file__).resolve().parent.parent / "deploy/krl/RSI_EthernetConfig.xml").read_text()
    xml = re.sub(r"<PORT>[^<]*</PORT>", f"<PORT>{gateway_port}</PORT>", xml)
    xml = re.sub(r"<IP_NUMBER>[^<]*</IP_NUMBER>", "<IP_NUMBER>127.0.0.1</IP_NUMBER>", xml)
    (tmp / "RSI_EthernetConfig.xml").write_text(xml)
    lines = [
        "[rsi]",
        f'ethernet_config = "{tmp / "RSI_EthernetConfig.xml"}"',
        'listen = "127.0.0.1"',
        f"port = {gateway_port}",
        'robot_ip = "127.0.0.1"',
        "cycle_ms = 4",
        "",
        "[control]",
        'mode = "feedback"',
        "",
        "[trace]",
        f'dir = "{tmp / "traces"}"',
        "",
    ]
    for entry in encoders:
        lines.append("[[encoders]]")
        lines += [f"{k} = {v!r}".replace("'", '"') if isinstance(v, str) else f"{k} = {v}" for k, v in entry.items()]
        lines.append("")
    (tmp / "cell.toml").write_text("\n".join(lines))
    gateway = Gateway(str(tmp / "cell.toml"), arm=True, log=lambda m: None)
    gateway.start()
    port_queue, responder_results = ctx.Queue(), ctx.Queue()
    responder_stop = ctx.Event()
    responder = ctx.Process(target=bare_responder, args=(port_queue, responder_stop, responder_results), daemon=True)
    responder.start()
    floor_port = port_queue.get(timeout=30)
    runs = {"gateway": [], "floor": []}
    n_blocks = max(1, int(round(args.seconds / args.block_s)))
    try:
        for block in range(n_blocks):
            for side, port in (("floor", floor_port), ("gateway", gateway_port)):
                results = ctx.Queue()
                controller = ctx.Process(
                    target=controller_block, args=(str(tmp / "RSI_EthernetConfig.xml"), port, args.block_s, results)
                )
                controller.start()
                runs[side].append(results.get(timeout=args.block_s * 4 + 60))
                controller.join()
                print(
                    f"block {block + 1}/{n_blocks} {side}: {runs[side][-1]['cycles']} cycles, "
                    f"late {runs[side][-1]['late']}",
                    flush=True,
                )
    finally:
        responder_stop.set()
        floor_service = responder_results.get(timeout=30)
        responder.join(10)
        status = gateway.read_status()
        gateway.stop()
        stop.set()
        farm.join(10)
    trace = read_trace(tmp / "traces")
    gateway_service = trace["service_ns"]

    def side(name: str, service_ns) -> dict:
        blocks = runs[name]
        rtt = np.concatenate([np.asarray(b["round_trip_ns"], dtype=np.int64) for b in blocks])
        return {
            "cycles": sum(b["cycles"] for b in blocks),
            "late": sum(b["late"] for b in blocks),
            "faulty": sum(b["faulty"] for b in blocks),
            "controller_overruns": sum(b["overruns"] for b in blocks),
            "service_time": percentiles_us(service_ns),
            "round_trip": percentiles_us(rtt),
        }

    result = {
        "cycle_ms": 4,
        "seconds_per_side": n_blocks * args.block_s,
        "blocks_per_side": n_blocks,
        "gateway": side("gateway", gateway_service),
        "floor": side("floor", floor_service),
        "gateway_counters": status.counters if status else {},
    }
    g, f = result["gateway"], result["floor"]
    result["ratios_gateway_over_floor"] = {
        f"{what}_{p}": round(g[what][p] / f[what][p], 2) if f[what].get(p) else None
        for what in ("service_time", "round_trip")
        for p in ("p50_us", "p99_us", "p99_9_us", "max_us")
    }
    path = write_result("latency", result)
    print(
        f"{'side':<9}{'cycles':>8}{'late':>6}{'faulty':>7} | {'service p50/p99/p99.9/max us':>32} | "
        f"{'round trip p50/p99/p99.9/max us':>34}"
    )
    for name in ("floor", "gateway"):
        r = result[name]
        s, t = r["service_time"], r["round_trip"]
        print(
            f"{name:<9}{r['cycles']:>8}{r['late']:>6}{r['faulty']:>7} | "
            f"{s['p50_us']:>7} {s['p99_us']:>7} {s['p99_9_us']:>8} {s['max_us']:>8} | "
            f"{t['p50_us']:>7} {t['p99_us']:>7} {t['p99_9_us']:>8} {t['max_us']:>9}"
        )
    print("ratios gateway/floor:", result["ratios_gateway_over_floor"])
    print(f"written to {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
