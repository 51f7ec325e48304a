"""`hilgw trace plot`: PNG figures of a cycle trace that a commissioning engineer can read.

The x axis is robot time by default: RSI cycles (from the IPOC) times the sidecar's cycle_ms,
so a lockstep trace, whose cycles take what the stack needs, shows seconds a robot would
live; `--time wall` draws the receive clock. Each figure's axis label says which.

Two kinds of figure:
* the overview (`plot_overview`): per-joint error with the tolerance band and the coarse
  threshold, corrections against their limits with clamps marked, gateway state, the robot's
  Delay and the gateway's late counter over time, and the service-time histogram with the
  cycle deadline;
* one pose (`plot_pose_convergence`): the joint errors after the K-th arrival, linear and on
  a log scale, so the coarse phase (constant step) and the fine PD phase are both visible,
  as in Fig. 4 of the paper.

Uses matplotlib's object API with the Agg canvas (no pyplot, no global backend switch), so it
runs headless and inside other programs. Limits come from the cell file named in the trace's
sidecar when it is still there; options override them.

Why one module past 500 lines: both figures share the trace loading, the limits lookup and
the panel helpers.
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Patch

from control.joints import JOINT_NUMBERS, checked_joint_number
from gateway.loop.safety import Clamp
from gateway.loop.states import GatewayState
from gateway.trace.read import TraceReadError, read_sidecar, segment_files
from gateway.trace.schema import TraceFlags
from gateway.trace import window

SLOW_SERVICE_MS = (
    2.0  # the loop's `late` counter counts service times above this (gateway.loop.after_reply.SLOW_SERVICE_NS)
)
DPI = 90  # with these figure sizes: readable text, PNGs well under 200 KB
#: x axis of the plots: robot time (RSI cycles x cycle_ms) or the wall-clock receive time.
TIME_BASES = ("robot", "wall")
#: An IPOC advance up to this many cycles is counted as elapsed robot time (a pause with the
#: IPOC running on); a larger one is a new session's IPOC and counts as the records in between.
MAX_IPOC_GAP_CYCLES = 100_000
#: Offsets (points below the top of the joint-error panel) of the rows the "pose k" labels
#: are staggered over; a label that fits in no row is left out (its dotted line stays).
POSE_LABEL_ROWS_PT = (-12, -23, -34)
LABEL_GAP_PX = 2.0
#: Colour of each joint number (A1 first), the same in every figure.
JOINT_COLOURS = dict(zip(JOINT_NUMBERS, ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown")))
STATE_COLOURS = {
    GatewayState.PASSIVE: "#d9d9d9",
    GatewayState.ARMED: "#b7e4b0",
    GatewayState.DEGRADED: "#ffe08a",
    GatewayState.LOST: "#9ecae1",
    GatewayState.FAULT: "#f4a6a6",
}


@dataclass(frozen=True)
class PlotLimits:
    """The numbers the plots draw as bands and lines, and where they came from."""

    tolerance_deg: float = 0.0005
    coarse_threshold_deg: float = 0.01
    step_deg: float = 0.005
    total_deg: float = 0.5
    cycle_ms: float = 4.0
    source: str = "defaults"


# --------------------------------------------------------------------------------------
# Reading what the plots need


def limits_for_trace(directory: str | Path) -> PlotLimits:
    """Limits from the cell file the sidecar names (if it still loads), else the defaults.

    The cycle time comes from the sidecar itself, which always records it.
    """
    limits = PlotLimits()
    path = Path(directory)
    files = [path] if path.is_file() else segment_files(path)
    sidecar = read_sidecar(files[0]) if files else None
    if not sidecar:
        return limits
    cycle_ms = sidecar.get("cycle_ms") or (sidecar.get("meta") or {}).get("cycle_ms")
    if isinstance(cycle_ms, (int, float)) and cycle_ms > 0:
        limits = replace(limits, cycle_ms=float(cycle_ms), source="sidecar (cycle) + defaults")
    config_file = (sidecar.get("meta") or {}).get("config_file")
    if config_file and Path(config_file).is_file():
        from drivers.options import ConfigError
        from gateway.config import load_config

        try:
            config = load_config(config_file)
        except (ConfigError, OSError, ValueError):
            return limits
        limits = replace(
            limits,
            tolerance_deg=config.control.tolerance_deg,
            coarse_threshold_deg=config.control.coarse_threshold_deg,
            step_deg=config.limits.step_deg,
            total_deg=config.limits.total_deg,
            source=f"cell file {config_file}",
        )
    return limits


def grating_joints(trace: Mapping[str, np.ndarray]) -> list[int]:
    """Joints (1..6) that have grating columns in the trace."""
    return sorted(int(name[1]) for name in trace if name.startswith("j") and name.endswith(".error_deg"))


def time_axis_s(trace: Mapping[str, np.ndarray]) -> np.ndarray:
    """Wall seconds since the first record, from the monotonic receive time."""
    recv = trace["recv_ns"].astype(np.int64)
    return (recv - recv[0]) / 1e9 if len(recv) else np.zeros(0)


def cycles_since_start(trace: Mapping[str, np.ndarray]) -> np.ndarray:
    """RSI cycles from the first record to each record (0 for the first).

    One IPOC step is the commonest positive IPOC difference (+1 in the emulator, +cycle_ms on
    a KRC whose IPOC is a millisecond clock, docs/rsi-sessions.md). A difference that is a whole
    number of steps, up to MAX_IPOC_GAP_CYCLES, is that many cycles: missed packets and an
    RSI_OFF/RSI_ON pause with the IPOC running on keep their length. Any other difference (an
    IPOC restart or jump at a new session, a duplicate) counts as the records in between (the
    seq difference, at least 1), as does every step of a trace without an `ipoc` column.
    """
    seq = trace["seq"].astype(np.int64)
    if len(seq) < 2:
        return np.zeros(len(seq))
    steps = np.maximum(np.diff(seq), 1)
    if "ipoc" in trace:
        ipoc_steps = np.diff(trace["ipoc"].astype(np.int64))
        positive = ipoc_steps[ipoc_steps > 0]
        if len(positive):
            values, counts = np.unique(positive, return_counts=True)
            one_cycle = int(values[np.argmax(counts)])
            whole = (ipoc_steps > 0) & (ipoc_steps % one_cycle == 0) & (ipoc_steps <= one_cycle * MAX_IPOC_GAP_CYCLES)
            steps = np.where(whole, ipoc_steps // one_cycle, steps)
    return np.concatenate(([0], np.cumsum(steps))).astype(np.float64)


def trace_time_s(trace: Mapping[str, np.ndarray], time_base: str, cycle_ms: float | None) -> np.ndarray:
    """The x axis of the plots: "robot" = RSI cycles x cycle_ms, "wall" = the receive clock.

    Robot time is what a cell lives in: in lockstep a 12 ms cycle takes what the stack needs,
    so wall seconds say nothing about settle times. Raises ValueError for an unknown base or
    robot time without a positive cycle_ms.
    """
    if time_base == "wall":
        return time_axis_s(trace)
    if time_base != "robot":
        raise ValueError(f"time base {time_base!r}: expected one of {', '.join(TIME_BASES)}")
    if not (cycle_ms and cycle_ms > 0):
        raise ValueError(f"robot time needs the RSI cycle: cycle_ms {cycle_ms!r}, expected a positive number of ms")
    return cycles_since_start(trace) * (cycle_ms / 1000.0)


def time_label(time_base: str, cycle_ms: float | None, since: str) -> str:
    """Axis label naming the time base, e.g. "robot time since arrival [s] (RSI cycles x 12 ms)"."""
    if time_base == "robot":
        return f"robot time since {since} [s]   (RSI cycles × {cycle_ms:g} ms)"
    return f"wall time since {since} [s]   (receive clock" + (f"; {cycle_ms:g} ms RSI cycle)" if cycle_ms else ")")


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) ranges where a boolean array is True."""
    edges = np.diff(np.concatenate(([0], mask.astype(np.int8), [0])))
    return list(zip(np.flatnonzero(edges == 1).tolist(), np.flatnonzero(edges == -1).tolist()))


