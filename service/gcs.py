"""The service as a ground station sees it: MAVLink 2 over loopback UDP.

:class:`GroundStationLink` binds ``udpin:127.0.0.1:14550`` (by default) and
answers whoever talks to it — QGroundControl, MAVProxy
(``mavproxy.py --master=udpout:127.0.0.1:14550``), MAVSDK
(``udpout://127.0.0.1:14550``).  The control loop calls, once per step,

* :meth:`GroundStationLink.poll` — read and handle what arrived (bounded work),
  returning :data:`GcsEvent` s (new sticks, arm/disarm, parameter changes);
* :meth:`GroundStationLink.tick` — HEARTBEAT at 1 Hz of the link's clock, and
  PARAM_VALUE for parameters changed in the :class:`ParamTable` by someone
  other than the ground station;
* :meth:`GroundStationLink.publish` — telemetry of the step.

Identity.  HEARTBEAT type MAV_TYPE_QUADROTOR, autopilot
MAV_AUTOPILOT_GENERIC, base_mode CUSTOM_MODE_ENABLED | MANUAL_INPUT_ENABLED
(| SAFETY_ARMED when armed), custom_mode 65536 (PX4 layout, main mode MANUAL:
MAVSDK and QGroundControl name it), system_status MAV_STATE_STANDBY (disarmed) /
MAV_STATE_ACTIVE (armed) / MAV_STATE_CRITICAL (armed while the loop reports the
simulator link lost, :meth:`GroundStationLink.set_sim_link_ok`).
HEARTBEAT's rate is fixed at 1 Hz; a change of the simulator-link health also
sends HEARTBEAT and SYS_STATUS at once.

Peers.  Everything sent goes to every address that sent a valid frame within
the last ``PEER_RECENT_S`` (5 s; :mod:`minmpc.proto.link` peer_mode
``"recent"``) — with signing, a validly signed one — and always to the latest
such sender: several ground stations can listen at once, and a stray or
hostile sender of a valid frame (a HEARTBEAT, a rejected MANUAL_CONTROL) only
adds itself, it never takes the telemetry away from the real ground station.

Addressing.  A message with a ``target_system`` that is neither our sysid
nor 0 (broadcast) is ignored and counted as ``other_target``; likewise a
``target_component`` that is neither our compid nor 0 (``other_component``).
Pilot input (MANUAL_CONTROL, RC_CHANNELS_OVERRIDE) must name our sysid
exactly (as PX4 and ArduPilot require): a broadcast is ``other_target`` too.

Pilot input (decoding in :mod:`minmpc.proto.manual`): MANUAL_CONTROL
x → pitch, y → roll, z → thrust (/1000), INT16_MAX keeps an axis;
RC_CHANNELS_OVERRIDE ch1 roll, ch2 pitch (1000 µs = full forward), ch3
throttle, 0 / UINT16_MAX keep an axis.  A message with an out-of-range axis is
rejected whole (reason ``out_of_range``; ``no_axes`` if it sets no axis),
with a warning logged at most once per second per reason.  The latest
accepted sticks are held (:meth:`~GroundStationLink.sticks`); they start
neutral with the hover thrust fraction m g / F_max.  Whether they are fresh
(age ≤ COM_RC_LOSS_T) is for the loop to act on — the link never replaces
stale sticks itself.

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

TIMESYNC: a request (tc1 = 0) is answered with tc1 = the link clock in ns and
ts1 copied; replies are ignored.

Telemetry (:meth:`GroundStationLink.publish`), rate-limited on the step time
``t_s`` (simulation time in lockstep), defaults:

=====================  ====================  ====================================================
message                default interval      content
=====================  ====================  ====================================================
ATTITUDE               every publish call    NED roll/pitch/yaw, FRD body rates (frames.state_to_ned)
LOCAL_POSITION_NED     every publish call    NED position, NED velocity
MINMPC_ROTOR_SPEED     every publish call    Ω (kHz), applied τ (N·m; NaN when not given)
MINMPC_BLEND           every publish call    λ, d_res, d_max, d_sat
MINMPC_SOLVER          every publish call    prep/feedback µs, QP status/iterations, failures, overruns
SYS_STATUS             1 s                   see :meth:`GroundStationLink.publish`
HEARTBEAT              1 s (link clock)      from :meth:`GroundStationLink.tick`, not configurable
=====================  ====================  ====================================================

MAV_CMD_SET_MESSAGE_INTERVAL changes any of the first six; ``force_all`` (a
constructor option, overridable per call) sends every enabled stream at every
call whatever its interval (lockstep runs that want complete telemetry); a
stream disabled with interval −1 stays off.

Signing (``signing_key``, 32 bytes; :mod:`minmpc.service.signing`).  With a key
every frame sent is MAVLink 2 signed, and only validly signed frames with a
fresh timestamp are handled: every handled message (commands, parameters,
pilot input, TIMESYNC) must be signed.  HEARTBEAT and RADIO_STATUS are
accepted unsigned but only counted (``received``; ``signing.allowed_unsigned``)
and never make their sender the peer, so nothing is sent until a ground
station has sent a valid signed frame.  Rejected frames are counted by reason
in ``rejected`` (``unsigned``, ``bad_signature``, ``replay``) and in
``signing.rejected``, summed in SYS_STATUS.errors_count4, and logged as a
warning at most once per second per reason (sender and message type, never
the key).
"""

