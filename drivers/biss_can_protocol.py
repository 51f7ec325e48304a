"""Raw BiSS-C frames carried in classic CAN frames: the project's mapping, both sides. Pure.

One CAN frame per readhead acquisition, on a configurable COB-ID, 8 data bytes:
    bytes 0-5  the canonical BiSS frame word of `drivers.biss`, little-endian (up to 48 bits,
               i.e. position widths up to 40 with the 6-bit CRC)
    byte 6     rolling sequence counter, +1 per acquisition (mod 256)
    byte 7     adapter status bits: bit0 readhead timeout (no answer on SLO), bit1 frame
               error (Ack/Start/CDS/timeout violated); the word is then not a reading
The CRC stays the readhead's own, so the driver checks it end to end with the BiSS codec.
"""

from __future__ import annotations

from dataclasses import dataclass

FRAME_LENGTH = 8
WORD_BYTES = 6
MAX_WORD = (1 << (8 * WORD_BYTES)) - 1
STATUS_TIMEOUT = 0x01
STATUS_FRAME_ERROR = 0x02


class BissCanFrameError(ValueError):
    """A CAN payload that is not a BiSS-over-CAN frame."""


@dataclass(frozen=True, slots=True)
class BissCanFrame:
    """The fields of one payload."""

    word: int
    seq: int
    status: int = 0

    @property
    def readhead_timeout(self) -> bool:
        return bool(self.status & STATUS_TIMEOUT)

    @property
    def frame_error(self) -> bool:
        return bool(self.status & STATUS_FRAME_ERROR)


def pack_frame(word: int, seq: int, status: int = 0) -> bytes:
    """The 8-byte payload for a canonical frame word, sequence counter and status bits."""
    if not 0 <= word <= MAX_WORD:
        raise BissCanFrameError(f"frame word {word:#x} does not fit in {WORD_BYTES} bytes")
    if not 0 <= status <= 0xFF:
        raise BissCanFrameError(f"status {status:#x} does not fit in one byte")
    return word.to_bytes(WORD_BYTES, "little") + bytes((seq & 0xFF, status))


def unpack_frame(data: bytes | bytearray) -> BissCanFrame:
    """Split a payload; BissCanFrameError when it is not 8 bytes long."""
    if len(data) != FRAME_LENGTH:
        raise BissCanFrameError(f"expected {FRAME_LENGTH} data bytes, got {len(data)}")
    return BissCanFrame(int.from_bytes(data[:WORD_BYTES], "little"), data[6], data[7])


def missed_frames(previous_seq: int, seq: int) -> int:
    """Frames lost between two sequence numbers (0 for consecutive ones, 255 at most)."""
    return (seq - previous_seq - 1) % 256