def arrival_runs(trace: Mapping[str, np.ndarray]) -> list[tuple[int, int]]:
    """[start, end) row ranges where the gateway saw the robot standing at a pose (flags bit 1)."""
    return _runs((trace["flags"].astype(np.int64) & TraceFlags.ARRIVED) != 0)


def _check_joints(trace: Mapping[str, np.ndarray], joints: Sequence[int] | None) -> list[int]:
    available = grating_joints(trace)
    if not joints:
        return available
    missing = [j for j in joints if j not in available]
    if missing:
        raise ValueError(f"joint(s) {missing}: the trace has grating columns only for joints {available}")
    return list(joints)


def _place_without_overlap(figure: Figure, labels: Sequence[Any]) -> None:
    """Stagger labels over POSE_LABEL_ROWS_PT so none overlaps another; hide those that fit nowhere.

    Measures the real text extents on the laid-out figure; savefig lays it out the same way
    (same size and dpi), so they stay apart in the PNG.
    """
    if not labels:
        return
    canvas = FigureCanvasAgg(figure)
    figure.draw_without_rendering()  # runs the layout; no pixels
    renderer = canvas.get_renderer()
    placed: list[Any] = []
    for label in labels:
        for row_pt in POSE_LABEL_ROWS_PT:
            label.set_position((label.xyann[0], row_pt))
            # measured while visible (hidden text has no extent), with a gap so neighbours do not touch
            box = label.get_window_extent(renderer).padded(LABEL_GAP_PX)
            if not any(box.overlaps(other) for other in placed):
                placed.append(box)
                break
        else:
            label.set_visible(False)