from __future__ import annotations

import collections
import hashlib
import logging
import math
import re
import struct
import time
from dataclasses import dataclass
from typing import Callable, Mapping, Union

import numpy as np

from minmpc import __version__
from minmpc.pilot import StickInput, StickMapping
from minmpc.proto import mavlink_minmpc as mavlink
from minmpc.proto.framepack import frame_encoder
from minmpc.proto.frames import state_to_ned
from minmpc.proto.link import GCS_RECEIVE_BUDGET, MavlinkUdp
from minmpc.proto.manual import InputStatus, decode_manual_control, decode_rc_override, neutral_sticks
from minmpc.proto.wirecheck import fits
from minmpc.service.params import ParamSetResult, ParamStatus, ParamTable
from minmpc.service.signing import REASON_TEXT, LinkSigning

log = logging.getLogger(__name__)

__all__ = [
    "ArmEvent", "GcsEvent", "GroundStationLink", "ManualInputEvent", "PILOT_STATE_STREAMS",
    "ParamChangedEvent", "STREAMED",
    "decode_param_value", "encode_param_value", "firmware_version",
]

STATUSTEXT_LEN = 50
INT32_BYTEWISE_LIMIT = 1 << 23
WARN_INTERVAL_S = 1.0
HEARTBEAT_INTERVAL_S = 1.0
POLL_BUDGET_S = 0.002
"""Wall time the ground-station port may take per control step (2 ms of the 15 ms step; the control loop
shares it among its polls of one step, :meth:`GroundStationLink.poll` ``budget_s``): the rest stays
queued for the next step.  With :data:`~minmpc.proto.link.GCS_RECEIVE_BUDGET` on what is read
and parsed, the ground-station port's work per step is bounded in bytes, frames and time."""
PARAM_LIST_INTERVAL_S = 1.0
"""At most one full parameter list (13 PARAM_VALUE) per this long: further PARAM_REQUEST_LISTs are
coalesced into one list sent when the interval has passed (a flood of them cost a list each)."""

# Streams publish() can send, with their default interval: 0 = every call.
STREAMED: dict[int, tuple[str, float]] = {
    mavlink.MAVLINK_MSG_ID_ATTITUDE: ("ATTITUDE", 0.0),
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: ("LOCAL_POSITION_NED", 0.0),
    mavlink.MAVLINK_MSG_ID_MINMPC_ROTOR_SPEED: ("MINMPC_ROTOR_SPEED", 0.0),
    mavlink.MAVLINK_MSG_ID_MINMPC_BLEND: ("MINMPC_BLEND", 0.0),
    mavlink.MAVLINK_MSG_ID_MINMPC_SOLVER: ("MINMPC_SOLVER", 0.0),
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: ("SYS_STATUS", 1.0),
}

_STREAM_ENCODERS = {mid: frame_encoder(mavlink.mavlink_map[mid]) for mid in STREAMED}
_ATT, _LPN, _ROT = (mavlink.MAVLINK_MSG_ID_ATTITUDE, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
                    mavlink.MAVLINK_MSG_ID_MINMPC_ROTOR_SPEED)
_BLEND, _SOLVER, _SYS = (mavlink.MAVLINK_MSG_ID_MINMPC_BLEND, mavlink.MAVLINK_MSG_ID_MINMPC_SOLVER,
                         mavlink.MAVLINK_MSG_ID_SYS_STATUS)

PILOT_STATE_STREAMS = frozenset({mavlink.MAVLINK_MSG_ID_ATTITUDE, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
                                 mavlink.MAVLINK_MSG_ID_MINMPC_ROTOR_SPEED})
"""What a pilot bridge assembles its state from (minmpc.pilotproc.TelemetryAssembler)."""

CAPABILITIES = (mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
                | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT)

QP_STATUS_CODES = {"ok": mavlink.MINMPC_QP_STATUS_OK, "qp_failed": mavlink.MINMPC_QP_STATUS_QP_FAILED,
                   "nan": mavlink.MINMPC_QP_STATUS_NAN, "overrun": mavlink.MINMPC_QP_STATUS_OVERRUN}

_CONTROL_SENSORS = (mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
                    | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
                    | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
                    | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL)
