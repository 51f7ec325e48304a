"""Acquisition times of a numbered stream, from its sequence numbers and arrival times. Pure.

An adapter that acquires on its own clock, one reading per period, and numbers the readings
(BiSS-over-CAN byte 6, the Modbus module's IR 5) tells the receiver, through the number,
when each reading was taken relative to the others. Reading n was taken at t0 + n P; its
arrival - n P is t0 plus its transport delay, and the smallest such value seen is the time
base. Dating a reading base + n P makes every delay beyond that of the quickest reading
visible as age (a buffering adapter, a starved emulator or hub, a backlog in the host),
which stamping on reception hides. The constant part (the quickest reading's delay) stays
invisible: a stream nobody asks for carries no request to time it from.

The base may rise by BASE_DRIFT of the elapsed time, so an adapter clock slower than nominal
does not make the stream look ever older. The base is confirmed once TIMEBASE_FRAMES readings
in a row agree with it; it starts unconfirmed, and a reading that arrives a quarter period
quicker than the base allows (the base came from a burst drained after a stall) unconfirms it.
"""

from __future__ import annotations

#: How fast the time base may rise, as a fraction of elapsed time (adapter clock tolerance).
BASE_DRIFT = 5e-4
#: Readings in a row that must agree with the time base before they are used.
TIMEBASE_FRAMES = 10


class SequenceTimebase:
    """Acquisition times of a numbered stream with a fixed period, from arrival times (ns).

    `frame(seq, arrival_ns)` returns (time of that acquisition, whether the base is
    confirmed). The sequence counter wraps at `modulus`; the count of periods between two
    frames is the one of the right residue closest to the arrival gap.
    """

    def __init__(self, period_ns: int, modulus: int = 256) -> None:
        self.period_ns = period_ns
        self.modulus = modulus
        self.restarts = -1  # times the base had to be found again (start excluded)
        self.reset()

    def reset(self) -> None:
        self.restarts += 1
        self.frames_confirmed = 0
        self._index = 0
        self._last_seq: int | None = None
        self._last_arrival_ns = 0
        self._base_ns = 0.0
        self._base_at_ns = 0

    def frame(self, seq: int, arrival_ns: int) -> tuple[int, bool]:
        period = self.period_ns
        if self._last_seq is None:
            self._index = 0
            self._base_ns, self._base_at_ns = float(arrival_ns), arrival_ns
            self.frames_confirmed = 0
        else:
            modulus = self.modulus
            residue = (seq - self._last_seq) % modulus
            periods = (arrival_ns - self._last_arrival_ns) / period
            wraps = max(0, round((periods - residue) / modulus))
            self._index += residue + modulus * wraps
            offset = arrival_ns - self._index * period
            drifted = self._base_ns + BASE_DRIFT * (arrival_ns - self._base_at_ns)
            if offset < drifted - period / 4:
                self.frames_confirmed = 0  # less delayed than the base said: it was too late
                self.restarts += 1
            if offset < drifted:
                drifted = offset
            self._base_ns, self._base_at_ns = drifted, arrival_ns
        self._last_seq, self._last_arrival_ns = seq, arrival_ns
        self.frames_confirmed += 1
        acquired_ns = min(arrival_ns, int(self._base_ns + self._index * period))
        return acquired_ns, self.frames_confirmed > TIMEBASE_FRAMES
