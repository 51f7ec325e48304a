"""Two commits side by side in one run: the RSI codec and the gateway's latency, A B A B.

    python -m bench.ab --base 6644d95^ [--rounds 2] [--latency-seconds 40]

A shared 2-core VM drifts by tens of percent within minutes (the stdlib XML baseline of
bench_rsi moved 60 % between two runs a minute apart), so one run per side compares the
machine, not the code. This script checks the base commit out into a temporary worktree and
alternates the two trees round by round, each with its own benchmark scripts and the same
interpreter. For bench_rsi it also reports each case relative to the pyexpat baseline of the
same run, which drifts with the machine and is the same code on both sides.

Writes bench/results/ab.json: per round and side the raw figures, and the medians of the
ratios B/A.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

from bench.common import write_result

REPO = Path(__file__).resolve().parents[1]
CONTROL_ROW = "baseline pyexpat handlers"


def _run_rsi(tree: Path, out: Path) -> dict[str, Any]:
    subprocess.run(
        [sys.executable, "-m", "bench.bench_rsi", "--out", str(out)],
        cwd=tree,
        env=_env(tree),
        check=True,
        stdout=subprocess.DEVNULL,
    )
    return json.loads(out.read_text())


def _run_latency(tree: Path, seconds: float) -> dict[str, Any]:
    subprocess.run(
        [sys.executable, "-m", "bench.bench_latency", "--seconds", str(seconds), "--block-s", str(seconds / 4)],
        cwd=tree,
        env=_env(tree),
        check=True,
        stdout=subprocess.DEVNULL,
    )
    return json.loads((tree / "bench" / "results" / "latency.json").read_text())


def _env(tree: Path) -> dict[str, str]:
    import os

    return {**os.environ, "PYTHONPATH": str(tree)}


def _relative_to_control(rows: list[dict[str, Any]]) -> dict[str, float]:
    """p50 of each parse case over the p50 of the same datagram's pyexpat baseline."""
    controls = {r["name"].split("[")[1].split("]")[0]: r["p50_us"] for r in rows if r["name"].startswith(CONTROL_ROW)}
    relative = {}
    for row in rows:
        if row["name"].startswith("parse_rob[") and "]" in row["name"]:
            datagram = row["name"].split("[")[1].split("]")[0]
            if datagram in controls:
                relative[row["name"]] = row["p50_us"] / controls[datagram]
    return relative


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--base", required=True, help="the A side: a commit, e.g. 6644d95^ (B is this tree)")
    parser.add_argument("--rounds", type=int, default=2, help="A B rounds (default 2)")
    parser.add_argument("--latency-seconds", type=float, default=40.0, help="per side and round (default 40)")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="hilgw-ab-") as tmp:
        base_tree = Path(tmp) / "base"
        subprocess.run(["git", "worktree", "add", "-q", "--detach", str(base_tree), args.base], cwd=REPO, check=True)
        try:
            rounds: list[dict[str, Any]] = []
            for number in range(1, args.rounds + 1):
                entry: dict[str, Any] = {}
                for side, tree in (("A", base_tree), ("B", REPO)):
                    print(f"round {number}/{args.rounds}, side {side}: bench_rsi, bench_latency", file=sys.stderr)
                    rsi = _run_rsi(tree, Path(tmp) / f"rsi_{side}{number}.json")
                    latency = _run_latency(tree, args.latency_seconds)
                    entry[side] = {
                        "rsi_p50_p99_us": {r["name"]: (r["p50_us"], r["p99_us"]) for r in rsi["rows"]},
                        "rsi_relative_to_pyexpat": _relative_to_control(rsi["rows"]),
                        "gateway_service_time": latency["gateway"]["service_time"],
                        "floor_service_time": latency["floor"]["service_time"],
                        "gateway_late": latency["gateway"]["late"],
                    }
                rounds.append(entry)
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", str(base_tree)], cwd=REPO, check=False)

    def median_ratio(pick: Any) -> float:
        return statistics.median(pick(r["B"]) / pick(r["A"]) for r in rounds)

    names = list(rounds[0]["A"]["rsi_relative_to_pyexpat"])
    summary = {
        "service_time_p50_B_over_A": median_ratio(lambda s: s["gateway_service_time"]["p50_us"]),
        "service_time_p99_B_over_A": median_ratio(lambda s: s["gateway_service_time"]["p99_us"]),
        "rsi_relative_p50_B_over_A": {
            name: median_ratio(lambda s, n=name: s["rsi_relative_to_pyexpat"][n])
            for name in names
            if name in rounds[0]["B"]["rsi_relative_to_pyexpat"]
        },
    }
    path = write_result("ab", {"base": args.base, "rounds": rounds, "summary": summary})
    print(json.dumps(summary, indent=2))
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