def _save(figure: Figure, out_path: str | Path, dpi: int = DPI) -> Path:
    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(figure)
    figure.savefig(out, dpi=dpi)
    return out


# --------------------------------------------------------------------------------------
# One pose: the paper's Fig. 4


def plot_pose_convergence(
    trace: Mapping[str, np.ndarray],
    pose_index: int,
    joints: Sequence[int] | None,
    tolerance_deg: float,
    out_path: str | Path,
    *,
    coarse_threshold_deg: float | None = 0.01,
    cycle_ms: float | None = None,
    dpi: int = DPI,
    time_base: str | None = None,
) -> Path:
    """Joint error convergence at one pose: the `pose_index`-th arrival (0-based) of the trace.

    `time_base` "robot" (the default when `cycle_ms` is given) draws RSI cycles x cycle_ms,
    "wall" (the default without it) the receive clock.

    Top: error in mdeg on a linear scale with the tolerance band; bottom: |error| on a log
    scale with the tolerance and the coarse threshold, where the coarse phase shows as a
    straight descent and the PD phase as the bend into the band. A dotted line marks the
    first settled cycle. Returns the PNG's path. Raises ValueError for a pose the trace lacks.
    """
    runs = arrival_runs(trace)
    if not 0 <= pose_index < len(runs):
        raise ValueError(
            f"pose index {pose_index} (arrival {pose_index + 1}): the trace has {len(runs)} "
            f"arrival(s) (runs of flags bit 1), expected index 0..{len(runs) - 1}"
        )
    joints = _check_joints(trace, joints)
    start, end = runs[pose_index]
    time_base = time_base or ("robot" if cycle_ms else "wall")
    time_s = trace_time_s(trace, time_base, cycle_ms)
    t = time_s[start:end] - time_s[start]
    settled = (trace["flags"][start:end].astype(np.int64) & TraceFlags.SETTLED) != 0
    aspos = [float(trace[f"aspos.a{j}_deg"][start]) for j in joints if f"aspos.a{j}_deg" in trace]
    tol_mdeg = tolerance_deg * 1000.0

    figure = Figure(figsize=(10.0, 7.0), dpi=dpi, layout="constrained")
    linear, logarithmic = figure.subplots(2, 1, sharex=True, height_ratios=(1.0, 1.2))
    pose_text = ", ".join(f"A{j} {v:.2f}" for j, v in zip(joints, aspos))
    figure.suptitle(f"Pose {pose_index + 1}: joint error convergence after arrival ({pose_text} deg)", fontsize=12)
    linear.axhspan(-tol_mdeg, tol_mdeg, color="tab:green", alpha=0.18, label=f"tolerance ±{tol_mdeg:.2g} mdeg")
    floor_mdeg = tol_mdeg / 20.0
    coarse = np.zeros(end - start, dtype=bool)  # some joint still in the coarse phase
    for joint in joints:
        error_mdeg = trace[f"j{joint}.error_deg"][start:end] * 1000.0
        colour = JOINT_COLOURS[joint]
        linear.plot(t, error_mdeg, color=colour, lw=1.4, label=f"A{joint}")
        magnitude = np.abs(error_mdeg)
        logarithmic.plot(t, np.maximum(magnitude, floor_mdeg), color=colour, lw=1.4, label=f"A{joint}")
        if coarse_threshold_deg:
            above = magnitude >= coarse_threshold_deg * 1000.0
            switches = np.flatnonzero(above[:-1] & ~above[1:]) + 1
            logarithmic.plot(t[switches], magnitude[switches], "o", color=colour, ms=5)
            coarse = coarse | above
    logarithmic.axhline(tol_mdeg, color="tab:green", lw=1.2, ls="--", label=f"tolerance {tol_mdeg:.2g} mdeg")
    if coarse_threshold_deg:
        threshold_mdeg = coarse_threshold_deg * 1000.0
        logarithmic.axhline(
            threshold_mdeg,
            color="0.35",
            lw=1.0,
            ls="-.",
            label=f"coarse → fine at {threshold_mdeg:.3g} mdeg (dots: switch)",
        )
        for sign in (1, -1):
            linear.axhline(sign * threshold_mdeg, color="0.35", lw=0.8, ls="-.")
    for k, (a, b) in enumerate(_runs(coarse)):
        logarithmic.axvspan(
            t[a],
            t[min(b, len(t) - 1)],
            color="0.85",
            lw=0,
            zorder=0,
            label="coarse phase (a joint above the threshold)" if k == 0 else None,
        )
    if settled.any():
        first = t[int(np.argmax(settled))]
        for axis in (linear, logarithmic):
            axis.axvline(first, color="black", lw=1.0, ls=":")
        logarithmic.annotate(
            f"Settled at {first:.2f} s ({time_base} time)",
            (first, tol_mdeg),
            xytext=(-6, 10),
            ha="right",
            textcoords="offset points",
            fontsize=9,
        )
    logarithmic.set_yscale("log")
    logarithmic.set_ylim(bottom=floor_mdeg * 0.8)
    linear.set_ylabel("error (target − grating) [mdeg]")
    logarithmic.set_ylabel("|error| [mdeg], log")
    logarithmic.set_xlabel(time_label(time_base, cycle_ms, "arrival"))
    linear.legend(loc="upper right", fontsize=9, ncols=2)
    logarithmic.legend(loc="upper right", fontsize=9)
    for axis in (linear, logarithmic):
        axis.grid(True, which="major", alpha=0.35)
    return _save(figure, out_path, dpi)


