"""BiSS-C single-cycle frames as RESOLUTE readheads send them: CRC, frame word, SLO bit stream.

Pure functions, no I/O. The project's canonical frame word (see docs/architecture.md) is the
right-aligned integer

    word = (POSITION << 8) | (nE << 7) | (nW << 6) | CRC_as_transmitted

nE and nW are active low on the wire; the decoded `BissReading` turns them into
`error` / `warning` flags that are True when the condition is active.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Sequence

RESOLUTE_POLY = 0x43  # x^6 + x + 1
MAX_POSITION_BITS = 48


@dataclass(frozen=True, slots=True)
class CrcSpec:
    """A BiSS CRC: generator polynomial including its top term, and output inversion."""

    poly: int = RESOLUTE_POLY
    inverted: bool = True

    @property
    def width(self) -> int:
        return self.poly.bit_length() - 1

    def __post_init__(self) -> None:
        if self.poly < 0b11 or not self.poly & 1:
            raise ValueError(f"CRC polynomial {self.poly:#x} must include the x^0 term and have degree >= 1")


RESOLUTE_CRC = CrcSpec()


@dataclass(frozen=True, slots=True)
class BissReading:
    """One decoded frame. `error`/`warning` are True when the readhead flags them (nE/nW low)."""

    position: int
    error: bool
    warning: bool
    crc_ok: bool


def crc_bitwise(data: int, nbits: int, poly: int = RESOLUTE_POLY) -> int:
    """Reference CRC (raw, not inverted) over the `nbits` low bits of `data`, MSB first, init 0."""
    width = poly.bit_length() - 1
    top = 1 << (width - 1)
    mask = (1 << width) - 1
    low_poly = poly & mask
    crc = 0
    for shift in range(nbits - 1, -1, -1):
        feedback = bool(crc & top) ^ ((data >> shift) & 1)
        crc = (crc << 1) & mask
        if feedback:
            crc ^= low_poly
    return crc


@lru_cache(maxsize=16)
def _byte_table(poly: int) -> tuple[int, ...]:
    # The register is kept left-aligned in 8 bits so widths below 8 use a byte-wise table.
    width = poly.bit_length() - 1
    if width > 8:
        raise ValueError(f"table CRC supports widths up to 8 bits, got poly {poly:#x}")
    aligned_poly = (poly << (8 - width)) & 0xFF
    table = []
    for byte in range(256):
        reg = byte
        for _ in range(8):
            reg = ((reg << 1) ^ aligned_poly) & 0xFF if reg & 0x80 else (reg << 1) & 0xFF
        table.append(reg)
    return tuple(table)


def crc6(data: int, nbits: int, poly: int = RESOLUTE_POLY) -> int:
    """Table-driven CRC (raw, not inverted) over the `nbits` low bits of `data`, MSB first.

    Leading zero bits do not change a CRC with initial value 0, so the data is padded on the
    left to whole bytes and run through a byte table.
    """
    if nbits < 0 or data < 0 or data >> nbits:
        raise ValueError(f"data {data:#x} does not fit in {nbits} bits")
    width = poly.bit_length() - 1
    if width > 8:
        return crc_bitwise(data, nbits, poly)
    table = _byte_table(poly)
    nbytes = (nbits + 7) // 8
    reg = 0
    for index in range(nbytes - 1, -1, -1):
        reg = table[reg ^ ((data >> (8 * index)) & 0xFF)]
    return reg >> (8 - width)


def _transmitted_crc(position: int, n_e: int, n_w: int, position_bits: int, crc: CrcSpec) -> int:
    raw = crc6((position << 2) | (n_e << 1) | n_w, position_bits + 2, crc.poly)
    mask = (1 << crc.width) - 1
    return (~raw) & mask if crc.inverted else raw


def _check_bits(position_bits: int) -> None:
    if not 1 <= position_bits <= MAX_POSITION_BITS:
        raise ValueError(f"position_bits must be 1..{MAX_POSITION_BITS}, got {position_bits}")


def frame_bits(position_bits: int, crc: CrcSpec = RESOLUTE_CRC) -> int:
    """Number of bits in the canonical word: position, nE, nW and the CRC."""
    return position_bits + 2 + crc.width


def encode(
    position: int,
    position_bits: int,
    *,
    error: bool = False,
    warning: bool = False,
    crc: CrcSpec = RESOLUTE_CRC,
) -> int:
    """Build the canonical frame word for a position (0 .. 2^N - 1) and status flags."""
    _check_bits(position_bits)
    if not 0 <= position < (1 << position_bits):
        raise ValueError(f"position {position} does not fit in {position_bits} bits")
    n_e = 0 if error else 1
    n_w = 0 if warning else 1
    tx = _transmitted_crc(position, n_e, n_w, position_bits, crc)
    return (position << (2 + crc.width)) | (n_e << (crc.width + 1)) | (n_w << crc.width) | tx


def decode(word: int, position_bits: int, crc: CrcSpec = RESOLUTE_CRC) -> BissReading:
    """Split a canonical frame word and check its CRC.

    A word with bits above the frame (it cannot be a frame of this width) decodes with
    `crc_ok=False`; it is never an exception.
    """
    _check_bits(position_bits)
    if word < 0:
        raise ValueError(f"frame word must be non-negative, got {word}")
    width = crc.width
    position = (word >> (2 + width)) & ((1 << position_bits) - 1)
    n_e = (word >> (width + 1)) & 1
    n_w = (word >> width) & 1
    received = word & ((1 << width) - 1)
    fits = word >> frame_bits(position_bits, crc) == 0
    crc_ok = fits and received == _transmitted_crc(position, n_e, n_w, position_bits, crc)
    return BissReading(position=position, error=not n_e, warning=not n_w, crc_ok=crc_ok)


# --- SLO bit stream ---------------------------------------------------------------------


class SloStatus(enum.Enum):
    """Outcome of decoding an SLO bit stream sampled on the master's MA edges."""

    OK = "ok"
    INVALID_BIT = "invalid_bit"  # a sample that is not 0 or 1
    NO_ACK = "no_ack"  # SLO never went low: no encoder answered
    NO_START = "no_start"  # Ack longer than allowed (processing time-out)
    BAD_CDS = "bad_cds"  # CDS bit was 1 (a unidirectional readhead always sends 0)
    TRUNCATED = "truncated"  # the stream ended inside the data or CRC
    BAD_TIMEOUT = "bad_timeout"  # SLO went high again during the timeout
    CRC_ERROR = "crc_error"  # frame complete, CRC mismatch


