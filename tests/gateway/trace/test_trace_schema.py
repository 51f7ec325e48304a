"""The trace record layout: field order, sizes, offsets, round trips and errors."""

from __future__ import annotations

import csv
import io
import math
import struct

import pytest

from gateway.trace.schema import SchemaError, TraceField, TraceSchema, as_schema, cycle_schema


def test_cycle_schema_layout_for_three_joints():
    schema = cycle_schema([1, 2, 3])
    # 5 x 8 (seq, ipoc, recv/send/service ns) + 1 (state) + 3 x 4 + 18 x 8 (AIPos/ASPos/corr)
    # + 3 joints x (8+8+8+4+8+8+8+4) + 8 (packets) + 4 x 4 (counters)
    assert schema.size == 40 + 1 + 12 + 144 + 3 * 56 + 8 + 16 == 389
    assert len(schema) == 9 + 18 + 3 * 8 + 5 == 56
    assert schema.format.startswith("<QQqqqBIII")
    assert schema.names[:5] == ("seq", "ipoc", "recv_ns", "send_ns", "service_ns")
    assert schema.offset("state") == 40
    assert schema.offset("aipos.a1_deg") == 53
    assert schema.offset("j1.raw_counts") == 197
    assert schema.offset("j2.raw_counts") == 197 + 56
    assert schema.names[-5:] == ("packets", "duplicates", "gaps", "rejected", "late")
    assert schema.index("corr.a6_deg") == 26


def test_joint_fields_follow_the_grating_joints():
    schema = cycle_schema([2, 5], state_names={0: "PASSIVE", 4: "FAULT"})
    joint_names = [n for n in schema.names if n.startswith("j")]
    assert joint_names[:8] == [
        "j2.raw_counts",
        "j2.angle_deg",
        "j2.sample_age_ns",
        "j2.sample_flags",
        "j2.target_deg",
        "j2.error_deg",
        "j2.increment_deg",
        "j2.clamp_flags",
    ]
    assert joint_names[8] == "j5.raw_counts" and len(joint_names) == 16
    assert "0=PASSIVE, 4=FAULT" in schema.fields[schema.index("state")].description
    units = dict(zip(schema.names, schema.units))
    assert units["j5.angle_deg"] == "deg" and units["recv_ns"] == "ns" and units["j2.raw_counts"] == "counts"
    # units are part of the names wherever there is one: the single header row says it all
    for name, unit in units.items():
        if unit and unit != "counts":
            assert name.endswith("_" + unit), name


def test_pack_unpack_and_csv_round_trip_exactly():
    schema = cycle_schema([1])
    values = []
    for k, item in enumerate(schema.fields):
        if item.is_float:
            values.append([0.1, -1e-300, 123456.789, math.pi][k % 4])
        elif item.code == "Q":
            values.append(2**64 - 1 - k)
        elif item.code == "q":
            values.append(-(2**63) + k)
        elif item.code == "I":
            values.append(2**32 - 1 - k)
        else:
            values.append(255 - k)
    packed = schema.pack(*values)
    assert len(packed) == schema.size
    assert list(schema.unpack(packed)) == values
    row = schema.csv_row_format() % tuple(values)
    assert row.endswith("\n") and row.count(",") == len(schema) - 1
    cells = next(csv.reader(io.StringIO(row)))
    parsed = [float(c) if f.is_float else int(c) for c, f in zip(cells, schema.fields)]
    assert parsed == values  # floats as shortest round-trip text: bit-exact
    header = next(csv.reader(io.StringIO(schema.csv_header())))
    assert header == list(schema.names)


def test_csv_row_of_non_finite_floats():
    schema = TraceSchema([TraceField("seq", "Q"), TraceField("x_deg", "d", "deg")])
    assert schema.csv_row_format() % (3, float("nan")) == "3,nan\n"
    assert schema.csv_row_format() % (4, float("-inf")) == "4,-inf\n"


def test_json_round_trip_and_as_schema():
    schema = cycle_schema([3, 4])
    again = TraceSchema.from_json(schema.to_json())
    assert again == schema and again.struct.format == schema.struct.format
    assert as_schema(schema.to_json()) == schema
    assert as_schema(list(schema.fields)) == schema
    assert as_schema([f.to_dict() for f in schema.fields]) == schema


@pytest.mark.parametrize(
    "make, words",
    [
        (lambda: TraceField("a,b", "d"), "'a,b'"),
        (lambda: TraceField("1x", "d"), "'1x'"),
        (lambda: TraceField("x", "s"), "code 's'"),
        (lambda: TraceSchema([TraceField("x", "d"), TraceField("x", "q")]), "'x' appears twice"),
        (lambda: TraceSchema([]), "at least one field"),
        (lambda: cycle_schema([7]), "grating joint 7"),
        (lambda: cycle_schema([2, 2]), "each joint at most once"),
        (lambda: TraceSchema.from_json('[{"name": "x"}]'), "name and code"),
        (lambda: cycle_schema([1]).index("nope"), "'nope'"),
    ],
)
def test_errors_name_the_bad_input(make, words):
    with pytest.raises(SchemaError) as info:
        make()
    assert words in str(info.value)


def test_struct_has_no_padding():
    schema = cycle_schema([1, 2, 3, 4, 5, 6])
    assert schema.size == sum(struct.calcsize("<" + f.code) for f in schema.fields)


ALL_CODES = TraceSchema([TraceField(f"f{k}_{code}", code) for k, code in enumerate("BHIQbhiqfd")])
_INT_BOUNDS = {
    "B": (0, 2**8 - 1),
    "H": (0, 2**16 - 1),
    "I": (0, 2**32 - 1),
    "Q": (0, 2**64 - 1),
    "b": (-(2**7), 2**7 - 1),
    "h": (-(2**15), 2**15 - 1),
    "i": (-(2**31), 2**31 - 1),
    "q": (-(2**63), 2**63 - 1),
}


def _value_strategy(code):
    from hypothesis import strategies as st

    if code == "f":
        return st.floats(width=32)
    if code == "d":
        return st.floats()
    low, high = _INT_BOUNDS[code]
    return st.integers(low, high)


@pytest.mark.slow
def test_every_code_round_trips_through_struct_and_csv_text():
    from hypothesis import given, settings
    from hypothesis import strategies as st

    @settings(max_examples=300, deadline=None)
    @given(st.tuples(*[_value_strategy(f.code) for f in ALL_CODES.fields]))
    def check(values):
        unpacked = ALL_CODES.unpack(ALL_CODES.pack(*values))
        cells = (ALL_CODES.csv_row_format() % unpacked).rstrip("\n").split(",")
        parsed = [float(c) if f.is_float else int(c) for c, f in zip(cells, ALL_CODES.fields)]
        for field, got, want in zip(ALL_CODES.fields, parsed, unpacked):
            if field.is_float and math.isnan(want):
                assert math.isnan(got)  # the text is "nan"; the payload bits are not kept
            else:  # bit-exact, including the sign of zero
                assert struct.pack("<" + field.code, got) == struct.pack("<" + field.code, want), field.name

    check()
