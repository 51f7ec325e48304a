"""BiSS-C codec: the reference vectors, property tests and the SLO stream decoder."""

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers import biss
from drivers.biss import CrcSpec, SloStatus

# (position bits, position, nE, nW, raw CRC, transmitted CRC, canonical word), BiSS-C vectors
VECTORS = [
    (26, 0x0000000, 1, 1, 0x05, 0x3A, 0xFA),
    (26, 0x1234567, 1, 1, 0x14, 0x2B, 0x1234567EB),
    (26, 0x0ABCDEF, 0, 1, 0x0C, 0x33, 0xABCDEF73),
    (26, 0x0ABCDEF, 1, 0, 0x09, 0x36, 0xABCDEFB6),
    (32, 0x000001CA, 1, 1, 0x11, 0x2E, 0x1CAEE),
    (32, 0x12345678, 1, 1, 0x3A, 0x05, 0x12345678C5),
    (36, 0x123456789, 1, 1, 0x0B, 0x34, 0x123456789F4),
    (36, 0xFFFFFFFFF, 1, 1, 0x1A, 0x25, 0xFFFFFFFFFE5),
]


@pytest.mark.parametrize("bits,position,n_e,n_w,raw,tx,word", VECTORS)
def test_reference_vectors(bits, position, n_e, n_w, raw, tx, word):
    data = (position << 2) | (n_e << 1) | n_w
    assert biss.crc6(data, bits + 2) == raw
    assert biss.crc_bitwise(data, bits + 2) == raw
    assert (~raw) & 0x3F == tx
    assert biss.encode(position, bits, error=not n_e, warning=not n_w) == word
    reading = biss.decode(word, bits)
    assert reading == biss.BissReading(position, error=not n_e, warning=not n_w, crc_ok=True)


def test_status_bits_one_position_zero_has_nonzero_crc():
    # A pitfall from the data sheet: with nE = nW = 1 a zero position does not give CRC 0.
    assert biss.crc6(0b11, 28) != 0


def test_leading_zeros_do_not_change_crc_so_width_shows_only_in_position():
    word = biss.encode(0x1CA, 26)
    assert biss.decode(word, 32).crc_ok  # same CRC, same bits: only N tells them apart
    assert biss.decode(word, 32).position == 0x1CA


@given(
    bits=st.integers(1, 48),
    data=st.data(),
    error=st.booleans(),
    warning=st.booleans(),
)
def test_round_trip(bits, data, error, warning):
    position = data.draw(st.integers(0, (1 << bits) - 1))
    word = biss.encode(position, bits, error=error, warning=warning)
    assert word >> (bits + 8) == 0
    assert biss.decode(word, bits) == biss.BissReading(position, error, warning, True)


@given(bits=st.integers(1, 48), data=st.data())
def test_any_single_flipped_bit_is_caught(bits, data):
    position = data.draw(st.integers(0, (1 << bits) - 1))
    word = biss.encode(position, bits, error=data.draw(st.booleans()), warning=data.draw(st.booleans()))
    flip = data.draw(st.integers(0, bits + 7))
    assert not biss.decode(word ^ (1 << flip), bits).crc_ok


@given(nbits=st.integers(0, 80), data=st.data(), poly=st.sampled_from([0x43, 0x97, 0x07, 0x11D]))
def test_table_and_bitwise_crc_agree(nbits, data, poly):
    value = data.draw(st.integers(0, (1 << nbits) - 1)) if nbits else 0
    assert biss.crc6(value, nbits, poly) == biss.crc_bitwise(value, nbits, poly)


def test_other_polynomial_and_no_inversion():
    spec = CrcSpec(poly=0x97, inverted=False)
    assert spec.width == 7
    word = biss.encode(12345, 24, crc=spec)
    assert word >> (24 + 2 + 7) == 0
    assert biss.decode(word, 24, spec).crc_ok
    assert biss.decode(word, 24, spec).position == 12345


def test_word_wider_than_frame_is_not_ok_and_not_an_exception():
    word = biss.encode(5, 18) | (1 << 40)
    assert not biss.decode(word, 18).crc_ok