_MOTORS = mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
_RC = mavlink.MAV_SYS_STATUS_SENSOR_RC_RECEIVER
# The state estimate is the simulator's (ground truth): the inertial sensors it stands for are present,
# enabled and healthy while the simulator link is, and so are the pre-arm checks (the service arms whenever
# it has a current state).  MAVSDK's health() reads these bits; without them it reported every field false.
_SENSORS = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
            | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink.MAV_SYS_STATUS_PREARM_CHECK)
CUSTOM_MODE_MANUAL = 1 << 16
"""HEARTBEAT.custom_mode: PX4's layout (main mode in bits 16-23), main mode 1 = MANUAL, so that MAVSDK and
QGroundControl name the one mode there is — the pilot flies, through the mixed-initiative assistance."""

# Integer MAV_PARAM_TYPEs accepted in PARAM_SET (bytewise: the value's low bytes, little endian).
_INT_PARAM_FORMATS = {
    mavlink.MAV_PARAM_TYPE_UINT8: "<B", mavlink.MAV_PARAM_TYPE_INT8: "<b",
    mavlink.MAV_PARAM_TYPE_UINT16: "<H", mavlink.MAV_PARAM_TYPE_INT16: "<h",
    mavlink.MAV_PARAM_TYPE_UINT32: "<I", mavlink.MAV_PARAM_TYPE_INT32: "<i",
}


# ---------------------------------------------------------------------- events


@dataclass(frozen=True)
class ManualInputEvent:
    """Accepted pilot input; ``source`` is ``"manual_control"`` or ``"rc_override"``."""

    sticks: StickInput
    source: str


@dataclass(frozen=True)
class ArmEvent:
    """MAV_CMD_COMPONENT_ARM_DISARM was accepted (the loop decides what arming means)."""

    armed: bool


@dataclass(frozen=True)
class ParamChangedEvent:
    """A PARAM_SET changed a parameter (already stored in the :class:`ParamTable`)."""

    name: str
    value: float | int


GcsEvent = Union[ManualInputEvent, ArmEvent, ParamChangedEvent]


# ---------------------------------------------------------------------- encodings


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


def _param_name(raw: str | bytes) -> str:
    if isinstance(raw, (bytes, bytearray)):
        raw = bytes(raw).split(b"\x00", 1)[0].decode("ascii", errors="replace")
    return str(raw).split("\x00", 1)[0]


_UINT_MAX = {bits: (1 << bits) - 1 for bits in (8, 16, 32, 64)}


def _uint(v: float, bits: int) -> int:
    """Clip to an unsigned field (NaN -> 0)."""
    if 0 <= v <= _UINT_MAX[bits]:  # (the common case; NaN fails it)
        return int(round(v))
    if not math.isfinite(v):
        return (1 << bits) - 1 if v > 0 else 0
    return int(min(max(round(v), 0), (1 << bits) - 1))


# ---------------------------------------------------------------------- the link


def _qp_status_code(qp) -> int:
    """The MINMPC_QP_STATUS code of a step's QP status: a :class:`minmpc.ocp.SolveStatus`, its value
    ("ok", "qp_failed", "nan", "overrun") or the code itself."""
    if hasattr(qp, "value"):
        qp = qp.value
    return QP_STATUS_CODES.get(qp, mavlink.MINMPC_QP_STATUS_QP_FAILED) if isinstance(qp, str) else int(qp)


def _solver_times_us(solver: Mapping) -> tuple[float, float, float]:
    """(prep, feedback, total) µs from a step's solver fields, in µs or ms; total defaults to prep + feedback."""
    def us(name: str) -> float | None:
        if f"{name}_us" in solver:
            return float(solver[f"{name}_us"])
        return float(solver[f"{name}_ms"]) * 1e3 if f"{name}_ms" in solver else None

    prep_us, fb_us = us("prep") or 0.0, us("feedback") or 0.0
    total_us = us("total")
    return prep_us, fb_us, prep_us + fb_us if total_us is None else total_us


@dataclass
class _Stream:
    name: str
    default_s: float
    interval_s: float | None  # None: disabled; 0: every call
    next_due: float | None = None
    last_t: float | None = None


