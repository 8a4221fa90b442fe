"""proto/wirecheck.py against pymavlink itself: what ``fits`` accepts packs, what it refuses does not."""

from __future__ import annotations

import math
import struct

import pytest

from minmpc.proto import mavlink_minmpc as mavlink
from minmpc.proto.wirecheck import FLT_MAX, INT_RANGES, field_type, fits

# one field of each wire type the dialect uses, in a message with no arrays
FIELDS = {
    "uint8_t": ("HEARTBEAT", "type"), "uint16_t": ("MESSAGE_INTERVAL", "message_id"),
    "int32_t": ("MESSAGE_INTERVAL", "interval_us"), "uint32_t": ("SYSTEM_TIME", "time_boot_ms"),
    "uint64_t": ("SYSTEM_TIME", "time_unix_usec"), "int16_t": ("MANUAL_CONTROL", "x"),
    "int64_t": ("TIMESYNC", "tc1"), "float": ("ATTITUDE", "roll"),
}


def _packs(message: str, field: str, value) -> bool:
    """The second implementation: does pymavlink pack a frame with ``value`` in ``field``?"""
    cls = getattr(mavlink, f"MAVLink_{message.lower()}_message")
    values = [0] * len(cls.fieldnames)
    values[cls.fieldnames.index(field)] = value
    msg = cls(*values)
    try:
        msg.pack(mavlink.MAVLink(None, srcSystem=1, srcComponent=1))
    except (struct.error, OverflowError):
        return False
    return True


def test_field_types_come_from_the_dialect():
    assert field_type("MESSAGE_INTERVAL", "message_id") == "uint16_t"
    assert field_type("MESSAGE_INTERVAL", "interval_us") == "int32_t"
    for t, (m, f) in FIELDS.items():
        assert field_type(m, f) == t
    with pytest.raises(ValueError, match="MESSAGE_INTERVAL has no field 'nope'"):
        field_type("MESSAGE_INTERVAL", "nope")
    with pytest.raises(ValueError, match="no message 'NOT_A_MESSAGE' in the minmpc dialect"):
        fits("NOT_A_MESSAGE", "x", 0)


@pytest.mark.parametrize("wire", [t for t in FIELDS if t != "float"])
def test_integer_edges_agree_with_pymavlink(wire):
    m, f = FIELDS[wire]
    lo, hi = INT_RANGES[wire]
    for v in (lo, hi, 0):
        assert fits(m, f, v) and _packs(m, f, v), v
        assert fits(m, f, float(v)) or abs(v) > 2 ** 53  # integral floats fit (exactly representable ones)
    for v in (lo - 1, hi + 1):
        assert not fits(m, f, v) and not _packs(m, f, v), v
    for v in (math.nan, math.inf, -math.inf, 0.5, 1e38):
        assert not fits(m, f, v), v


def test_float32_edges_agree_with_pymavlink():
    m, f = FIELDS["float"]
    for v in (0.0, -FLT_MAX, FLT_MAX, math.nan, math.inf, -math.inf, 1e38):
        assert fits(m, f, v) and _packs(m, f, v), v
    for v in (1e39, -3.5e38):
        assert not fits(m, f, v) and not _packs(m, f, v), v