def test_encode_rejects_out_of_range():
    with pytest.raises(ValueError, match="does not fit"):
        biss.encode(1 << 18, 18)
    with pytest.raises(ValueError, match="position_bits"):
        biss.encode(0, 49)


# --- SLO streams -------------------------------------------------------------------------


@given(
    bits=st.sampled_from([18, 26, 32, 36]),
    data=st.data(),
    ack=st.integers(1, 20),
    idle=st.integers(0, 5),
    timeout=st.integers(0, 10),
)
def test_slo_round_trip_with_any_ack_length(bits, data, ack, idle, timeout):
    position = data.draw(st.integers(0, (1 << bits) - 1))
    stream = biss.slo_encode(position, bits, ack_bits=ack, idle_bits=idle, timeout_bits=timeout)
    result = biss.slo_decode(stream, bits)
    assert result.status is SloStatus.OK
    assert result.reading.position == position
    assert result.ack_bits == ack


def test_slo_error_values():
    good = biss.slo_encode(0x1234567, 26, ack_bits=2, idle_bits=1, timeout_bits=3)
    assert biss.slo_decode(b"\x01" * 40, 26).status is SloStatus.NO_ACK
    assert biss.slo_decode(b"\x01" + b"\x00" * 100, 26).status is SloStatus.NO_START
    assert biss.slo_decode(good[:20], 26).status is SloStatus.TRUNCATED
    assert biss.slo_decode(b"\x01\x00\x01", 26).status is SloStatus.TRUNCATED
    bad_cds = bytearray(good)
    bad_cds[4] = 1  # idle, ack, ack, start, CDS
    assert biss.slo_decode(bytes(bad_cds), 26).status is SloStatus.BAD_CDS
    bad_crc = bytearray(good)
    bad_crc[10] ^= 1
    assert biss.slo_decode(bytes(bad_crc), 26).status is SloStatus.CRC_ERROR
    high_timeout = bytearray(good)
    high_timeout[-3] = 1
    assert biss.slo_decode(bytes(high_timeout), 26).status is SloStatus.BAD_TIMEOUT
    assert biss.slo_decode([0, 2, 1], 26).status is SloStatus.INVALID_BIT


@given(st.binary(max_size=120), st.integers(1, 48))
def test_slo_decode_never_raises(stream, bits):
    result = biss.slo_decode([b & 1 for b in stream], bits)
    assert isinstance(result.status, SloStatus)


# --- counts, scale, angle ------------------------------------------------------------------


def test_counts_per_degree_matches_reference_figures():
    assert biss.counts_per_deg(400.0, 50.0) == pytest.approx(139_626.34, abs=0.01)
    assert 1.0 / biss.counts_per_deg(400.0, 50.0) == pytest.approx(7.16e-6, rel=1e-3)


def test_angle_scale_count_round_trip():
    s_m = biss.angle_deg_to_scale_m(12.5, 350.0)
    assert biss.scale_m_to_angle_deg(s_m, 350.0) == pytest.approx(12.5, rel=1e-12)
    counts = biss.scale_m_to_counts(s_m, 50.0)
    assert biss.counts_to_scale_m(counts, 50.0) == pytest.approx(s_m, rel=1e-12)
    assert biss.counts_to_angle_deg(counts, 350.0, 50.0) == pytest.approx(12.5, rel=1e-12)
    assert s_m == pytest.approx(math.radians(12.5) * 0.35)


@given(bits=st.integers(2, 48), data=st.data())
def test_unwrap_continues_across_the_wrap(bits, data):
    modulus = 1 << bits
    previous = data.draw(st.integers(-(4 * modulus), 4 * modulus))
    step = data.draw(st.integers(-(modulus // 2) + 1, modulus // 2 - 1))
    new_raw = biss.wrap_counts(previous + step, bits)
    assert biss.unwrap_counts(new_raw, previous, bits) == previous + step


def test_to_signed():
    assert biss.to_signed((1 << 26) - 1, 26) == -1
    assert biss.to_signed(5, 26) == 5
