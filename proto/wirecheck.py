"""Does a value fit a MAVLink field?  The dialect's wire types, asked of the generated classes.

A value that the service encodes into a frame because a peer sent it (a
message id to answer about, an interval to report back) must fit the field's
wire type, or pymavlink's ``struct.pack`` raises while the frame is being
sent — after the command was acknowledged.  :func:`fits` checks a value
against the type that the dialect XML gives the field (through the generated
``MAVLink_<name>_message.fieldtypes``, so the XML stays the one source):

* integer types (``uint8_t`` … ``int64_t``, ``char`` as uint8): an integral,
  finite value within the type's range;
* ``float`` (float32): NaN and ±inf pack, a finite value must not exceed
  FLT_MAX in magnitude (``struct`` refuses to round it to inf); ``double``:
  any float.

Array fields are not checked here (the service encodes none from input).
Pure Python: the wire layer loads no numerical core.
"""

from __future__ import annotations

import math
from typing import Any

from minmpc.proto import mavlink_minmpc as mavlink

__all__ = ["FLT_MAX", "INT_RANGES", "field_type", "fits"]

FLT_MAX = 3.4028234663852886e38
"""Largest finite float32; a larger finite value cannot be packed into a ``float`` field."""

INT_RANGES: dict[str, tuple[int, int]] = {
    "uint8_t": (0, (1 << 8) - 1), "int8_t": (-(1 << 7), (1 << 7) - 1), "char": (0, (1 << 8) - 1),
    "uint16_t": (0, (1 << 16) - 1), "int16_t": (-(1 << 15), (1 << 15) - 1),
    "uint32_t": (0, (1 << 32) - 1), "int32_t": (-(1 << 31), (1 << 31) - 1),
    "uint64_t": (0, (1 << 64) - 1), "int64_t": (-(1 << 63), (1 << 63) - 1),
}
"""Inclusive ranges of the dialect's integer wire types."""


def _message_class(message: str) -> Any:  # a generated MAVLink_*_message class (fieldnames, fieldtypes)
    cls = getattr(mavlink, f"MAVLink_{message.lower()}_message", None)
    if cls is None:
        raise ValueError(f"no message {message!r} in the minmpc dialect")
    return cls


def field_type(message: str, field: str) -> str:
    """The wire type of ``message.field`` as the dialect declares it, e.g. ``("MESSAGE_INTERVAL",
    "message_id") -> "uint16_t"``; ValueError naming an unknown message or field."""
    cls = _message_class(message)
    try:
        i = cls.fieldnames.index(field)
    except ValueError:
        raise ValueError(f"{message} has no field {field!r} (fields: {', '.join(cls.fieldnames)})") from None
    return cls.fieldtypes[i]


def fits(message: str, field: str, value: float | int) -> bool:
    """True iff ``value`` can be packed into ``message.field`` as it is (no rounding, clipping or error)."""
    t = field_type(message, field)
    if isinstance(value, bool):
        value = int(value)
    if t == "double":
        return isinstance(value, (int, float))
    if t == "float":
        if not isinstance(value, (int, float)):
            return False
        return not math.isfinite(value) or abs(value) <= FLT_MAX
    lo, hi = INT_RANGES[t]
    if isinstance(value, float):
        if not (math.isfinite(value) and value.is_integer()):
            return False
        value = int(value)
    return isinstance(value, int) and lo <= value <= hi