# --------------------------------------------------------------------------------------
# The overview


def _state_background(axis: Any, time_s: np.ndarray, state: np.ndarray) -> list[Patch]:
    """Shade the axis by gateway state; returns legend handles for the states present."""
    present = []
    edges = np.flatnonzero(np.diff(state.astype(np.int64))) + 1
    bounds = np.concatenate(([0], edges, [len(state)]))
    for a, b in zip(bounds[:-1], bounds[1:]):
        code = int(state[a])
        try:
            s = GatewayState(code)
        except ValueError:
            continue
        right = time_s[b] if b < len(time_s) else time_s[-1]
        axis.axvspan(time_s[a], right, color=STATE_COLOURS[s], lw=0, zorder=0)
        if s not in present:
            present.append(s)
    return [Patch(color=STATE_COLOURS[s], label=s.name) for s in sorted(present)]


def plot_overview(
    trace: Mapping[str, np.ndarray],
    limits: PlotLimits,
    out_path: str | Path,
    joints: Sequence[int] | None = None,
    title: str = "",
    dpi: int = DPI,
    time_base: str = "robot",
) -> Path:
    """The whole trace on one page (see the module docstring); returns the PNG's path.

    `time_base`: "robot" (RSI cycles x limits.cycle_ms) or "wall" (the receive clock).
    """
    return _save(overview_figure(trace, limits, joints, title, dpi, time_base), out_path, dpi)