@dataclass(frozen=True, slots=True)
class SloResult:
    """Decoded SLO stream: a status and, when the frame was complete, its reading and word."""

    status: SloStatus
    reading: BissReading | None = None
    word: int | None = None
    ack_bits: int = 0

    @property
    def ok(self) -> bool:
        return self.status is SloStatus.OK


def slo_encode(
    position: int,
    position_bits: int,
    *,
    error: bool = False,
    warning: bool = False,
    ack_bits: int = 1,
    idle_bits: int = 1,
    timeout_bits: int = 4,
    crc: CrcSpec = RESOLUTE_CRC,
) -> bytes:
    """The SLO line level at each MA rising edge, one byte (0 or 1) per sample.

    idle (high) | Ack (low, `ack_bits` long) | Start=1 | CDS=0 | word MSB first | timeout (low).
    """
    if ack_bits < 1:
        raise ValueError("ack_bits must be >= 1: the encoder always acknowledges")
    word = encode(position, position_bits, error=error, warning=warning, crc=crc)
    nbits = frame_bits(position_bits, crc)
    data = bytes((word >> shift) & 1 for shift in range(nbits - 1, -1, -1))
    return b"\x01" * idle_bits + b"\x00" * ack_bits + b"\x01\x00" + data + b"\x00" * timeout_bits


