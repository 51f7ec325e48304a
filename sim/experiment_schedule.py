"""The experiment's session scheduler: start each session's process once the sessions it needs are
done and analysed, a few at a time (pinned to the least used CPU), longest remaining chain first;
one progress line per session."""

from __future__ import annotations

import multiprocessing as mp
import os
import queue
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence, TextIO

from sim.experiment_session import SessionResult, SessionSpec, start_session_process


@dataclass
class SessionJob:
    spec: SessionSpec
    after: tuple[str, ...] = ()
    prepare: Callable[[], SessionSpec] | None = None  # builds the spec once `after` are done
    process: Any = None
    done: int = 0
    result: SessionResult | None = None


class ExperimentError(RuntimeError):
    """A stage of the experiment failed; the message names the session and its log."""


class SessionProgress:
    """One line per session (redrawn in place on a terminal), plus plain messages; the
    scheduler and the analysis thread both write through it."""

    def __init__(self, out: TextIO, totals: dict[str, int]) -> None:
        self._lock = threading.RLock()
        self.out = out
        self.totals = dict(totals)
        self.done = {name: 0 for name in totals}
        self.state = {name: "waiting" for name in totals}
        self.tty = out.isatty()
        self._drawn = 0
        self._last_plain: dict[str, int] = {}
        self.started = time.monotonic()

    def update(self, name: str, done: int | None = None, state: str | None = None) -> None:
        with self._lock:
            self._update(name, done, state)

    def _update(self, name: str, done: int | None, state: str | None) -> None:
        if done is not None:
            self.done[name] = done
        if state is not None:
            self.state[name] = state
        if self.tty:
            self._redraw()
        else:
            tenth = int(10 * self.done[name] / max(1, self.totals[name]))
            if state is not None or tenth != self._last_plain.get(name):
                self._last_plain[name] = tenth
                self.out.write(f"  [{time.monotonic() - self.started:6.1f} s] {self._line(name)}\n")
                self.out.flush()

    def message(self, text: str) -> None:
        with self._lock:
            self._message(text)

    def _message(self, text: str) -> None:
        if self.tty and self._drawn:
            self.out.write(f"\x1b[{self._drawn}F\x1b[J")
            self._drawn = 0
        self.out.write(f"{text}\n")
        if self.tty:
            self._redraw()
        self.out.flush()

    def _line(self, name: str) -> str:
        total = max(1, self.totals[name])
        width = 30
        filled = int(width * self.done[name] / total)
        return (
            f"{name:<14} [{'#' * filled}{'.' * (width - filled)}] {self.done[name]:>4}/{self.totals[name]:<4} "
            f"{self.state[name]}"
        )

    def _redraw(self) -> None:
        if self._drawn:
            self.out.write(f"\x1b[{self._drawn}F")
        for name in self.totals:
            self.out.write(f"\x1b[2K{self._line(name)}\n")
        self._drawn = len(self.totals)
        self.out.flush()


