"""The ground-station link's parameter protocol (a part of :class:`minmpc.service.gcs.GroundStationLink`).

Parameters (:mod:`minmpc.service.params`).  PARAM_REQUEST_LIST → one
PARAM_VALUE per parameter (param_count, param_index = table order).
PARAM_REQUEST_READ by index (≥ 0) or by name (index −1).  PARAM_SET → validated
by :meth:`ParamTable.set`; accepted → PARAM_VALUE with the new value (+
ParamChangedEvent when it changed); rejected → PARAM_VALUE with the *old*
value (so the ground station's cache is corrected at once) and a STATUSTEXT
(WARNING) saying why.  Unknown names: PARAM_SET → STATUSTEXT (ERROR), no
PARAM_VALUE (a PARAM_VALUE for a name we do not have would put it into the
ground station's cache); PARAM_REQUEST_READ → nothing (as PX4), counted as
``unknown_param``.

Parameter encoding.  Real parameters are MAV_PARAM_TYPE_REAL32.  Integer
parameters are MAV_PARAM_TYPE_INT32 **bytewise**: the int32's four bytes are
sent as the float field's bytes (``struct.unpack('<f', struct.pack('<i', v))``),
as PX4 does and as QGroundControl and MAVSDK expect from a non-ArduPilot
autopilot; AUTOPILOT_VERSION advertises MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE.
Received PARAM_SET values of an integer type are decoded bytewise too — except
that a float which is a non-zero integer (1.0, 12.0, …) is taken as a C-cast
value (ArduPilot-style senders), which is unambiguous: bytewise encodings of
ints of magnitude < 2**23 are zero, subnormal or NaN.  A received REAL32 value
is float32; it is stored as the shortest decimal that rounds to that float32
(0.2, not 0.20000000298), so a value typed at the ground station is the value
the controller uses.
"""

from __future__ import annotations

import logging
import math
import struct

import numpy as np

from minmpc.proto import mavlink_minmpc as mavlink
from minmpc.service.gcsevents import GcsEvent, ParamChangedEvent
from minmpc.service.params import ParamSetResult, ParamStatus

log = logging.getLogger("minmpc.service.gcs")  # (one logger for the whole link, as before the split)

__all__ = ["PARAM_LIST_INTERVAL_S", "ParamProtocol", "decode_param_value", "encode_param_value"]

PARAM_LIST_INTERVAL_S = 1.0
"""At most one full parameter list (13 PARAM_VALUE) per this long: further PARAM_REQUEST_LISTs are
coalesced into one list sent when the interval has passed (a flood of them cost a list each)."""

# Integer MAV_PARAM_TYPEs accepted in PARAM_SET (bytewise: the value's low bytes, little endian).
_INT_PARAM_FORMATS = {
    mavlink.MAV_PARAM_TYPE_UINT8: "<B", mavlink.MAV_PARAM_TYPE_INT8: "<b",
    mavlink.MAV_PARAM_TYPE_UINT16: "<H", mavlink.MAV_PARAM_TYPE_INT16: "<h",
    mavlink.MAV_PARAM_TYPE_UINT32: "<I", mavlink.MAV_PARAM_TYPE_INT32: "<i",
}


def encode_param_value(value: float | int, kind: str) -> tuple[float, int]:
    """(float field, MAV_PARAM_TYPE) for PARAM_VALUE: REAL32, or INT32 bytewise."""
    if kind == "int":
        return struct.unpack("<f", struct.pack("<i", int(value)))[0], mavlink.MAV_PARAM_TYPE_INT32
    return float(value), mavlink.MAV_PARAM_TYPE_REAL32


def _f32_shortest(v: float) -> float:
    """The shortest decimal that rounds to float32(v), as a double (0.2f -> 0.2)."""
    f = np.float32(v)
    return float(str(f)) if np.isfinite(f) else float(f)


def decode_param_value(value: float, param_type: int) -> float | int | None:
    """A PARAM_SET float field -> number (None for an unsupported type); see the module docstring."""
    if param_type == mavlink.MAV_PARAM_TYPE_REAL32:
        return _f32_shortest(value)
    fmt = _INT_PARAM_FORMATS.get(param_type)
    if fmt is None:
        return None
    if math.isfinite(value) and value != 0.0 and float(value).is_integer():
        return int(value)  # C-cast sender (bytewise ints below 2**23 are never non-zero integers as floats)
    raw = struct.pack("<f", value)
    return struct.unpack(fmt, raw[: struct.calcsize(fmt)])[0]


def _param_name(raw: str | bytes) -> str:
    if isinstance(raw, (bytes, bytearray)):
        raw = bytes(raw).split(b"\x00", 1)[0].decode("ascii", errors="replace")
    return str(raw).split("\x00", 1)[0]