def overview_figure(
    trace: Mapping[str, np.ndarray],
    limits: PlotLimits,
    joints: Sequence[int] | None = None,
    title: str = "",
    dpi: int = DPI,
    time_base: str = "robot",
) -> Figure:
    """The overview as a Figure on an Agg canvas, drawn once so the pose labels are placed."""
    joints = _check_joints(trace, joints)
    if len(trace["seq"]) < 2:
        raise ValueError(f"the trace has {len(trace['seq'])} record(s): nothing to plot")
    time_s = trace_time_s(trace, time_base, limits.cycle_ms)
    state = trace["state"]
    tol_mdeg = limits.tolerance_deg * 1000.0
    figure = Figure(figsize=(11.0, 12.5), dpi=dpi, layout="constrained")
    grid = figure.add_gridspec(4, 1, height_ratios=(3.0, 2.4, 1.8, 2.0))
    error_axis = figure.add_subplot(grid[0])
    corr_axis = figure.add_subplot(grid[1], sharex=error_axis)
    delay_axis = figure.add_subplot(grid[2], sharex=error_axis)
    hist_axis = figure.add_subplot(grid[3])
    figure.suptitle(
        title
        or f"Cycle trace: {len(time_s)} cycles, {time_s[-1]:.1f} s {time_base} time, {limits.cycle_ms:g} ms RSI cycle",
        fontsize=13,
    )

    # 1. Error convergence: |error| on a log scale shows the coarse phase (tens of mdeg) and the
    # band (below 1 mdeg) together; the sign is in the pose plot.
    floor_mdeg = tol_mdeg / 20.0
    error_axis.axhspan(
        floor_mdeg * 0.5, tol_mdeg, color="tab:green", alpha=0.22, lw=0, label=f"inside tolerance {tol_mdeg:.2g} mdeg"
    )
    threshold_mdeg = limits.coarse_threshold_deg * 1000.0
    error_axis.axhline(
        threshold_mdeg, color="0.35", lw=0.9, ls="-.", label=f"coarse threshold {threshold_mdeg:.3g} mdeg"
    )
    for joint in joints:
        magnitude = np.abs(trace[f"j{joint}.error_deg"]) * 1000.0
        error_axis.plot(
            time_s, np.maximum(magnitude, floor_mdeg), color=JOINT_COLOURS[joint], lw=0.9, label=f"A{joint}"
        )
    settled = (trace["flags"].astype(np.int64) & TraceFlags.SETTLED) != 0
    for a, b in _runs(settled):
        error_axis.axvspan(time_s[a], time_s[min(b, len(time_s) - 1)], color="black", alpha=0.12, lw=0)
    pose_labels = []
    for k, (a, _b) in enumerate(arrival_runs(trace)):
        error_axis.axvline(time_s[a], color="0.5", lw=0.8, ls=":")
        pose_labels.append(
            error_axis.annotate(
                f"pose {k + 1}",
                (time_s[a], 1.0),
                xycoords=("data", "axes fraction"),
                xytext=(3, POSE_LABEL_ROWS_PT[0]),
                textcoords="offset points",
                fontsize=8,
                color="0.3",
            )
        )
    error_axis.set_yscale("log")
    error_axis.set_ylim(bottom=floor_mdeg * 0.5)
    error_axis.set_ylabel("|joint error| (target − grating)\n[mdeg], log")
    error_axis.set_title("Joint error at each pose (blank while moving); dotted: arrival, grey: Settled", fontsize=10)
    error_axis.legend(loc="lower right", fontsize=8, ncols=3)

    # 2. Corrections against their limits, clamps marked.
    total_mdeg = limits.total_deg * 1000.0
    corr_axis.axhline(total_mdeg, color="tab:red", lw=1.0, ls="--", label=f"total limit ±{limits.total_deg:g} deg")
    corr_axis.axhline(-total_mdeg, color="tab:red", lw=1.0, ls="--")
    peak_mdeg = 0.0
    for joint in joints:
        corr_mdeg = trace[f"corr.a{joint}_deg"] * 1000.0
        peak_mdeg = max(peak_mdeg, float(np.nanmax(np.abs(corr_mdeg))) if len(corr_mdeg) else 0.0)
        corr_axis.plot(time_s, corr_mdeg, color=JOINT_COLOURS[joint], lw=1.2, label=f"A{joint} correction")
    clamped_any = False
    for joint in joints:
        clamp = trace[f"j{joint}.clamp_flags"].astype(np.int64) if f"j{joint}.clamp_flags" in trace else None
        if clamp is None:
            continue
        for bit, marker in ((Clamp.STEP, "^"), (Clamp.TOTAL, "s"), (Clamp.JOINT_LIMIT, "D"), (Clamp.NONFINITE, "x")):
            hit = np.flatnonzero(clamp & int(bit))
            if len(hit):
                clamped_any = True
                corr_axis.plot(
                    time_s[hit],
                    trace[f"corr.a{joint}_deg"][hit] * 1000.0,
                    marker,
                    ls="none",
                    ms=5,
                    color=JOINT_COLOURS[joint],
                    mec="black",
                    mew=0.6,
                    label=f"A{joint} clamp {bit.name}",
                )
    # Zoom to what happened; the limit lines stay visible as long as they are near.
    span = max(peak_mdeg * 1.3, 5.0 * limits.step_deg * 1000.0)
    corr_axis.set_ylim(-min(span, total_mdeg * 1.1), min(span, total_mdeg * 1.1))
    if span < total_mdeg:
        corr_axis.annotate(
            f"total limit ±{total_mdeg:.0f} mdeg is off this scale",
            (0.005, 0.04),
            xycoords="axes fraction",
            fontsize=8,
            color="tab:red",
        )
    corr_axis.set_ylabel("total correction\n[mdeg]")
    corr_axis.set_title(
        f"Corrections sent (step limit {limits.step_deg * 1000:g} mdeg/cycle); "
        + ("markers: clamps" if clamped_any else "no clamps in this trace"),
        fontsize=10,
    )
    corr_axis.legend(loc="upper left", fontsize=8, ncols=4)

    # 3. State, robot Delay, late counter.
    handles = _state_background(delay_axis, time_s, state)
    delay_axis.step(
        time_s,
        trace["robot_delay"],
        where="post",
        color="tab:red",
        lw=1.4,
        label="robot Delay D (late/faulty replies the robot counted)",
    )
    delay_axis.step(
        time_s,
        trace["late"],
        where="post",
        color="tab:blue",
        lw=1.2,
        label=f"gateway slow cycles (service > {SLOW_SERVICE_MS:g} ms)",
    )
    delay_axis.set_ylabel("count since start")
    delay_axis.set_xlabel(time_label(time_base, limits.cycle_ms, "first record"))
    delay_axis.set_title("Background: gateway state", fontsize=10)
    line_handles, _ = delay_axis.get_legend_handles_labels()
    delay_axis.legend(handles=line_handles + handles, loc="upper left", fontsize=8, ncols=2)
    delay_axis.set_ylim(bottom=0, top=max(1.0, float(max(trace["robot_delay"].max(), trace["late"].max()))) * 1.25)
    delay_axis.set_xlim(time_s[0], time_s[-1])

    # 4. Service-time histogram, log x, deadline marked.
    service_ms = trace["service_ns"].astype(np.float64) / 1e6
    service_ms = service_ms[np.isfinite(service_ms) & (service_ms > 0)]
    deadline_ms = limits.cycle_ms
    low = max(float(service_ms.min()) * 0.7 if len(service_ms) else 0.01, 1e-3)
    high = max(float(service_ms.max()) if len(service_ms) else 1.0, deadline_ms) * 1.5
    bins = np.logspace(math.log10(low), math.log10(high), 60)
    hist_axis.hist(service_ms, bins=bins, color="tab:gray", edgecolor="black", lw=0.3)
    hist_axis.set_xscale("log")
    hist_axis.set_yscale("log")
    hist_axis.axvline(deadline_ms, color="tab:red", lw=1.6, label=f"cycle deadline {deadline_ms:g} ms")
    hist_axis.axvline(SLOW_SERVICE_MS, color="tab:orange", lw=1.2, ls="--", label=f"slow > {SLOW_SERVICE_MS:g} ms")
    if len(service_ms):
        p50, p99 = np.percentile(service_ms, [50, 99])
        over = int(np.count_nonzero(service_ms > deadline_ms))
        hist_axis.set_title(
            f"Service time receive → send: p50 {p50 * 1000:.0f} µs, p99 {p99 * 1000:.0f} µs, "
            f"max {service_ms.max():.2f} ms, {over} over the deadline",
            fontsize=10,
        )
    hist_axis.set_xlabel("service time [ms], log")
    hist_axis.set_ylabel("cycles, log")
    hist_axis.legend(loc="upper right", fontsize=8)
    for axis in (error_axis, corr_axis, delay_axis, hist_axis):
        axis.grid(True, alpha=0.3)
    _place_without_overlap(figure, pose_labels)
    return figure


