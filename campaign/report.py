"""Campaign report: results JSON, a markdown table beside the paper's Table 1, and figures.

    paths = write_report(out_dir, {"none": e0, "similarity": e1, "feedback_kriging": e2},
                         extra={"seed": 3, "budget": "shipped"}, trace=trace_columns)

results.json: one entry per condition key with errors_mm (one value per validation point,
in order), mean_mm, max_mm, min_mm, p95_mm, rmse_mm, n; plus the `extra` keys at the top
level (e.g. budget, seed, runtime_s, RSI counters) and "point_names" when given.
table.md: range and mean per condition, with the paper's figures for the keys it has.
Figures: errors_per_point.png (Fig. 5), error_distribution.png, and with a trace
joint_convergence.png (Fig. 4).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
from numpy.typing import ArrayLike

from control.atomic_file import write_text_atomic
from control.registration import error_stats
from campaign.plots import condition_label, plot_error_distribution, plot_errors_per_point, plot_joint_convergence

#: The paper's Table 1 (mm, 100 validation points): (min, max, mean).
PAPER_TABLE = {
    "none": (0.147, 1.125, 0.572),
    "similarity": (0.040, 0.382, 0.164),
    "feedback_kriging": (0.020, 0.167, 0.077),
}


def condition_results(errors_by_condition: Mapping[str, ArrayLike]) -> dict[str, dict[str, Any]]:
    """Per condition: errors_mm list and error_stats (mean/max/min/p95/rmse, n)."""
    out: dict[str, dict[str, Any]] = {}
    for key, errors in errors_by_condition.items():
        e = np.asarray(errors, dtype=float).reshape(-1)
        if e.size == 0 or not np.all(np.isfinite(e)):
            raise ValueError(f"condition {key!r}: errors must be a non-empty list of finite numbers")
        out[key] = {"errors_mm": e.tolist(), **error_stats(e)}
    return out


def markdown_table(results: Mapping[str, Mapping[str, Any]]) -> str:
    """Range, mean, p95 per condition, with the paper's range and mean where it has one."""
    lines = [
        "| condition | n | range (mm) | mean (mm) | p95 (mm) | paper range | paper mean |",
        "|---|---|---|---|---|---|---|",
    ]
    for key, r in results.items():
        paper = PAPER_TABLE.get(key)
        paper_range = f"[{paper[0]:.3f}, {paper[1]:.3f}]" if paper else ""
        paper_mean = f"{paper[2]:.3f}" if paper else ""
        lines.append(
            f"| {condition_label(key)} (`{key}`) | {r['n']} | "
            f"[{r['min_mm']:.3f}, {r['max_mm']:.3f}] | {r['mean_mm']:.3f} | "
            f"{r['p95_mm']:.3f} | {paper_range} | {paper_mean} |"
        )
    return "\n".join(lines) + "\n"


def write_report(
    out_dir: str | Path,
    errors_by_condition: Mapping[str, ArrayLike],
    *,
    point_names: Sequence[str] | None = None,
    extra: Mapping[str, Any] | None = None,
    trace: Mapping[str, np.ndarray] | None = None,
    trace_pose: int = 0,
    tolerance_deg: float = 0.0005,
    coarse_threshold_deg: float = 0.01,
    trace_cycle_s: float | None = None,
) -> dict[str, Path]:
    """Write results.json, table.md and the figures to out_dir; returns their paths."""
    if not errors_by_condition:
        raise ValueError("no conditions to report")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    results = condition_results(errors_by_condition)
    sizes = {k: r["n"] for k, r in results.items()}
    if point_names is not None and any(n != len(point_names) for n in sizes.values()):
        raise ValueError(f"{len(point_names)} point names but conditions have {sizes} errors")
    document: dict[str, Any] = dict(results)
    if point_names is not None:
        document["point_names"] = list(point_names)
    for key, value in (extra or {}).items():
        if key in results:
            raise ValueError(f"extra key {key!r} clashes with a condition key")
        document[key] = value
    paths = {"results": out / "results.json", "table": out / "table.md"}
    write_text_atomic(paths["results"], json.dumps(document, indent=2) + "\n")
    write_text_atomic(paths["table"], markdown_table(results))
    paths["errors_per_point"] = plot_errors_per_point(errors_by_condition, out / "errors_per_point.png")
    paths["error_distribution"] = plot_error_distribution(errors_by_condition, out / "error_distribution.png")
    if trace is not None:
        paths["joint_convergence"] = plot_joint_convergence(
            trace,
            out / "joint_convergence.png",
            pose=trace_pose,
            tolerance_deg=tolerance_deg,
            coarse_threshold_deg=coarse_threshold_deg,
            cycle_s=trace_cycle_s,
        )
    return paths