class ParamProtocol:
    """PARAM_REQUEST_LIST, PARAM_REQUEST_READ, PARAM_SET and the PARAM_VALUEs they answer with, on the
    link's ``params`` (:class:`~minmpc.service.params.ParamTable`); mixed into GroundStationLink, whose
    constructor sets the state these methods use."""

    def _param_value_msg(self, name: str, kind: str | None = None):
        """PARAM_VALUE of ``name`` encoded as ``kind`` ("real" | "int"; default the parameter's own)."""
        spec = self.params.spec(name)
        value, ptype = encode_param_value(self.params.get(name), kind or spec.kind)
        return self.link.mav.param_value_encode(name.encode("ascii"), value, ptype, self.params.count,
                                                self.params.index(name))

    def _send_param(self, name: str, kind: str | None = None) -> None:
        self._send(self._param_value_msg(name, kind))
        self._param_snapshot[name] = self.params.get(name)

    def _on_param_request_list(self, msg, events: list[GcsEvent]) -> None:
        if not self._target_ok(msg):
            return
        if self.clock() < self._param_list_next:
            if self._param_list_pending:
                self._rejected["param_list_coalesced"] += 1  # already owed: this one adds nothing
            self._param_list_pending = True
            return
        self._send_param_list()

    def _send_param_list(self) -> None:
        self._param_list_pending = False
        self._param_list_next = self.clock() + PARAM_LIST_INTERVAL_S
        for name in self.params:
            self._send_param(name)

    def _on_param_request_read(self, msg, events: list[GcsEvent]) -> None:
        if not self._target_ok(msg):
            return
        if msg.param_index >= 0:
            if msg.param_index >= self.params.count:
                self._rejected["unknown_param"] += 1
                return
            name = self.params.name_at(msg.param_index)
        else:
            name = _param_name(msg.param_id)
            if name not in self.params:
                self._rejected["unknown_param"] += 1
                log.debug("PARAM_REQUEST_READ of unknown parameter %r", name)
                return
        self._send_param(name)

    def _on_param_set(self, msg, events: list[GcsEvent]) -> None:
        if not self._target_ok(msg):
            return
        name = _param_name(msg.param_id)
        if name not in self.params:
            self._rejected["unknown_param"] += 1
            self.statustext(mavlink.MAV_SEVERITY_ERROR, f"PARAM_SET: unknown parameter {name}")
            return
        value = decode_param_value(msg.param_value, msg.param_type)
        spec = self.params.spec(name)
        # The answer tells the truth in the setter's own terms: an integer parameter set with REAL32 (the
        # C-cast convention of MAVProxy and ArduPilot-style senders, MAVSDK's set_param_float) is set when
        # the value is an integer and echoed as REAL32, the type the setter asked in, so that MAVSDK no
        # longer reports WRONG_TYPE for a value the service applied; an integer type for a REAL32
        # parameter has no such reading and is refused.
        echo = "real" if msg.param_type == mavlink.MAV_PARAM_TYPE_REAL32 else None
        if value is not None and spec.kind == "real" and msg.param_type != mavlink.MAV_PARAM_TYPE_REAL32:
            res = ParamSetResult(ParamStatus.WRONG_TYPE, name, self.params.get(name),
                                 f"{name} is REAL32: set it with param_type REAL32")
        elif spec.safety and self._armed and self.signing is None:
            # ArduPilot and PX4 guard such parameters too: who flies unsigned may read them, not change
            # the assistance under the pilot's hands; disarm first, or run the service with signing
            res = ParamSetResult(ParamStatus.LOCKED, name, self.params.get(name),
                                 f"{name} is a safety parameter: disarm, or sign the link, to change it in flight")
        elif value is None:
            res = ParamSetResult(ParamStatus.OUT_OF_RANGE, name, self.params.get(name),
                                 f"{name}: param_type {msg.param_type} not supported (use REAL32 or INT32)")
        else:
            res = self.params.set(name, value)
        self._send_param(name, echo)  # the new value, or the old one when rejected
        if res.accepted:
            if res.changed:
                events.append(ParamChangedEvent(name, res.value))
                log.info("parameter %s set to %r by %d/%d", name, res.value, msg.get_srcSystem(),
                         msg.get_srcComponent())
        else:
            self._rejected[f"param_{res.status.value}"] += 1
            self.statustext(mavlink.MAV_SEVERITY_WARNING, f"{name} rejected: {res.message}")

    def _sync_params(self) -> None:
        """PARAM_VALUE for every parameter changed in the table since we last sent it."""
        if self.params.version == self._param_version:
            return
        self._param_version = self.params.version
        for name, value in self.params.items():
            if self._param_snapshot.get(name) != value:
                self._send_param(name)
