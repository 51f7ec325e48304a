"""This cycle's grating angles: fresh, usable and plausible samples from the sample board, or NaN.

One step of the RSI cycle (gateway/loop/cycle.py): the loop asks for the angles, the reader
says whether every gated joint has one. It keeps what it read for the trace and the status
(`samples`, `angles_deg`); the loop never reads the board itself.
"""

from __future__ import annotations

import math
from typing import Callable, Protocol, Sequence

from control.joints import axis_name, joint_indexes
from drivers.sample import UNUSABLE, SampleFlags

#: Fields of a sample record (SampleSource.read_fields).
RAW, FLAGS, TIME = 0, 2, 4
#: Flags of a newest sample that say only that one poll failed on the link, not that the
#: position is wrong: the newest good sample may stand in for it while it is fresh.
_LINK_ONLY = int(SampleFlags.TIMEOUT | SampleFlags.CRC_ERROR)
_UNUSABLE = int(UNUSABLE)


class SampleSource(Protocol):
    """Where the loop finds samples: tuples (raw_counts, position_mm, flags, joint, time_ns, seq)."""

    def read_fields(self, joint: int) -> tuple | None: ...
    def read_good_fields(self, joint: int) -> tuple | None: ...


class GratingReader:
    """The grating joints' samples and angles of this cycle, per axis index (NaN: none usable)."""

    def __init__(
        self,
        board: SampleSource,
        to_angle_deg: dict[int, Callable[[int], float]],
        grating_joints: Sequence[int],
        gated_joints: Sequence[int],
        *,
        stale_after_ns: int,
        max_disagreement_deg: float | None,
        frozen_motion_deg: float | None,
        report: Callable[[str], None],
    ) -> None:
        """`grating_joints`: 1-based joints read; `gated_joints`: those whose health counts.
        `report`: where a change of plausibility is said (once per change, after the reply)."""
        self.board = board
        self.stale_after_ns = stale_after_ns
        self.max_disagreement_deg = max_disagreement_deg
        self.frozen_motion_deg = frozen_motion_deg
        self.report = report
        # (joint number, axis index, angle conversion) per grating joint, made once.
        self._joints = [
            (joint, index, to_angle_deg[joint])
            for joint, index in zip(grating_joints, joint_indexes(grating_joints), strict=True)
        ]
        gated_indexes = set(joint_indexes(gated_joints))
        self._gated = [index in gated_indexes for index in range(6)]
        self.samples: list[tuple | None] = [None] * 6
        self.angles_deg = [math.nan] * 6
        self._count_reference: list[tuple[int, float] | None] = [None] * 6  # (counts, AIPos) when counts last changed
        self._implausible = [False] * 6

    def read(self, now_ns: int) -> bool:
        """A usable, fresh sample per grating joint; True when every gated joint has one.

        The newest sample is used when it is ok. When only its link failed (a timed-out poll,
        a CRC error), the newest good sample stands in while it is younger than the stale
        limit: it is a real measurement of that age. A readhead error (nE, alarm) or no data
        never has a stand-in.
        """
        healthy = True
        stale_ns = self.stale_after_ns
        angles = self.angles_deg
        samples = self.samples
        board = self.board
        for joint, index, to_angle_deg in self._joints:
            sample = board.read_fields(joint)
            if sample is None:
                # Slot busy (its writer preempted mid-update) or never written: last cycle's
                # sample is still a real measurement; its age keeps growing to the stale limit.
                sample = samples[index]
            if sample is not None and sample[FLAGS] & _UNUSABLE and not sample[FLAGS] & ~_LINK_ONLY:
                good = board.read_good_fields(joint)
                if good is not None:
                    sample = good
            samples[index] = sample
            if sample is None or sample[FLAGS] & _UNUSABLE or now_ns - sample[TIME] > stale_ns:
                angles[index] = math.nan
                if self._gated[index]:
                    healthy = False
            else:
                angles[index] = to_angle_deg(sample[RAW])
        return healthy

    def track_counts(self, aipos: Sequence[float] | None) -> None:
        """Every cycle, moving or not: remember AIPos whenever a grating's count changes.

        The frozen check compares against it at standstill. Tracked only there, a count that
        froze during a move looked like a count that had changed when the robot arrived, and
        the loop corrected from a mid-move position (found by the fault campaign).
        """
        if self.frozen_motion_deg is None or aipos is None or len(aipos) < 6:
            return
        references = self._count_reference
        samples = self.samples
        for _joint, index, _to_angle in self._joints:
            sample = samples[index]
            if sample is None:
                continue
            reference = references[index]
            if reference is None or sample[RAW] != reference[0]:
                references[index] = (sample[RAW], aipos[index])

    def plausible(self, aipos: Sequence[float] | None) -> bool:
        """Fresh, unflagged gratings that contradict the robot's own axis feedback are not used.

        Runs only at standstill (while moving, the loop holds anyway and AIPos runs ahead of a
        sample by up to its age). Two checks, each off when its setting is None: the grating
        angle differs from AIPos by more than `max_disagreement_deg`; or its count has not
        changed at all while AIPos moved more than `frozen_motion_deg` (at nanometre
        resolution a real readhead's count always changes when the joint moves).
        """
        limit = self.max_disagreement_deg
        frozen_limit = self.frozen_motion_deg
        if aipos is None or len(aipos) < 6 or (limit is None and frozen_limit is None):
            return True
        plausible = True
        for joint, index, _to_angle in self._joints:
            sample = self.samples[index]
            angle = self.angles_deg[index]
            axis = aipos[index]
            problem = None
            if limit is not None and not abs(angle - axis) <= limit:
                problem = f"reads {angle:.4f} deg, the robot's {axis_name(joint)} is at {axis:.4f} deg"
            if frozen_limit is not None and sample is not None:
                reference = self._count_reference[index]  # kept up to date by track_counts
                if reference is not None and sample[RAW] == reference[0] and abs(axis - reference[1]) > frozen_limit:
                    problem = (
                        f"count {sample[RAW]} unchanged while {axis_name(joint)} moved "
                        f"{axis - reference[1]:+.4f} deg: frozen"
                    )
            if problem is not None:
                self.angles_deg[index] = math.nan
                if self._gated[index]:
                    plausible = False
                if not self._implausible[index]:
                    self.report(f"grating J{joint} implausible, not used: {problem}")
            elif self._implausible[index]:
                self.report(f"grating J{joint} plausible again")
            self._implausible[index] = problem is not None
        return plausible
