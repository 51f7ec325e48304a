"""The E201 ASCII dialect: reply parsing and formatting, command splitting."""

import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers import biss
from drivers.e201_protocol import (
    CommandSplitter,
    E201ReplyError,
    FormattedReading,
    clock_command,
    format_formatted_reply,
    format_position_reply,
    parse_formatted_reply,
    parse_position_reply,
)


def test_reply_is_the_canonical_word_left_aligned():
    word = 0x1234567EB  # BiSS-C vector: 26 bits, position 0x1234567, nE = nW = 1
    reply = format_position_reply(word, 26)
    assert reply == b"%016X\r" % (word << (64 - 34))
    assert reply == b"48D159FAC0000000\r"
    assert parse_position_reply(reply, 26) == biss.BissReading(0x1234567, False, False, True)


@pytest.mark.parametrize("ending", [b"", b"\r", b"\r\n", b"\n"])
def test_any_line_ending_is_accepted(ending):
    reply = format_position_reply(biss.encode(77, 32), 32, terminator=ending)
    assert parse_position_reply(reply, 32).position == 77


@pytest.mark.parametrize(
    "junk",
    [b"", b"48D159FAC000000", b"48D159FAC00000000", b"48D159FAC000000G", b"ENCODER POWER ON", b" 48D159FAC0000000"],
)
def test_malformed_replies_are_typed_errors(junk):
    with pytest.raises(E201ReplyError):
        parse_position_reply(junk, 26)


def test_wrong_position_width_is_detected_by_padding_bits():
    reply = format_position_reply(biss.encode((1 << 32) - 1, 32), 32)
    with pytest.raises(E201ReplyError, match="wrong position_bits"):
        parse_position_reply(reply, 18)


def test_crc_error_is_a_reading_not_an_exception():
    word = biss.encode(1000, 26) ^ 0x1
    assert not parse_position_reply(format_position_reply(word, 26), 26).crc_ok


@given(st.binary(max_size=40), st.integers(1, 48))
def test_parse_never_raises_anything_else(data, bits):
    try:
        parse_position_reply(data, bits)
    except E201ReplyError:
        pass


def test_formatted_reply_round_trip():
    reading = FormattedReading(0, 0xABCDEF, True, False, False)
    assert format_formatted_reply(reading) == b"0:ABCDEF:1:0:0\r"
    assert parse_formatted_reply(b"0:ABCDEF:1:0:0\r") == reading
    with pytest.raises(E201ReplyError):
        parse_formatted_reply("1:2:3")


def test_clock_codes():
    assert clock_command("19") == b"M19"
    with pytest.raises(ValueError, match="expected one of"):
        clock_command("99")


def test_splitter_accepts_commands_with_and_without_cr():
    splitter = CommandSplitter()
    assert splitter.feed(b"44\r4") == [b"4", b"4", b"4"]
    assert splitter.feed(b"M1") == []
    assert splitter.feed(b"9\r\n>n") == [b"M19", b">", b"n"]
    assert splitter.feed(b"R01:") == []
    assert splitter.feed(b"0A\rSb") == [b"R01:0A", b"Sb"]
    assert splitter.feed(b"\r\r\n") == []


def test_splitter_does_not_grow_on_endless_garbage():
    splitter = CommandSplitter()
    out = splitter.feed(b"X" * 1000)
    assert out and len(splitter._buffer) == 0