def slo_decode(
    bits: Sequence[int],
    position_bits: int,
    *,
    max_ack_bits: int = 64,
    crc: CrcSpec = RESOLUTE_CRC,
) -> SloResult:
    """Find Ack, Start and CDS in a sampled SLO stream and decode the frame that follows.

    Every malformed stream is an `SloResult` with a non-OK status, never an exception.
    """
    _check_bits(position_bits)
    n = len(bits)
    for value in bits:
        if value != 0 and value != 1:
            return SloResult(SloStatus.INVALID_BIT)
    index = 0
    while index < n and bits[index] == 1:
        index += 1
    if index == n:
        return SloResult(SloStatus.NO_ACK)
    ack_start = index
    while index < n and bits[index] == 0:
        index += 1
        if index - ack_start > max_ack_bits:
            return SloResult(SloStatus.NO_START, ack_bits=index - ack_start)
    ack_bits = index - ack_start
    if index == n:
        return SloResult(SloStatus.NO_START, ack_bits=ack_bits)
    index += 1  # Start bit
    if index >= n:
        return SloResult(SloStatus.TRUNCATED, ack_bits=ack_bits)
    if bits[index] != 0:
        return SloResult(SloStatus.BAD_CDS, ack_bits=ack_bits)
    index += 1
    nbits = frame_bits(position_bits, crc)
    if n - index < nbits:
        return SloResult(SloStatus.TRUNCATED, ack_bits=ack_bits)
    word = 0
    for value in bits[index : index + nbits]:
        word = (word << 1) | value
    reading = decode(word, position_bits, crc)
    # The encoder holds SLO low for its timeout; a high level there means a corrupted frame
    # boundary. Anything after the first high sample is the next idle period.
    tail = bits[index + nbits :]
    if tail and tail[0] != 0:
        return SloResult(SloStatus.BAD_TIMEOUT, reading, word, ack_bits)
    status = SloStatus.OK if reading.crc_ok else SloStatus.CRC_ERROR
    return SloResult(status, reading, word, ack_bits)


# --- Counts, scale length and joint angle ---------------------------------------------------


def wrap_counts(counts: int, position_bits: int) -> int:
    """Reduce a count to the readhead's N-bit range (the scale wraps at 2^N counts)."""
    return counts % (1 << position_bits)


def unwrap_counts(new_counts: int, previous_unwrapped: int, position_bits: int) -> int:
    """Continue a count across a 2^N wrap: the unwrapped value nearest the previous one."""
    modulus = 1 << position_bits
    delta = (new_counts - previous_unwrapped) % modulus
    if delta >= modulus // 2:
        delta -= modulus
    return previous_unwrapped + delta


def to_signed(counts: int, position_bits: int) -> int:
    """Interpret an N-bit count as two's complement (for scales zeroed mid-length)."""
    return counts - (1 << position_bits) if counts >= 1 << (position_bits - 1) else counts


def counts_to_scale_m(counts: float, resolution_nm: float) -> float:
    """Scale length in metres for a count."""
    return counts * resolution_nm * 1e-9


def scale_m_to_counts(scale_m: float, resolution_nm: float) -> float:
    """Counts (not rounded) for a length of scale in metres."""
    return scale_m / (resolution_nm * 1e-9)


def scale_m_to_angle_deg(scale_m: float, radius_mm: float) -> float:
    """Joint angle for an arc length on a scale of radius R (ideal circle on the axis)."""
    return math.degrees(scale_m / (radius_mm * 1e-3))


def angle_deg_to_scale_m(angle_deg: float, radius_mm: float) -> float:
    """Arc length in metres swept by a joint angle on a scale of radius R."""
    return math.radians(angle_deg) * radius_mm * 1e-3


def counts_per_deg(radius_mm: float, resolution_nm: float) -> float:
    """Nominal counts per degree of a scale of radius R: 139,626 at 400 mm and 50 nm."""
    return scale_m_to_counts(angle_deg_to_scale_m(1.0, radius_mm), resolution_nm)


def counts_to_angle_deg(counts: float, radius_mm: float, resolution_nm: float) -> float:
    """Joint angle for a count on a scale of radius R (nominal, before calibration)."""
    return counts / counts_per_deg(radius_mm, resolution_nm)