# --------------------------------------------------------------------------------------
# CLI: hilgw trace plot


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """`hilgw trace plot DIR [--out FILE.png] [--joint N ...] [--pose K] ...`."""
    parser.description = (
        "Plot a cycle trace to PNG: joint error with the tolerance band, corrections against "
        "their limits with clamps, state, robot Delay and late cycles, and the service-time "
        "histogram with the deadline. --pose K adds the error convergence at the K-th pose."
    )
    parser.add_argument("directory", help="trace directory (or one trace-*.csv segment)")
    window.add_arguments(parser)
    parser.add_argument(
        "--out",
        default="trace-overview.png",
        metavar="FILE.png",
        help="overview PNG (default: %(default)s); pose plots go next to it as <name>-pose<K>.png",
    )
    parser.add_argument(
        "--joint",
        type=_joint_number,
        nargs="+",
        action="extend",
        default=None,
        metavar="N",
        help="only these grating joints (default: all in the trace)",
    )
    parser.add_argument(
        "--pose",
        type=int,
        action="append",
        default=None,
        metavar="K",
        help="also plot the K-th arrival at a pose (1 = first); repeatable",
    )
    parser.add_argument(
        "--tolerance-deg",
        type=float,
        default=None,
        help="settle tolerance (default: the trace's cell file, else 0.0005)",
    )
    parser.add_argument(
        "--coarse-threshold-deg",
        type=float,
        default=None,
        help="coarse/fine switch (default: the trace's cell file, else 0.01)",
    )
    parser.add_argument(
        "--total-deg",
        type=float,
        default=None,
        help="total correction limit (default: the trace's cell file, else 0.5)",
    )
    parser.add_argument(
        "--step-deg", type=float, default=None, help="per-cycle step limit (default: the trace's cell file, else 0.005)"
    )
    parser.add_argument("--dpi", type=int, default=DPI, help="resolution (default: %(default)s)")
    parser.add_argument(
        "--time",
        choices=TIME_BASES,
        default="robot",
        dest="time_base",
        help="x axis: robot = RSI cycles x the sidecar's cycle_ms, counted from the IPOC (right for lockstep "
        "traces too); wall = the receive clock (default: %(default)s)",
    )