class GroundStationLink:
    """MAVLink endpoint of the service for ground stations (see the module docstring).

    ``url`` as :class:`~minmpc.proto.link.MavlinkUdp` takes it; ``params`` the
    live parameter table; ``mapping`` supplies the hover thrust of the neutral
    sticks; ``clock`` (s) times heartbeats, input ages, TIMESYNC and warning
    rate limits.  ``dt_s`` is the controller period: SYS_STATUS.load is the
    solver time over it, and every-step streams report it as their interval.
    ``max_messages_per_poll`` bounds the work of one :meth:`poll`.  ``signing_key``
    (32 bytes, e.g. from :func:`~minmpc.service.signing.load_signing_key`) turns on
    MAVLink 2 signing (module docstring); :attr:`signing` is then its
    :class:`~minmpc.service.signing.LinkSigning`, else None.
    """

    def __init__(self, url: str, params: ParamTable, mapping: StickMapping, sysid: int = 1, compid: int = 1,
                 clock: Callable[[], float] = time.monotonic, *, dt_s: float = 0.015, force_all: bool = False,
                 max_messages_per_poll: int = 256, allow_remote: bool = False,
                 signing_key: bytes | None = None) -> None:
        if not (1 <= sysid <= 255 and 1 <= compid <= 255):
            raise ValueError("sysid and compid must be in 1..255")
        if not (math.isfinite(dt_s) and dt_s > 0):
            raise ValueError(f"dt_s must be positive, got {dt_s!r}")
        if max_messages_per_poll < 1:
            raise ValueError("max_messages_per_poll must be >= 1")
        self.signing: LinkSigning | None = None
        if signing_key is not None:
            self.signing = LinkSigning(signing_key, on_reject=self._on_signature_reject)  # validates the key first
        # "recent": answer every ground station heard from within PEER_RECENT_S, so that a stray
        # sender of one valid frame cannot take the telemetry away from the real one
        self.link = MavlinkUdp(url, source_system=sysid, source_component=compid, allow_remote=allow_remote,
                               peer_mode="recent", budget=GCS_RECEIVE_BUDGET)
        if self.signing is not None:
            self.signing.install(self.link)
        self.params = params
        self.mapping = mapping
        self.sysid = sysid
        self.compid = compid
        self.clock = clock
        self.dt_s = float(dt_s)
        self.force_all = force_all
        self.max_messages_per_poll = max_messages_per_poll
        p = mapping.params
        self.hover_thrust = min(max(p.mass_kg * p.gravity_mps2 / mapping.thrust_max_n, 0.0), 1.0)
        self._sticks = neutral_sticks(self.hover_thrust)
        self._input_t: float | None = None
        self._input_source: str | None = None
        self._armed = False
        self._next_heartbeat: float | None = None
        self._streams = {mid: _Stream(name, d, d) for mid, (name, d) in STREAMED.items()}
        self._last_sent: dict[int, tuple] = {}  # message id -> the fields of its last frame
        self._received: collections.Counter = collections.Counter()
        self._sent: collections.Counter = collections.Counter()
        self._rejected: collections.Counter = collections.Counter()
        self._handler_failed_types: set[str] = set()  # message types whose handler raised (logged once each)
        self._rejected_inputs = 0
        self._budget_exhausted = 0  # polls that stopped at their time budget with input still queued
        self._param_list_next = -math.inf  # clock time from which the next full list may go out
        self._param_list_pending = False  # a list was asked for before that: sent by tick() then
        self._warned: dict[str, tuple[float, int]] = {}
        self._statustext_id = 0
        self._param_version = params.version
        self._param_snapshot = params.as_dict()
        self._last_qp_ok = True
        self._last_failures = 0
        self._last_overruns = 0
        self._last_total_us = 0.0
        self._sim_ok = True
        self.uid = int.from_bytes(hashlib.blake2b(f"minmpc:{sysid}:{compid}".encode(), digest_size=8).digest(),
                                  "little") | 1

    # ------------------------------------------------------------------ plumbing

    @property
    def port(self) -> int:
        """The local UDP port (the bound one for ``udpin:…:0``)."""
        return self.link.local_port

    @property
    def connected(self) -> bool:
        """True once a ground station has sent a valid frame (there is someone to answer)."""
        return self.link.peer is not None

    def close(self) -> None:
        self.link.close()

    def __enter__(self) -> "GroundStationLink":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _send(self, msg) -> None:
        self._sent[msg.get_type()] += 1
        self.link.send(msg)

    def _reject(self, reason: str, text: str | None = None) -> None:
        self._rejected[reason] += 1
        if text is None:
            return
        now = self.clock()
        last = self._warned.get(reason)
        if last is None or now - last[0] >= WARN_INTERVAL_S:
            suppressed = 0 if last is None else last[1]
            more = f" ({suppressed} similar suppressed)" if suppressed else ""
            log.warning("%s%s", text, more)
            self._warned[reason] = (now, 0)
        else:
            self._warned[reason] = (last[0], last[1] + 1)

    def counters(self) -> dict:
        """``received`` by message type, ``sent`` by type, ``rejected`` by reason,
        ``rejected_inputs`` (pilot input only), ``poll_budget_exhausted`` (polls that left input
        queued for the next one at their time budget), the link's own ``link`` counters and
        ``signing`` (None without a key; else :meth:`LinkSigning.counters`)."""
        lc = self.link.counters
        return {
            "received": dict(self._received),
            "sent": dict(self._sent),
            "rejected": dict(self._rejected),
            "rejected_inputs": self._rejected_inputs,
            "poll_budget_exhausted": self._budget_exhausted,
            "link": {"frames_ok": lc.frames_ok, "bad_frames": lc.bad_frames, "datagrams": lc.datagrams,
                     "rejected": dict(lc.rejected)},
            "signing": None if self.signing is None else self.signing.counters(),
        }

    def _on_signature_reject(self, reason: str, mtype: str, src_system: int, src_component: int) -> None:
        self._reject(reason, f"rejected {mtype} from {src_system}/{src_component}: {REASON_TEXT[reason]}")

    # ------------------------------------------------------------------ state

    @property
    def armed(self) -> bool:
        """Armed as reported in HEARTBEAT: set by an accepted arm command and by :meth:`publish`."""
        return self._armed

    @property
    def sim_link_ok(self) -> bool:
        """False while the loop reports the simulator link lost (see :meth:`set_sim_link_ok`)."""
        return self._sim_ok

    def set_sim_link_ok(self, ok: bool) -> None:
        """The loop's verdict on the simulator link.  Lost: HEARTBEAT system_status
        MAV_STATE_CRITICAL while armed, SYS_STATUS control and motor-output health bits
        clear.  A change sends HEARTBEAT and SYS_STATUS at once (if a ground station is known)."""
        ok = bool(ok)
        if ok == self._sim_ok:
            return
        self._sim_ok = ok
        if self.connected:
            self.send_heartbeat()
            if self._streams[mavlink.MAVLINK_MSG_ID_SYS_STATUS].interval_s is not None:
                self._stream_send(mavlink.MAVLINK_MSG_ID_SYS_STATUS, self._sys_status(self._last_total_us))

    def set_armed(self, armed: bool) -> None:
        self._armed = bool(armed)

    def sticks(self) -> StickInput:
        """The latest accepted sticks (neutral with hover thrust before any input)."""
        return self._sticks

    @property
    def input_source(self) -> str | None:
        """``"manual_control"``, ``"rc_override"``, or None before any input."""
        return self._input_source

    def input_age_s(self) -> float:
        """Seconds since the latest accepted pilot input (``inf`` before any)."""
        if self._input_t is None:
            return math.inf
        return max(self.clock() - self._input_t, 0.0)

    def input_fresh(self) -> bool:
        """The latest input is at most COM_RC_LOSS_T old."""
        return self.input_age_s() <= self.params.input_timeout_s

    # ------------------------------------------------------------------ receive

    def poll(self, timeout_s: float = 0.0, budget_s: float = POLL_BUDGET_S) -> list[GcsEvent]:
        """Handle what has arrived: wait up to ``timeout_s`` for the first message, then take
        whatever else is pending, at most ``max_messages_per_poll`` messages and ``budget_s`` of
        handling in all (what is left waits for the next poll; the control loop passes what is
        left of its per-step budget, :data:`POLL_BUDGET_S`)."""
        events: list[GcsEvent] = []
        msg = self.link.recv(timeout_s)
        t_end = time.perf_counter() + budget_s  # from the first message on: waiting for it is no work
        n = 0
        while msg is not None:
            self._handle(msg, events)
            n += 1
            if n >= self.max_messages_per_poll:
                break
            if time.perf_counter() >= t_end:
                self._budget_exhausted += 1  # not a rejection: the rest waits for the next poll
                break
            msg = self.link.recv(0.0)
        return events

    def _target_ok(self, msg, sys_field: str = "target_system", comp_field: str | None = "target_component",
                   exact: bool = False) -> bool:
        ts = getattr(msg, sys_field, 0)
        if ts != self.sysid and (exact or ts != 0):
            self._reject("other_target")
            return False
        if comp_field is not None:
            tc = getattr(msg, comp_field, 0)
            if tc not in (0, self.compid):
                self._reject("other_component")
                return False
        return True

    def _handle(self, msg, events: list[GcsEvent]) -> None:
        mtype = msg.get_type()
        self._received[mtype] += 1
        handler = self._HANDLERS.get(mtype)
        if handler is None:
            return
        if self.signing is not None and not msg.get_signed():
            # only allow-listed types get here unsigned, and none has a handler; kept as a second lock
            self._reject("unsigned", f"rejected {mtype} from {msg.get_srcSystem()}/{msg.get_srcComponent()}: "
                                     f"{REASON_TEXT['unsigned']}")
            return
        try:
            handler(self, msg, events)
        except Exception as exc:  # the barrier: no frame a peer can send may end the service
            self._on_handler_error(msg, mtype, exc)

    def _on_handler_error(self, msg, mtype: str, exc: Exception) -> None:
        """A handler raised: counted (``rejected.handler_error``), logged with its traceback the first
        time for each message type (then rate-limited), a command NACKed (MAV_RESULT_FAILED); the loop
        flies on.  Range checks (:mod:`minmpc.proto.wirecheck`) should make this unreachable."""
        first = mtype not in self._handler_failed_types
        self._handler_failed_types.add(mtype)
        if first:
            log.error("%s handler raised on a frame from %d/%d; frame ignored, service continues",
                      mtype, msg.get_srcSystem(), msg.get_srcComponent(), exc_info=exc)
        self._reject("handler_error", f"{mtype} from {msg.get_srcSystem()}/{msg.get_srcComponent()} raised "
                                      f"{type(exc).__name__}: {exc}; ignored")
        if mtype in ("COMMAND_LONG", "COMMAND_INT"):
            try:
                self._ack(msg, msg.command, mavlink.MAV_RESULT_FAILED)
            except Exception:  # the NACK itself cannot be sent: counted, nothing else to do
                self._rejected["nack_failed"] += 1

    def _on_manual_control(self, msg, events: list[GcsEvent]) -> None:
        if not self._target_ok(msg, "target", None, exact=True):
            return
        dec = decode_manual_control(msg.x, msg.y, msg.z, msg.r, self._sticks)
        self._on_input(dec, "manual_control", events)

    def _on_rc_override(self, msg, events: list[GcsEvent]) -> None:
        if not self._target_ok(msg, exact=True):
            return
        dec = decode_rc_override(msg.chan1_raw, msg.chan2_raw, msg.chan3_raw, msg.chan4_raw, self._sticks)
        self._on_input(dec, "rc_override", events)

    def _on_input(self, dec, source: str, events: list[GcsEvent]) -> None:
        if dec.status is InputStatus.RELEASED:
            # the override is released: from now on there is no pilot input (the input-loss authority takes
            # over at once, as when a joystick is unplugged), counted, not a rejection
            self._rejected["input_released"] += 1
            if self._input_t is not None:
                log.info("%s: the ground station released the override; no pilot input now", source)
            self._input_t = None
            return
        if dec.status is not InputStatus.ACCEPTED:
            self._rejected_inputs += 1
            self._reject(dec.status.value, f"rejected {source}: {dec.reason}")
            return
        self._sticks = dec.sticks
        self._input_t = self.clock()
        self._input_source = source
        events.append(ManualInputEvent(dec.sticks, source))

    def _on_timesync(self, msg, events: list[GcsEvent]) -> None:
        if not self._target_ok(msg):
            return
        if msg.tc1 != 0:
            return  # a reply to someone's request: we do not sync our own clock
        self._send(self.link.mav.timesync_encode(int(round(self.clock() * 1e9)), msg.ts1))

    # ------------------------------------------------------------------ commands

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
            return R.MAV_RESULT_ACCEPTED, lambda: self._send(_STREAM_ENCODERS[mid].message(*last))
        return R.MAV_RESULT_DENIED, None

    # ------------------------------------------------------------------ parameters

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

    _HANDLERS: Mapping[str, Callable] = {}

    # ------------------------------------------------------------------ send

    def send_heartbeat(self) -> None:
        R = mavlink
        base = R.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | R.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        if self._armed:
            base |= R.MAV_MODE_FLAG_SAFETY_ARMED
        status = R.MAV_STATE_ACTIVE if self._armed else R.MAV_STATE_STANDBY
        if self._armed and not self._sim_ok:
            status = R.MAV_STATE_CRITICAL
        self._send(self.link.mav.heartbeat_encode(R.MAV_TYPE_QUADROTOR, R.MAV_AUTOPILOT_GENERIC, base,
                                                  CUSTOM_MODE_MANUAL, status))

    def send_autopilot_version(self) -> None:
        self._send(self.link.mav.autopilot_version_encode(
            CAPABILITIES, firmware_version(), 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, self.uid))

    def tick(self) -> bool:
        """Call every loop iteration: HEARTBEAT when due (1 Hz of the clock; True if sent) and
        PARAM_VALUE for parameters changed outside the link."""
        self._sync_params()
        now = self.clock()
        if self._param_list_pending and now >= self._param_list_next:
            self._send_param_list()
        if self._next_heartbeat is not None and now < self._next_heartbeat:
            return False
        self.send_heartbeat()
        nxt = (now if self._next_heartbeat is None else self._next_heartbeat) + HEARTBEAT_INTERVAL_S
        self._next_heartbeat = nxt if nxt > now else now + HEARTBEAT_INTERVAL_S
        return True

    def statustext(self, severity: int, text: str) -> None:
        """STATUSTEXT; text longer than 50 characters goes out in chunks (id / chunk_seq)."""
        data = str(text).encode("ascii", errors="replace")
        if len(data) <= STATUSTEXT_LEN:
            self._send(self.link.mav.statustext_encode(severity, data))
            return
        self._statustext_id = self._statustext_id % 65535 + 1
        chunks = [data[i:i + STATUSTEXT_LEN] for i in range(0, len(data), STATUSTEXT_LEN)]
        if len(chunks[-1]) == STATUSTEXT_LEN:
            chunks.append(b"")  # a full last chunk does not end the sequence
        for seq, chunk in enumerate(chunks[:256]):
            self._send(self.link.mav.statustext_encode(severity, chunk, self._statustext_id, seq))

    # ------------------------------------------------------------------ streams

    def set_message_interval(self, message_id: int, interval_us: float) -> bool:
        """SET_MESSAGE_INTERVAL semantics: -1 disables, 0 restores the default, > 0 µs.
        False if ``message_id`` is not streamed by :meth:`publish`, the interval is invalid (not an integer
        that MESSAGE_INTERVAL's int32 ``interval_us`` can carry, or below -1), or it would
        slow or disable one of :data:`PILOT_STATE_STREAMS` (the pilot bridge's state: every step)."""
        s = self._streams.get(message_id)
        # an interval GET_MESSAGE_INTERVAL could not report back (int32 µs) is refused here, not later
        if s is None or not fits("MESSAGE_INTERVAL", "interval_us", interval_us) or interval_us < -1:
            return False
        slower = interval_us == -1 or interval_us * 1e-6 > max(s.default_s, self.dt_s)
        if message_id in PILOT_STATE_STREAMS and slower:
            # streams are shared by every ground station: one sender must not starve the pilot bridge's
            # state (it needs every step), so these can be restored but neither slowed nor disabled
            self._rejected["pilot_stream_floor"] += 1
            return False
        if interval_us == -1:
            s.interval_s = None
        elif interval_us == 0:
            s.interval_s = s.default_s
        elif interval_us > 0:
            s.interval_s = float(interval_us) * 1e-6
        else:
            return False
        s.next_due = None
        return True

    def message_interval_us(self, message_id: int) -> int:
        """MESSAGE_INTERVAL.interval_us: -1 disabled, 0 not available, else µs (every-step = dt)."""
        if message_id == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            return int(HEARTBEAT_INTERVAL_S * 1e6)
        s = self._streams.get(message_id)
        if s is None:
            return 0
        if s.interval_s is None:
            return -1
        return int(round(max(s.interval_s, self.dt_s) * 1e6))

    def _due(self, mid: int, t_s: float, force: bool) -> bool:
        s = self._streams[mid]
        if s.interval_s is None:
            return False
        if s.last_t is not None and t_s < s.last_t:
            s.next_due = None  # time went backwards: a new run
        s.last_t = t_s
        if force or s.interval_s == 0.0 or s.next_due is None or t_s >= s.next_due - 1e-9:
            base = t_s if s.next_due is None or force else s.next_due
            nxt = base + s.interval_s
            s.next_due = nxt if nxt > t_s else t_s + s.interval_s
            return True
        return False

    def _stream_send(self, mid: int, fields: tuple) -> None:
        """A stream's frame straight from its fields (:mod:`minmpc.proto.framepack`), kept for REQUEST_MESSAGE."""
        enc = _STREAM_ENCODERS[mid]
        self._last_sent[mid] = fields
        self._sent[enc.msgname] += 1
        enc.send(self.link.mav, *fields)

    def publish(self, t_s: float, xi: np.ndarray, blend: Mapping, solver: Mapping, armed: bool, step: int, *,
                tau_nm: np.ndarray | None = None, force_all: bool | None = None,
                force_state: bool = False, streams: frozenset[int] | None = None) -> list[str]:
        """Send the step's telemetry that is due; returns the names sent.

        ``xi`` the model state (16,) ENU/FLU (converted by ``frames.state_to_ned``);
        ``blend`` as the step log writes it: ``lambda``, ``d_res_m``, ``d_max_m``,
        ``d_sat_m``; ``solver`` likewise: ``prep_ms``, ``feedback_ms`` (or
        ``prep_us``/``feedback_us``), ``total_ms`` or ``total_us`` (optional, default
        prep + feedback), ``qp_status``
        ("ok"/"qp_failed"/"nan"/"overrun" or the MINMPC_QP_STATUS code),
        ``qp_iter``, ``failures``, ``overruns``; ``armed`` the loop's arming state
        (HEARTBEAT follows it); ``tau_nm`` (4,) the applied torques.

        SYS_STATUS: sensors present = rate/attitude/altitude/position control,
        motor outputs and RC receiver (the pilot input); enabled = RC receiver
        always, the rest while armed; healthy = control bits while the last QP
        status is ok, motor outputs always, RC receiver while the input is fresh
        — except that control bits and motor outputs are clear while the loop
        reports the simulator link lost (:meth:`set_sim_link_ok`).
        load = solver time / dt in permille (≤ 1000); battery unknown
        (UINT16_MAX, −1, −1); drop_rate_comm = bad frames / all frames (c%);
        errors_comm = bad frames; errors_count1 = rejected pilot inputs,
        errors_count2 = solver failures, errors_count3 = overruns, errors_count4 =
        frames rejected by signing (unsigned, bad signature, replay; 0 without a key).

        Until a ground station has sent a valid frame nothing is built or sent.
        ``force_all`` sends every enabled stream now whatever its rate;
        ``force_state`` only the pilot's view of the state (ATTITUDE,
        LOCAL_POSITION_NED, MINMPC_ROTOR_SPEED), the others at their rates: a
        lockstep pilot needs the state of every step, not the rest.  ``streams``
        (message ids, e.g. :data:`PILOT_STATE_STREAMS`) limits this call to those
        streams: a lockstep service re-sending a state to its pilot repeats only
        the pilot's state.
        """
        force = self.force_all if force_all is None else force_all
        self._armed = bool(armed)
        if not self.connected:
            return []  # nobody to send to: build nothing (intervals start with the first ground station)
        t_s = float(t_s)
        R = mavlink
        sent: list[str] = []

        t_ms = _uint(t_s * 1e3, 32)
        t_us = _uint(t_s * 1e6, 64)
        step = _uint(step, 32)
        qp_code = _qp_status_code(solver.get("qp_status", 0))
        self._last_qp_ok = qp_code == R.MINMPC_QP_STATUS_OK
        self._last_failures = int(solver.get("failures", 0))
        self._last_overruns = int(solver.get("overruns", 0))
        prep_us, fb_us, total_us = _solver_times_us(solver)

        def due(mid: int) -> bool:
            if streams is not None and mid not in streams:
                return False
            return self._due(mid, t_s, force or (force_state and mid in PILOT_STATE_STREAMS))

        send = self._stream_send
        # (each due() call advances its stream's schedule: asked once per stream, in this order)
        att, lpn, rot = due(_ATT), due(_LPN), due(_ROT)
        with self.link.batch():  # the step's streams leave as one datagram
            if att or lpn or rot:
                ned = state_to_ned(xi)  # converted once, and only if a state stream is due
                if att:
                    send(_ATT, (t_ms, *ned.euler_ned_rad, *ned.rate_frd_radps))
                    sent.append("ATTITUDE")
                if lpn:
                    send(_LPN, (t_ms, *ned.pos_ned_m, *ned.vel_ned_mps))
                    sent.append("LOCAL_POSITION_NED")
                if rot:
                    tau = (math.nan,) * 4 if tau_nm is None else tuple(np.asarray(tau_nm, float).reshape(4).tolist())
                    send(_ROT, (t_us, ned.omega_khz, tau))
                    sent.append("MINMPC_ROTOR_SPEED")
            if due(_BLEND):
                lam = blend.get("lambda", blend.get("ph_lambda", blend.get("lam", math.nan)))
                send(_BLEND, (t_us, step, float(lam), float(blend.get("d_res_m", math.nan)),
                              float(blend.get("d_max_m", math.nan)), float(blend.get("d_sat_m", math.nan))))
                sent.append("MINMPC_BLEND")
            if due(_SOLVER):
                send(_SOLVER, (t_us, step, _uint(prep_us, 32), _uint(fb_us, 32), _uint(qp_code, 8),
                               _uint(float(solver.get("qp_iter", 0)), 8), _uint(self._last_failures, 32),
                               _uint(self._last_overruns, 32)))
                sent.append("MINMPC_SOLVER")
            if due(_SYS):
                send(_SYS, self._sys_status(total_us))
                sent.append("SYS_STATUS")
        return sent

    def _sys_status(self, total_us: float):
        present = _CONTROL_SENSORS | _MOTORS | _RC | _SENSORS
        enabled = _RC | _SENSORS | ((_CONTROL_SENSORS | _MOTORS) if self._armed else 0)
        self._last_total_us = total_us
        control = (_MOTORS | _SENSORS | (_CONTROL_SENSORS if self._last_qp_ok else 0)) if self._sim_ok else 0
        health = control | (_RC if self.input_fresh() else 0)
        load = _uint(min(total_us / (self.dt_s * 1e6) * 1000.0, 1000.0), 16)
        lc = self.link.counters
        frames = lc.frames_ok + lc.bad_frames
        drop = _uint(lc.bad_frames / frames * 10000.0, 16) if frames else 0
        return (present, enabled, health, load, 65535, -1, -1, min(drop, 10000), _uint(lc.bad_frames, 16),
                _uint(self._rejected_inputs, 16), _uint(self._last_failures, 16), _uint(self._last_overruns, 16),
                _uint(0 if self.signing is None else self.signing.rejected_total, 16), 0, 0, 0)


GroundStationLink._HANDLERS = {
    "MANUAL_CONTROL": GroundStationLink._on_manual_control,
    "RC_CHANNELS_OVERRIDE": GroundStationLink._on_rc_override,
    "COMMAND_LONG": GroundStationLink._on_command_long,
    "COMMAND_INT": GroundStationLink._on_command_int,
    "PARAM_REQUEST_LIST": GroundStationLink._on_param_request_list,
    "PARAM_REQUEST_READ": GroundStationLink._on_param_request_read,
    "PARAM_SET": GroundStationLink._on_param_set,
    "TIMESYNC": GroundStationLink._on_timesync,
}