def run_sessions(
    jobs: dict[str, SessionJob],
    order: Sequence[str],
    progress: SessionProgress,
    analyse: Callable[[str, SessionJob, SessionProgress], None],
    *,
    max_running: int,
    pin: bool,
) -> None:
    """Runs every job's session, in `order` as their `after` allow, at most max_running at a
    time; `analyse(name, job, progress)` runs in a worker thread after each session and its
    dependents start once it returned. Raises ExperimentError when a session or an analysis fails."""
    events = mp.get_context("spawn").Queue()
    cpus = usable_cpus() if pin else []
    running: dict[str, SessionJob] = {}
    finished: set[str] = set()  # sessions done and analysed: their dependents may start
    # The analysis after a session (registration, calibration, Kriging fits: seconds)
    # runs in worker threads, so that sessions whose inputs are ready start meanwhile
    # instead of waiting behind it, and a long fit does not hold up a short one. Each
    # analysis writes its own keys of the results; calibrations merge under a lock.
    analysis = ThreadPoolExecutor(max_workers=2, thread_name_prefix="experiment-analysis")
    analysing: dict[str, Future] = {}
    ended: list[Any] = []  # session processes that reported and are exiting
    try:
        while len(finished) < len(jobs):
            for name, future in list(analysing.items()):
                if future.done():
                    del analysing[name]
                    future.result()  # an ExperimentError of the analysis ends the run here
                    finished.add(name)
            for name in order:
                job = jobs[name]
                if name in running or job.result is not None:
                    continue
                if len(running) >= max_running:
                    break
                if not all(a in finished for a in job.after):
                    if all(a in finished or a in analysing for a in job.after):
                        break  # ready once an analysis ends: no shorter job takes its CPU meanwhile
                    continue
                if job.prepare is not None:
                    job.spec = job.prepare()
                if cpus:
                    job.spec = replace(job.spec, cpus=(least_used_cpu(cpus, running.values()),))
                job.process = start_session_process(job.spec, events)
                running[name] = job
                progress.update(name, state="running")
            try:
                kind, name, payload = events.get(timeout=0.1 if analysing else 0.5)
            except queue.Empty:
                for name, job in running.items():
                    if not job.process.is_alive() and job.process.exitcode not in (0, None):
                        raise ExperimentError(
                            f"session {name} died (exit code {job.process.exitcode}); "
                            f"see {Path(job.spec.out_dir) / 'gateway.log'}"
                        )
                continue
            job = jobs[name]
            if kind == "progress":
                progress.update(name, done=payload)
                continue
            running.pop(name, None)
            ended.append(job.process)  # joined at the end: its slot is free already
            if kind == "failed":
                raise ExperimentError(f"session {name} failed: {payload}; see {Path(job.spec.out_dir) / 'gateway.log'}")
            job.result = SessionResult(**payload)
            state = f"done in {job.result.wall_s:.1f} s (robot {job.result.robot_time_s:.0f} s)"
            if not job.result.completed:
                raise ExperimentError(
                    f"session {name} did not complete ({len(job.result.measure_ipoc)} of "
                    f"{len(job.spec.points_deg)} points, controller stopped: "
                    f"{job.result.stop_reason}); see {Path(job.spec.out_dir) / 'gateway.log'}"
                )
            progress.update(name, state=state)
            analysing[name] = analysis.submit(analyse, name, job, progress)
    finally:
        analysis.shutdown(wait=True, cancel_futures=True)
        for job in running.values():
            if job.process is not None and job.process.is_alive():
                job.process.terminate()
                job.process.join(10)
        for process in ended:
            process.join(30)


def usable_cpus() -> list[int]:
    """The CPUs this process may run on, when there are at least two to share out."""
    try:
        cpus = sorted(os.sched_getaffinity(0))
    except AttributeError:  # no sched_getaffinity on this platform: nothing is pinned
        return []
    return cpus if len(cpus) >= 2 else []


def least_used_cpu(cpus: Sequence[int], running: Iterable[SessionJob]) -> int:
    """The CPU the fewest running sessions are pinned to (the lowest of a tie)."""
    load = {cpu: 0 for cpu in cpus}
    for job in running:
        for cpu in job.spec.cpus:
            if cpu in load:
                load[cpu] += 1
    return min(cpus, key=lambda cpu: (load[cpu], cpu))


def critical_path_order(jobs: dict[str, SessionJob]) -> list[str]:
    """Job names, the longest chain of work still behind a job first: with two sessions at
    a time, the six-grating chain (calibration_w, feedback_6, fk_6) then never waits behind a
    shorter one. A job's work is estimated as its points, times 1 + gratings / 3 (a grating
    session settles longer and each cycle costs more)."""
    dependents: dict[str, list[str]] = {name: [] for name in jobs}
    for name, job in jobs.items():
        for before in job.after:
            dependents[before].append(name)
    chain: dict[str, float] = {}

    def weight(name: str) -> float:
        if name not in chain:
            spec = jobs[name].spec
            own = len(spec.points_deg) * (1.0 + len(spec.grating_paths) / 3.0)
            chain[name] = own + max((weight(d) for d in dependents[name]), default=0.0)
        return chain[name]

    return sorted(jobs, key=lambda name: -weight(name))


__all__ = [
    "ExperimentError",
    "SessionJob",
    "SessionProgress",
    "critical_path_order",
    "least_used_cpu",
    "run_sessions",
    "usable_cpus",
]
