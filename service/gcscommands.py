"""The ground-station link's commands (a part of :class:`minmpc.service.gcs.GroundStationLink`).

Commands (COMMAND_LONG, and COMMAND_INT with the same meaning; answered with
COMMAND_ACK to the sender):

========================================  ==========================================================
MAV_CMD_COMPONENT_ARM_DISARM              param1 1 arm / 0 disarm → ACCEPTED + ArmEvent; other → DENIED
MAV_CMD_REQUEST_MESSAGE                   param1 = message id → ACCEPTED, then the message:
                                          AUTOPILOT_VERSION (148), HEARTBEAT (0), PARAM_VALUE (22,
                                          param2 = param_index), or a streamed message (the latest one
                                          is re-sent; TEMPORARILY_REJECTED before the first publish);
                                          any other id → DENIED
MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES    ACCEPTED + AUTOPILOT_VERSION
MAV_CMD_DO_SET_MODE                       ACCEPTED, no effect: there are no flight modes (MAVSDK's
                                          manual-control start sends it); custom_mode stays MANUAL
MAV_CMD_SET_MESSAGE_INTERVAL              streamed message → ACCEPTED (param2 µs; -1 off, 0 default);
                                          anything else (HEARTBEAT included) → DENIED
MAV_CMD_GET_MESSAGE_INTERVAL              ACCEPTED + MESSAGE_INTERVAL (every-step streams report the
                                          step period; 0 = not available)
anything else                             MAV_RESULT_UNSUPPORTED
========================================  ==========================================================

AUTOPILOT_VERSION: capabilities MAVLINK2 | PARAM_FLOAT | PARAM_ENCODE_BYTEWISE |
COMMAND_INT; flight_sw_version = minmpc.__version__ as PX4 encodes it
(major << 24 | minor << 16 | patch << 8 | FIRMWARE_VERSION_TYPE); uid a stable
non-zero hash of (sysid, compid).
"""

from __future__ import annotations

import logging
import math
import re
from typing import Callable

from minmpc import __version__
from minmpc.proto import mavlink_minmpc as mavlink
from minmpc.proto.wirecheck import fits
from minmpc.service.gcsevents import ArmEvent, GcsEvent
from minmpc.service.gcsstreams import STREAM_ENCODERS

log = logging.getLogger("minmpc.service.gcs")

__all__ = ["CAPABILITIES", "CommandProtocol", "firmware_version"]

CAPABILITIES = (mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
                | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT)


def firmware_version(version: str = __version__) -> int:
    """PX4's encoding: major << 24 | minor << 16 | patch << 8 | FIRMWARE_VERSION_TYPE."""
    m = re.match(r"^(\d+)(?:\.(\d+))?(?:\.(\d+))?(.*)$", version.strip())
    if not m:
        return mavlink.FIRMWARE_VERSION_TYPE_DEV
    major, minor, patch = (min(int(g or 0), 255) for g in m.group(1, 2, 3))
    rest = m.group(4).lower().lstrip(".-+_")
    if not rest:
        vtype = mavlink.FIRMWARE_VERSION_TYPE_OFFICIAL
    elif rest.startswith("dev") or rest.startswith("post") or "+" in rest:
        vtype = mavlink.FIRMWARE_VERSION_TYPE_DEV
    elif rest.startswith("rc"):
        vtype = mavlink.FIRMWARE_VERSION_TYPE_RC
    elif rest.startswith("b"):
        vtype = mavlink.FIRMWARE_VERSION_TYPE_BETA
    elif rest.startswith("a"):
        vtype = mavlink.FIRMWARE_VERSION_TYPE_ALPHA
    else:
        vtype = mavlink.FIRMWARE_VERSION_TYPE_DEV
    return (major << 24) | (minor << 16) | (patch << 8) | vtype


