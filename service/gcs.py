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

TIMESYNC: a request (tc1 = 0) is answered with tc1 = the link clock in ns and
ts1 copied; replies are ignored.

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

The link is one class made of one module per concern: commands in
:mod:`minmpc.service.gcscommands`, parameters in :mod:`minmpc.service.gcsparams`,
telemetry streams in :mod:`minmpc.service.gcsstreams`, the events handed to the
loop in :mod:`minmpc.service.gcsevents`; this module keeps the receiving (pilot
input, TIMESYNC, the handler barrier), the identity (HEARTBEAT, STATUSTEXT) and
the state they share.
"""

from __future__ import annotations

import collections
import hashlib
import logging
import math
import time
from typing import Callable, Mapping

from minmpc.layout import StickInput
from minmpc.pilot import StickMapping
from minmpc.proto import mavlink_minmpc as mavlink
from minmpc.proto.link import GCS_RECEIVE_BUDGET, MavlinkUdp
from minmpc.proto.manual import InputStatus, decode_manual_control, decode_rc_override, neutral_sticks
from minmpc.service.gcscommands import CAPABILITIES, CommandProtocol, firmware_version
from minmpc.service.gcsevents import ArmEvent, GcsEvent, ManualInputEvent, ParamChangedEvent
from minmpc.service.gcsparams import PARAM_LIST_INTERVAL_S, ParamProtocol, decode_param_value, encode_param_value
from minmpc.service.gcsstreams import (HEARTBEAT_INTERVAL_S, PILOT_STATE_STREAMS, STREAMED, TelemetryStreams,
                                       _Stream)
from minmpc.service.params import ParamTable
from minmpc.service.signing import REASON_TEXT, LinkSigning

log = logging.getLogger(__name__)

__all__ = [  # (the events, streams and encodings are re-exported: their users import them from here)
    "ArmEvent", "CAPABILITIES", "GcsEvent", "GroundStationLink", "ManualInputEvent", "PARAM_LIST_INTERVAL_S",
    "PILOT_STATE_STREAMS", "POLL_BUDGET_S", "ParamChangedEvent", "STREAMED",
    "decode_param_value", "encode_param_value", "firmware_version",
]

STATUSTEXT_LEN = 50
INT32_BYTEWISE_LIMIT = 1 << 23
WARN_INTERVAL_S = 1.0
POLL_BUDGET_S = 0.002
READ_RESERVE_S = 0.0006
"""What one read of a full batch of the ground-station port costs to parse (32 frames, measured about 0.6 ms):
a poll does not start one in the last this much of its budget."""
"""Wall time the ground-station port may take per control step (2 ms of the 15 ms step; the control loop
shares it among its polls of one step, :meth:`GroundStationLink.poll` ``budget_s``): the rest stays
queued for the next step.  With :data:`~minmpc.proto.link.GCS_RECEIVE_BUDGET` on what is read
and parsed, the ground-station port's work per step is bounded in bytes, frames and time."""

CUSTOM_MODE_MANUAL = 1 << 16
"""HEARTBEAT.custom_mode: PX4's layout (main mode in bits 16-23), main mode 1 = MANUAL, so that MAVSDK and
QGroundControl name the one mode there is — the pilot flies, through the mixed-initiative assistance."""


# ---------------------------------------------------------------------- the link


class GroundStationLink(ParamProtocol, CommandProtocol, TelemetryStreams):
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
        t0 = time.perf_counter()
        msg = self.link.recv(timeout_s)
        # the budget runs from the first message on (waiting for it is no work), but the first read's parsing
        # is work: with no wait (the control loop's polls) it counts from the call
        t_end = (t0 if timeout_s <= 0.0 else time.perf_counter()) + budget_s
        n = 0
        while msg is not None:
            self._handle(msg, events)
            n += 1
            if n >= self.max_messages_per_poll:
                break
            now = time.perf_counter()
            # (reading the socket again parses a whole batch, GCS_RECEIVE_BUDGET: not started in the last
            # READ_RESERVE_S of the budget, so that the poll ends near it rather than a batch past it)
            if now >= t_end or (not self.link.queued and now >= t_end - READ_RESERVE_S):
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