def _joint_number(text: str) -> int:
    """argparse type of --joint: a joint number 1..6 (A1..A6); 0 is refused, not read as A1."""
    try:
        return checked_joint_number(int(text))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _trace_name(directory: str) -> str:
    path = Path(directory).resolve()
    return f"{path.parent.name}/{path.name}" if path.name == "traces" else path.name


def run(args: argparse.Namespace) -> int:
    """Write the PNGs; exit 2 for a bad directory, window, joint or pose."""
    try:
        trace, _files = window.read_window(args.directory, args.time_from, args.time_to)
        limits = limits_for_trace(args.directory)
    except TraceReadError as exc:
        print(f"trace plot: {exc}", file=sys.stderr)
        return 2
    overrides = {
        name: getattr(args, name)
        for name in ("tolerance_deg", "coarse_threshold_deg", "total_deg", "step_deg")
        if getattr(args, name) is not None
    }
    for name, value in overrides.items():
        if not (value > 0 and math.isfinite(value)):
            print(
                f"trace plot: --{name.replace('_', '-')} {value}: expected a positive number of degrees",
                file=sys.stderr,
            )
            return 2
    if overrides:
        limits = replace(limits, **overrides, source=limits.source + " + options")
    out = Path(args.out)
    if not 30 <= args.dpi <= 600:
        print(f"trace plot: --dpi {args.dpi}: expected 30..600", file=sys.stderr)
        return 2
    bad = [k for k in args.pose or () if k < 1]
    if bad:
        print(f"trace plot: --pose {bad[0]}: expected 1 for the first arrival, 2 for the second, ...", file=sys.stderr)
        return 2
    arrivals = len(arrival_runs(trace))
    beyond = [k for k in args.pose or () if k > arrivals]
    if beyond:  # before writing anything
        print(f"trace plot: --pose {beyond[0]}: the trace has {arrivals} arrival(s) at a pose", file=sys.stderr)
        return 2
    try:
        written = [
            plot_overview(
                trace,
                limits,
                out,
                args.joint,
                title=f"Cycle trace {_trace_name(args.directory)}: "
                f"{len(trace['seq'])} cycles, {limits.cycle_ms:g} ms RSI cycle, {args.time_base} time",
                dpi=args.dpi,
                time_base=args.time_base,
            )
        ]
        for pose in args.pose or ():
            written.append(
                plot_pose_convergence(
                    trace,
                    pose - 1,
                    args.joint,
                    limits.tolerance_deg,
                    out.with_name(f"{out.stem}-pose{pose}{out.suffix or '.png'}"),
                    coarse_threshold_deg=limits.coarse_threshold_deg,
                    cycle_ms=limits.cycle_ms,
                    dpi=args.dpi,
                    time_base=args.time_base,
                )
            )
    except ValueError as exc:
        print(f"trace plot: {exc}", file=sys.stderr)
        return 2
    print(
        f"limits from {limits.source}: tolerance {limits.tolerance_deg:g} deg, coarse threshold "
        f"{limits.coarse_threshold_deg:g} deg, step {limits.step_deg:g} deg, total {limits.total_deg:g} deg"
    )
    for path in written:
        print(f"wrote {path} ({path.stat().st_size // 1024} KB)")
    return 0