class CommandProtocol:
    """COMMAND_LONG and COMMAND_INT, answered with COMMAND_ACK (the table above); mixed into
    GroundStationLink."""

    def _on_command_long(self, msg, events: list[GcsEvent]) -> None:
        if not self._target_ok(msg):
            return
        p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        self._command(msg, msg.command, p, events)

    def _on_command_int(self, msg, events: list[GcsEvent]) -> None:
        if not self._target_ok(msg):
            return
        p = (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z)
        self._command(msg, msg.command, p, events)

    def _ack(self, msg, command: int, result: int) -> None:
        self._send(self.link.mav.command_ack_encode(command, result, 0, 0, msg.get_srcSystem(),
                                                    msg.get_srcComponent()))

    @staticmethod
    def _msg_id(v: float) -> int | None:
        if not (math.isfinite(v) and float(v).is_integer() and 0 <= v <= 16777215):
            return None
        return int(v)

    def _command(self, msg, cmd: int, p: tuple[float, ...], events: list[GcsEvent]) -> None:
        R = mavlink
        after: Callable[[], None] | None = None
        if cmd == R.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] in (0.0, 1.0):
                armed = p[0] == 1.0
                self._armed = armed
                events.append(ArmEvent(armed))
                result = R.MAV_RESULT_ACCEPTED
            else:
                result = R.MAV_RESULT_DENIED
        elif cmd == R.MAV_CMD_REQUEST_MESSAGE:
            result, after = self._request_message(self._msg_id(p[0]), p[1])
        elif cmd == R.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            result, after = R.MAV_RESULT_ACCEPTED, self.send_autopilot_version
        elif cmd == R.MAV_CMD_DO_SET_MODE:
            result = R.MAV_RESULT_ACCEPTED  # no flight modes: accepted so that MAVSDK's manual control starts
        elif cmd == R.MAV_CMD_SET_MESSAGE_INTERVAL:
            mid = self._msg_id(p[0])
            ok = mid is not None and self.set_message_interval(mid, p[1])
            result = R.MAV_RESULT_ACCEPTED if ok else R.MAV_RESULT_DENIED
        elif cmd == R.MAV_CMD_GET_MESSAGE_INTERVAL:
            mid = self._msg_id(p[0])
            us = self.message_interval_us(mid) if mid is not None else 0
            # MESSAGE_INTERVAL carries a 16-bit id and int32 µs: an id of 2^16..2^24 has no answer
            if mid is None or not fits("MESSAGE_INTERVAL", "message_id", mid) \
                    or not fits("MESSAGE_INTERVAL", "interval_us", us):
                result = R.MAV_RESULT_DENIED
            else:
                result = R.MAV_RESULT_ACCEPTED
                after = lambda: self._send(self.link.mav.message_interval_encode(mid, us))  # noqa: E731
        else:
            result = R.MAV_RESULT_UNSUPPORTED
            self._rejected["unsupported_command"] += 1
            log.debug("unsupported command %d from %d/%d", cmd, msg.get_srcSystem(), msg.get_srcComponent())
        self._ack(msg, cmd, result)
        if after is not None:
            after()

    def _request_message(self, mid: int | None, p2: float) -> tuple[int, Callable[[], None] | None]:
        R = mavlink
        if mid is None:
            return R.MAV_RESULT_DENIED, None
        if mid == R.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return R.MAV_RESULT_ACCEPTED, self.send_autopilot_version
        if mid == R.MAVLINK_MSG_ID_HEARTBEAT:
            return R.MAV_RESULT_ACCEPTED, self.send_heartbeat
        if mid == R.MAVLINK_MSG_ID_PARAM_VALUE:
            idx = self._msg_id(p2)
            if idx is None or idx >= self.params.count:
                return R.MAV_RESULT_DENIED, None
            name = self.params.name_at(idx)
            return R.MAV_RESULT_ACCEPTED, lambda: self._send_param(name)
        if mid in self._streams:
            last = self._last_sent.get(mid)
            if last is None:
                return R.MAV_RESULT_TEMPORARILY_REJECTED, None
            return R.MAV_RESULT_ACCEPTED, lambda: self._send(STREAM_ENCODERS[mid].message(*last))
        return R.MAV_RESULT_DENIED, None

    def send_autopilot_version(self) -> None:
        self._send(self.link.mav.autopilot_version_encode(
            CAPABILITIES, firmware_version(), 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, self.uid))
