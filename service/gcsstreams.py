"""The ground-station link's telemetry streams (a part of :class:`minmpc.service.gcs.GroundStationLink`).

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
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping

import numpy as np

from minmpc.proto import mavlink_minmpc as mavlink
from minmpc.proto.framepack import frame_encoder
from minmpc.proto.frames import state_to_ned
from minmpc.proto.wirecheck import fits

__all__ = ["HEARTBEAT_INTERVAL_S", "PILOT_STATE_STREAMS", "QP_STATUS_CODES", "STREAMED", "STREAM_ENCODERS",
           "TelemetryStreams"]

HEARTBEAT_INTERVAL_S = 1.0

# Streams publish() can send, with their default interval: 0 = every call.
STREAMED: dict[int, tuple[str, float]] = {
    mavlink.MAVLINK_MSG_ID_ATTITUDE: ("ATTITUDE", 0.0),
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: ("LOCAL_POSITION_NED", 0.0),
    mavlink.MAVLINK_MSG_ID_MINMPC_ROTOR_SPEED: ("MINMPC_ROTOR_SPEED", 0.0),
    mavlink.MAVLINK_MSG_ID_MINMPC_BLEND: ("MINMPC_BLEND", 0.0),
    mavlink.MAVLINK_MSG_ID_MINMPC_SOLVER: ("MINMPC_SOLVER", 0.0),
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: ("SYS_STATUS", 1.0),
}

STREAM_ENCODERS = {mid: frame_encoder(mavlink.mavlink_map[mid]) for mid in STREAMED}
_ATT, _LPN, _ROT = (mavlink.MAVLINK_MSG_ID_ATTITUDE, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
                    mavlink.MAVLINK_MSG_ID_MINMPC_ROTOR_SPEED)
_BLEND, _SOLVER, _SYS = (mavlink.MAVLINK_MSG_ID_MINMPC_BLEND, mavlink.MAVLINK_MSG_ID_MINMPC_SOLVER,
                         mavlink.MAVLINK_MSG_ID_SYS_STATUS)

PILOT_STATE_STREAMS = frozenset({mavlink.MAVLINK_MSG_ID_ATTITUDE, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
                                 mavlink.MAVLINK_MSG_ID_MINMPC_ROTOR_SPEED})
"""What a pilot bridge assembles its state from (minmpc.pilotproc.TelemetryAssembler)."""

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


_UINT_MAX = {bits: (1 << bits) - 1 for bits in (8, 16, 32, 64)}


def _uint(v: float, bits: int) -> int:
    """Clip to an unsigned field (NaN -> 0)."""
    if 0 <= v <= _UINT_MAX[bits]:  # (the common case; NaN fails it)
        return int(round(v))
    if not math.isfinite(v):
        return (1 << bits) - 1 if v > 0 else 0
    return int(min(max(round(v), 0), (1 << bits) - 1))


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


class TelemetryStreams:
    """The streams of the table above, their intervals (SET/GET_MESSAGE_INTERVAL) and :meth:`publish`;
    mixed into GroundStationLink, whose constructor sets ``_streams`` and the counters used here."""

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
        enc = STREAM_ENCODERS[mid]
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
                lam = blend.get("lambda", math.nan)  # (minmpc.summary.blend_fields' names)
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
