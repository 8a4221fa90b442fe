"""The service's ground-station link (service/gcs.py) over loopback UDP, with a pymavlink peer."""

from __future__ import annotations

import logging
import math
import socket
import struct
import time

import numpy as np
import pytest

from minmpc import __version__
from minmpc.model import QuadrotorParams, StateIndex, hover_state
from minmpc.pilot import StickMapping
from minmpc.proto import mavlink_minmpc as mavlink
from minmpc.proto.frames import state_to_ned
from minmpc.proto.link import MavlinkUdp
from minmpc.service.gcs import (
    ArmEvent,
    PILOT_STATE_STREAMS,
    GroundStationLink,
    ManualInputEvent,
    ParamChangedEvent,
    decode_param_value,
    encode_param_value,
    firmware_version,
)
from minmpc.service.params import ParamTable

INT16_MAX = 32767
QUIET_S = 0.1


class FakeClock:
    def __init__(self, t: float = 100.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


class Rig:
    """A GroundStationLink on a free port and a GCS-like peer (sysid 255, compid 190)."""

    def __init__(self, horizon_steps: int = 50, **kw) -> None:
        self.clock = FakeClock()
        self.params = ParamTable(horizon_steps=horizon_steps)
        self.mapping = StickMapping(QuadrotorParams())
        self.gcs = GroundStationLink("udpin:127.0.0.1:0", self.params, self.mapping, clock=self.clock, **kw)
        self.peer = MavlinkUdp(f"udpout:127.0.0.1:{self.gcs.port}", source_system=255, source_component=190)
        # a GCS announces itself first; that is how the udpin side learns whom to answer
        self.peer.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        assert self.gcs.poll(1.0) == []
        assert self.gcs.connected

    def close(self) -> None:
        self.gcs.close()
        self.peer.close()

    def exchange(self, send) -> list:
        """Peer sends (``send(peer.mav)``), the link handles it; returns the events."""
        send(self.peer.mav)
        return self.gcs.poll(1.0)

    def take(self, n: int, timeout_s: float = 1.0) -> list:
        """The next ``n`` messages the peer receives (any type), in order."""
        out = []
        deadline = time.monotonic() + timeout_s
        while len(out) < n:
            m = self.peer.recv(max(deadline - time.monotonic(), 0.0))
            if m is None:
                raise AssertionError(f"got {len(out)} of {n} messages: {[x.get_type() for x in out]}")
            out.append(m)
        return out

    def drain(self, quiet_s: float = QUIET_S) -> list:
        """Everything the peer receives until ``quiet_s`` passes without a message."""
        out = []
        while (m := self.peer.recv(quiet_s)) is not None:
            out.append(m)
        return out

    def command(self, command: int, *params: float, target_system: int = 1, target_component: int = 1,
                as_int: bool = False) -> list:
        p = list(params) + [0.0] * (7 - len(params))
        if as_int:
            return self.exchange(lambda m: m.command_int_send(target_system, target_component, 0, command, 0, 0,
                                                              p[0], p[1], p[2], p[3], int(p[4]), int(p[5]), p[6]))
        return self.exchange(lambda m: m.command_long_send(target_system, target_component, command, 0, *p))


@pytest.fixture
def rig():
    r = Rig()
    yield r
    r.close()


def _types(msgs) -> list[str]:
    return [m.get_type() for m in msgs]


def _bytewise_int(f: float) -> int:
    return struct.unpack("<i", struct.pack("<f", f))[0]


def _bytewise_float(i: int) -> float:
    return struct.unpack("<f", struct.pack("<i", i))[0]


# ---------------------------------------------------------------------- heartbeat, commands


def test_heartbeat_fields_and_rate(rig):
    assert rig.gcs.tick() is True
    (hb,) = rig.take(1)
    assert hb.get_type() == "HEARTBEAT"
    assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1
    assert hb.type == mavlink.MAV_TYPE_QUADROTOR and hb.autopilot == mavlink.MAV_AUTOPILOT_GENERIC
    assert hb.base_mode == mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
    assert hb.system_status == mavlink.MAV_STATE_STANDBY and hb.custom_mode == 65536
    assert hb.mavlink_version == 3
    sent = []
    for _ in range(400):  # 4 s of a 10 ms loop
        rig.clock.t += 0.01
        sent.append(rig.gcs.tick())
    assert 3 <= sum(sent) <= 4
    assert _types(rig.drain()) == ["HEARTBEAT"] * sum(sent)


def test_arm_disarm(rig):
    ev = rig.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
    assert ev == [ArmEvent(True)] and rig.gcs.armed
    (ack,) = rig.take(1)
    assert ack.get_type() == "COMMAND_ACK"
    assert ack.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM and ack.result == mavlink.MAV_RESULT_ACCEPTED
    assert ack.target_system == 255 and ack.target_component == 190
    rig.gcs.tick()
    (hb,) = rig.take(1)
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED and hb.system_status == mavlink.MAV_STATE_ACTIVE
    assert rig.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0.0, as_int=True) == [ArmEvent(False)]
    assert rig.take(1)[0].result == mavlink.MAV_RESULT_ACCEPTED and not rig.gcs.armed
    assert rig.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 3.0) == []
    assert rig.take(1)[0].result == mavlink.MAV_RESULT_DENIED


def test_request_autopilot_version(rig):
    rig.command(mavlink.MAV_CMD_REQUEST_MESSAGE, float(mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION))
    ack, av = rig.take(2)
    assert ack.get_type() == "COMMAND_ACK" and ack.result == mavlink.MAV_RESULT_ACCEPTED
    assert ack.command == mavlink.MAV_CMD_REQUEST_MESSAGE
    assert av.get_type() == "AUTOPILOT_VERSION"
    for bit in (mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2, mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT,
                mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE):
        assert av.capabilities & bit
    assert av.flight_sw_version == firmware_version(__version__)
    major, minor, patch = (int(x) for x in __version__.split(".")[:3])
    assert av.flight_sw_version >> 8 == (major << 16) | (minor << 8) | patch
    assert av.uid != 0
    # the legacy command, and COMMAND_INT
    rig.command(mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1.0, as_int=True)
    ack, av2 = rig.take(2)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED and av2.get_type() == "AUTOPILOT_VERSION"
    assert av2.uid == av.uid


def test_request_message_heartbeat_param_and_unknown(rig):
    rig.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 0.0)
    ack, hb = rig.take(2)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED and hb.get_type() == "HEARTBEAT"
    rig.command(mavlink.MAV_CMD_REQUEST_MESSAGE, float(mavlink.MAVLINK_MSG_ID_PARAM_VALUE), 2.0)
    ack, pv = rig.take(2)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED and pv.param_id == rig.params.name_at(2)
    rig.command(mavlink.MAV_CMD_REQUEST_MESSAGE, float(mavlink.MAVLINK_MSG_ID_ATTITUDE))
    assert rig.take(1)[0].result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED  # nothing published yet
    rig.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 24.0)  # GPS_RAW_INT: not something we have
    assert rig.take(1)[0].result == mavlink.MAV_RESULT_DENIED


def test_unsupported_and_set_mode(rig):
    rig.command(mavlink.MAV_CMD_NAV_TAKEOFF)
    (ack,) = rig.take(1)
    assert ack.command == mavlink.MAV_CMD_NAV_TAKEOFF and ack.result == mavlink.MAV_RESULT_UNSUPPORTED
    rig.command(mavlink.MAV_CMD_NAV_TAKEOFF, as_int=True)
    assert rig.take(1)[0].result == mavlink.MAV_RESULT_UNSUPPORTED
    assert rig.command(mavlink.MAV_CMD_DO_SET_MODE, 1.0, 7.0) == []
    assert rig.take(1)[0].result == mavlink.MAV_RESULT_ACCEPTED
    assert rig.gcs.counters()["rejected"]["unsupported_command"] == 2


def test_command_for_other_system_is_ignored(rig):
    assert rig.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, target_system=7) == []
    assert rig.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, target_component=154) == []
    assert rig.drain() == [] and not rig.gcs.armed
    c = rig.gcs.counters()
    assert c["rejected"]["other_target"] == 1 and c["rejected"]["other_component"] == 1
    assert c["received"]["COMMAND_LONG"] == 2
    # broadcast is for us
    assert rig.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, target_system=0, target_component=0) == \
        [ArmEvent(True)]


# ---------------------------------------------------------------------- parameters


def test_param_list(rig):
    assert rig.exchange(lambda m: m.param_request_list_send(1, 1)) == []
    n = rig.params.count
    msgs = rig.take(n)
    assert rig.drain() == []
    assert all(m.get_type() == "PARAM_VALUE" for m in msgs)
    assert all(m.param_count == n for m in msgs)
    assert sorted(m.param_index for m in msgs) == list(range(n))
    for m in msgs:
        name = rig.params.name_at(m.param_index)
        assert m.param_id == name
        spec = rig.params.spec(name)
        if spec.kind == "int":
            assert m.param_type == mavlink.MAV_PARAM_TYPE_INT32
            assert _bytewise_int(m.param_value) == rig.params.get(name)
        else:
            assert m.param_type == mavlink.MAV_PARAM_TYPE_REAL32
            assert m.param_value == float(np.float32(rig.params.get(name)))


def test_param_read_by_name_and_index(rig):
    rig.exchange(lambda m: m.param_request_read_send(1, 1, b"MI_R", -1))
    (pv,) = rig.take(1)
    assert pv.param_id == "MI_R" and pv.param_index == rig.params.index("MI_R")
    assert pv.param_value == pytest.approx(0.175, rel=1e-7) and pv.param_count == rig.params.count
    i = rig.params.index("COM_RC_LOSS_T")
    rig.exchange(lambda m: m.param_request_read_send(1, 1, b"", i))
    (pv,) = rig.take(1)
    assert pv.param_id == "COM_RC_LOSS_T" and pv.param_index == i and pv.param_value == 0.5
    # index wins over the name when >= 0 (MAVLink rule)
    rig.exchange(lambda m: m.param_request_read_send(1, 1, b"MI_R", 0))
    assert rig.take(1)[0].param_id == rig.params.name_at(0)
    # unknown: no answer (as PX4), counted
    rig.exchange(lambda m: m.param_request_read_send(1, 1, b"NOPE", -1))
    rig.exchange(lambda m: m.param_request_read_send(1, 1, b"", 999))
    assert rig.drain() == []
    assert rig.gcs.counters()["rejected"]["unknown_param"] == 2


def test_param_set_valid(rig):
    ev = rig.exchange(lambda m: m.param_set_send(1, 1, b"MI_R", 0.2, mavlink.MAV_PARAM_TYPE_REAL32))
    assert ev == [ParamChangedEvent("MI_R", 0.2)]
    (pv,) = rig.take(1)
    assert pv.param_id == "MI_R" and pv.param_value == float(np.float32(0.2))
    assert pv.param_index == rig.params.index("MI_R")
    # the float32 on the wire is stored as the decimal that was typed
    assert rig.params.get("MI_R") == 0.2 and rig.params.version == 1
    ev = rig.exchange(lambda m: m.param_set_send(1, 1, b"MI_ZETA", 1e-13, mavlink.MAV_PARAM_TYPE_REAL32))
    assert ev == [] and rig.params.get("MI_ZETA") == 1e-13 and rig.params.version == 1  # unchanged value
    assert rig.take(1)[0].param_id == "MI_ZETA"


@pytest.mark.parametrize("name, wire_value, ptype", [
    ("MI_MU1", 1.5, mavlink.MAV_PARAM_TYPE_REAL32),
    ("MI_R", -1.0, mavlink.MAV_PARAM_TYPE_REAL32),
    ("MI_NB", _bytewise_float(60), mavlink.MAV_PARAM_TYPE_INT32),
])
def test_param_set_out_of_range(rig, name, wire_value, ptype):
    old = rig.params.get(name)
    ev = rig.exchange(lambda m: m.param_set_send(1, 1, name.encode(), wire_value, ptype))
    assert ev == []
    pv, st = rig.take(2)
    assert pv.get_type() == "PARAM_VALUE" and pv.param_id == name
    if ptype == mavlink.MAV_PARAM_TYPE_INT32:
        assert _bytewise_int(pv.param_value) == old
    else:
        assert pv.param_value == float(np.float32(old))
    assert st.get_type() == "STATUSTEXT" and st.severity == mavlink.MAV_SEVERITY_WARNING
    assert name in st.text
    assert rig.params.get(name) == old and rig.params.version == 0
    assert rig.gcs.counters()["rejected"]["param_out_of_range"] == 1


def test_param_set_inconsistent_with_horizon():
    r = Rig(horizon_steps=20)
    try:
        r.exchange(lambda m: m.param_set_send(1, 1, b"MI_NB", _bytewise_float(30), mavlink.MAV_PARAM_TYPE_INT32))
        pv, st = r.take(2)
        assert _bytewise_int(pv.param_value) == 10
        assert st.severity == mavlink.MAV_SEVERITY_WARNING and "MI_NB" in st.text
        assert r.params.get("MI_NB") == 10
    finally:
        r.close()


def test_param_set_unknown(rig):
    assert rig.exchange(lambda m: m.param_set_send(1, 1, b"NOPE", 1.0, mavlink.MAV_PARAM_TYPE_REAL32)) == []
    msgs = rig.drain()
    assert _types(msgs) == ["STATUSTEXT"]
    assert msgs[0].severity == mavlink.MAV_SEVERITY_ERROR and "NOPE" in msgs[0].text


def test_int_param_bytewise_round_trip(rig):
    wire = _bytewise_float(25)
    assert 0.0 < wire < 1e-38  # a subnormal: bytewise, not a C cast
    ev = rig.exchange(lambda m: m.param_set_send(1, 1, b"MI_NB", wire, mavlink.MAV_PARAM_TYPE_INT32))
    assert ev == [ParamChangedEvent("MI_NB", 25)]
    (pv,) = rig.take(1)
    assert pv.param_type == mavlink.MAV_PARAM_TYPE_INT32 and _bytewise_int(pv.param_value) == 25
    assert struct.pack("<f", pv.param_value) == struct.pack("<i", 25)
    assert rig.params.get("MI_NB") == 25
    # a C-cast sender (ArduPilot style) is understood too
    ev = rig.exchange(lambda m: m.param_set_send(1, 1, b"MI_NB", 12.0, mavlink.MAV_PARAM_TYPE_INT32))
    assert ev == [ParamChangedEvent("MI_NB", 12)]
    assert _bytewise_int(rig.take(1)[0].param_value) == 12
    # a flag
    one = _bytewise_float(1)
    ev = rig.exchange(lambda m: m.param_set_send(1, 1, b"MI_NO_BLEND", one, mavlink.MAV_PARAM_TYPE_INT32))
    assert ev == [ParamChangedEvent("MI_NO_BLEND", 1)] and rig.params.no_blend
    rig.take(1)


def test_param_codec_helpers():
    for v in (0, 1, 10, 50, 12345, -7):
        f, t = encode_param_value(v, "int")
        assert t == mavlink.MAV_PARAM_TYPE_INT32
        assert decode_param_value(f, t) == v
    f, t = encode_param_value(0.175, "real")
    assert t == mavlink.MAV_PARAM_TYPE_REAL32 and f == 0.175
    assert decode_param_value(float(np.float32(0.175)), t) == 0.175
    assert decode_param_value(1.0, mavlink.MAV_PARAM_TYPE_REAL64) is None


def test_external_param_change_is_announced(rig):
    rig.gcs.tick()
    rig.drain()
    rig.params.set("MI_THETA2", 40.0)
    rig.gcs.tick()
    msgs = [m for m in rig.drain() if m.get_type() == "PARAM_VALUE"]
    assert [m.param_id for m in msgs] == ["MI_THETA2"] and msgs[0].param_value == 40.0


# ---------------------------------------------------------------------- timesync


def test_timesync(rig):
    rig.clock.t = 123.456789
    rig.exchange(lambda m: m.timesync_send(0, 987654321))
    (ts,) = rig.take(1)
    assert ts.get_type() == "TIMESYNC" and ts.ts1 == 987654321
    assert ts.tc1 == round(123.456789 * 1e9)
    rig.exchange(lambda m: m.timesync_send(5, 6))  # a reply: not answered
    assert rig.drain() == []


# ---------------------------------------------------------------------- pilot input


def test_initial_sticks_are_neutral_hover(rig):
    p = QuadrotorParams()
    s = rig.gcs.sticks()
    assert s.roll == 0.0 and s.pitch == 0.0
    assert s.thrust == pytest.approx(p.mass_kg * p.gravity_mps2 / rig.mapping.thrust_max_n)
    assert rig.gcs.input_age_s() == math.inf and not rig.gcs.input_fresh()


def test_manual_control_mapping(rig):
    ev = rig.exchange(lambda m: m.manual_control_send(1, 500, -1000, 300, 0, 0))
    assert len(ev) == 1 and isinstance(ev[0], ManualInputEvent) and ev[0].source == "manual_control"
    s = ev[0].sticks
    assert (s.pitch, s.roll, s.thrust) == pytest.approx((0.5, -1.0, 0.3))
    assert rig.gcs.sticks() == s and rig.gcs.input_source == "manual_control"
    ev = rig.exchange(lambda m: m.manual_control_send(1, INT16_MAX, 200, INT16_MAX, 0, 0))
    s2 = ev[0].sticks
    assert (s2.pitch, s2.roll, s2.thrust) == pytest.approx((0.5, 0.2, 0.3))


def test_manual_control_rejections(rig, caplog):
    rig.exchange(lambda m: m.manual_control_send(1, 500, 0, 300, 0, 0))
    before = rig.gcs.sticks()
    with caplog.at_level(logging.WARNING, logger="minmpc.service.gcs"):
        assert rig.exchange(lambda m: m.manual_control_send(1, 1500, 0, 300, 0, 0)) == []
        assert rig.exchange(lambda m: m.manual_control_send(1, 0, 0, 1500, 0, 0)) == []  # same reason: no new log
    assert rig.exchange(lambda m: m.manual_control_send(1, INT16_MAX, INT16_MAX, INT16_MAX, 0, 0)) == []
    assert rig.gcs.sticks() == before
    c = rig.gcs.counters()
    assert c["rejected"]["out_of_range"] == 2 and c["rejected"]["no_axes"] == 1 and c["rejected_inputs"] == 3
    warnings = [r.getMessage() for r in caplog.records if "rejected manual_control" in r.getMessage()]
    assert len([w for w in warnings if "outside" in w]) == 1  # rate-limited per reason
    assert "x=1500" in warnings[0] and "no valid" in warnings[1]
    rig.clock.t += 1.5
    rig.exchange(lambda m: m.manual_control_send(1, 1500, 0, 300, 0, 0))
    last = [r.getMessage() for r in caplog.records][-1]
    assert "x=1500" in last and "1 similar suppressed" in last


def test_manual_control_wrong_target(rig):
    assert rig.exchange(lambda m: m.manual_control_send(2, 500, 0, 300, 0, 0)) == []
    assert rig.exchange(lambda m: m.manual_control_send(0, 500, 0, 300, 0, 0)) == []  # input must name us
    assert rig.gcs.counters()["rejected"]["other_target"] == 2
    assert rig.gcs.sticks().pitch == 0.0 and rig.gcs.input_age_s() == math.inf


def test_rc_override(rig):
    def rc(c1, c2, c3, c4=1500, target=1):
        return rig.exchange(lambda m: m.rc_channels_override_send(target, 1, c1, c2, c3, c4, 0, 0, 0, 0))

    ev = rc(1500, 1500, 1000)
    assert ev[0].source == "rc_override"
    s = ev[0].sticks
    assert (s.roll, s.pitch, s.thrust) == (0.0, 0.0, 0.0)
    s = rc(1500, 1000, 1500)[0].sticks
    assert (s.roll, s.pitch, s.thrust) == pytest.approx((0.0, 1.0, 0.5))  # low PWM pitch = forward
    s = rc(2000, 0, 65535)[0].sticks
    assert (s.roll, s.pitch, s.thrust) == pytest.approx((1.0, 1.0, 0.5))  # 0 / UINT16_MAX keep the axis
    assert rc(2500, 1500, 1500) == []
    assert rc(1500, 1500, 1500, target=9) == []
    c = rig.gcs.counters()["rejected"]
    assert c["out_of_range"] == 1 and c["other_target"] == 1
    # MAVProxy's `rc all 0`: the override released -- no pilot input from now on, and not a rejected input
    assert rig.gcs.input_age_s() < math.inf
    before = rig.gcs.counters()["rejected_inputs"]
    assert rc(0, 0, 0, 0) == []
    assert rig.gcs.input_age_s() == math.inf and not rig.gcs.input_fresh()
    c = rig.gcs.counters()
    assert c["rejected"]["input_released"] == 1 and c["rejected_inputs"] == before


def test_input_freshness(rig):
    rig.exchange(lambda m: m.manual_control_send(1, 0, 0, 500, 0, 0))
    assert rig.gcs.input_fresh() and rig.gcs.input_age_s() == 0.0
    rig.clock.t += 0.45
    assert rig.gcs.input_fresh() and rig.gcs.input_age_s() == pytest.approx(0.45)
    rig.clock.t += 0.1
    assert not rig.gcs.input_fresh()
    rig.params.set("COM_RC_LOSS_T", 1.0)  # live
    assert rig.gcs.input_fresh()
    rig.exchange(lambda m: m.manual_control_send(1, 0, 0, 500, 0, 0))
    assert rig.gcs.input_age_s() == 0.0


# ---------------------------------------------------------------------- telemetry


BLEND = {"lambda": 0.75, "d_res_m": 0.05, "d_max_m": 0.05, "d_sat_m": 0.04}
SOLVER = {"prep_ms": 2.0, "feedback_ms": 1.5, "total_ms": 3.5, "qp_status": "ok", "qp_iter": 7,
          "failures": 1, "overruns": 2}


def _state() -> np.ndarray:
    xi = hover_state(QuadrotorParams(), pos_m=np.array([1.0, 2.0, 3.0]), yaw_rad=0.3)
    xi[StateIndex.EULER] = (0.1, -0.2, 0.3)
    xi[StateIndex.VEL_BODY] = (0.5, -0.4, 0.3)
    xi[StateIndex.RATE_BODY] = (0.05, 0.06, -0.07)
    return xi


def test_publish_attitude_and_position(rig):
    xi = _state()
    sent = rig.gcs.publish(1.234, xi, BLEND, SOLVER, armed=True, step=82, tau_nm=[0.01, 0.02, 0.03, 0.04])
    assert sent == ["ATTITUDE", "LOCAL_POSITION_NED", "MINMPC_ROTOR_SPEED", "MINMPC_BLEND", "MINMPC_SOLVER",
                    "SYS_STATUS"]
    got = {m.get_type(): m for m in rig.take(len(sent))}
    ned = state_to_ned(xi)
    att = got["ATTITUDE"]
    assert att.time_boot_ms == 1234
    f32 = lambda v: float(np.float32(v))  # noqa: E731
    assert (att.roll, att.pitch, att.yaw) == tuple(f32(v) for v in ned.euler_ned_rad)
    assert (att.rollspeed, att.pitchspeed, att.yawspeed) == tuple(f32(v) for v in ned.rate_frd_radps)
    lp = got["LOCAL_POSITION_NED"]
    assert lp.time_boot_ms == 1234
    assert (lp.x, lp.y, lp.z) == tuple(f32(v) for v in ned.pos_ned_m)
    assert (lp.x, lp.y, lp.z) == pytest.approx((2.0, 1.0, -3.0), abs=1e-6)  # ENU -> NED
    assert (lp.vx, lp.vy, lp.vz) == tuple(f32(v) for v in ned.vel_ned_mps)
    rs = got["MINMPC_ROTOR_SPEED"]
    assert rs.time_usec == 1234000 and rs.omega_khz == pytest.approx(list(ned.omega_khz), rel=1e-6)
    assert rs.tau_nm == pytest.approx([0.01, 0.02, 0.03, 0.04], rel=1e-6)
    bl = got["MINMPC_BLEND"]
    assert bl.step == 82 and bl.ph_lambda == 0.75 and bl.d_sat == pytest.approx(0.04)
    sv = got["MINMPC_SOLVER"]
    assert (sv.prep_us, sv.feedback_us, sv.qp_status, sv.qp_iter, sv.failures, sv.overruns) == \
        (2000, 1500, mavlink.MINMPC_QP_STATUS_OK, 7, 1, 2)
    ss = got["SYS_STATUS"]
    assert ss.load == round(3.5 / 15.0 * 1000)
    assert ss.onboard_control_sensors_present & mavlink.MAV_SYS_STATUS_SENSOR_RC_RECEIVER
    assert not ss.onboard_control_sensors_health & mavlink.MAV_SYS_STATUS_SENSOR_RC_RECEIVER  # no input yet
    assert ss.onboard_control_sensors_health & mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    assert ss.errors_count2 == 1 and ss.errors_count3 == 2 and ss.voltage_battery == 65535
    assert rig.gcs.armed  # publish carries the loop's arming state into HEARTBEAT
    # the latest streamed message can be requested once published
    rig.command(mavlink.MAV_CMD_REQUEST_MESSAGE, float(mavlink.MAVLINK_MSG_ID_ATTITUDE))
    ack, att2 = rig.take(2)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED and att2.get_type() == "ATTITUDE" and att2.roll == att.roll


def _run(rig, steps: int, dt: float = 0.015, **kw) -> dict[str, int]:
    counts: dict[str, int] = {}
    xi = _state()
    for k in range(steps):
        rig.gcs.publish(k * dt, xi, BLEND, SOLVER, armed=False, step=k, **kw)
        while (m := rig.peer.recv(0.0)) is not None:  # keep the socket buffer from overflowing
            counts[m.get_type()] = counts.get(m.get_type(), 0) + 1
    for m in rig.drain():
        counts[m.get_type()] = counts.get(m.get_type(), 0) + 1
    return counts


def test_stream_rates_sys_status_1hz(rig):
    counts = _run(rig, 200)  # 3 s of 15 ms steps
    assert counts["ATTITUDE"] == counts["LOCAL_POSITION_NED"] == counts["MINMPC_BLEND"] == 200
    assert counts["MINMPC_SOLVER"] == counts["MINMPC_ROTOR_SPEED"] == 200
    assert counts["SYS_STATUS"] == 3  # t = 0, ~1, ~2 s


def test_force_all(rig):
    counts = _run(rig, 20, force_all=True)
    assert counts["SYS_STATUS"] == 20 and counts["ATTITUDE"] == 20


def test_set_message_interval(rig):
    sol = float(mavlink.MAVLINK_MSG_ID_MINMPC_SOLVER)
    rig.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, sol, 150000.0)
    assert rig.take(1)[0].result == mavlink.MAV_RESULT_ACCEPTED
    rig.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, float(mavlink.MAVLINK_MSG_ID_MINMPC_BLEND), -1.0)
    assert rig.take(1)[0].result == mavlink.MAV_RESULT_ACCEPTED
    rig.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 24.0, 100000.0)  # GPS_RAW_INT: not streamed
    assert rig.take(1)[0].result == mavlink.MAV_RESULT_DENIED
    rig.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0.0, 100000.0)  # HEARTBEAT stays 1 Hz
    assert rig.take(1)[0].result == mavlink.MAV_RESULT_DENIED
    rig.command(mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, sol)
    ack, mi = rig.take(2)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED and mi.get_type() == "MESSAGE_INTERVAL"
    assert mi.message_id == mavlink.MAVLINK_MSG_ID_MINMPC_SOLVER and mi.interval_us == 150000
    counts = _run(rig, 100)  # 1.5 s
    assert counts["MINMPC_SOLVER"] == 10 and counts["ATTITUDE"] == 100 and counts["LOCAL_POSITION_NED"] == 100
    assert "MINMPC_BLEND" not in counts
    # 0 restores the default (every step)
    rig.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, sol, 0.0, as_int=True)
    assert rig.take(1)[0].result == mavlink.MAV_RESULT_ACCEPTED
    assert rig.gcs.message_interval_us(mavlink.MAVLINK_MSG_ID_MINMPC_SOLVER) == 15000
    assert rig.gcs.message_interval_us(mavlink.MAVLINK_MSG_ID_MINMPC_BLEND) == -1


@pytest.mark.parametrize("mid", sorted(PILOT_STATE_STREAMS))
@pytest.mark.parametrize("interval_us", [150000.0, -1.0, 2e9])
def test_the_pilot_bridge_state_streams_cannot_be_slowed_or_disabled(rig, mid, interval_us):
    """Streams are shared by every ground station: one unsigned SET_MESSAGE_INTERVAL(ATTITUDE, huge) had
    starved the pilot's state for all of them.  Those streams can be restored (0) but not slowed."""
    rig.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, float(mid), interval_us)
    assert rig.take(1)[0].result == mavlink.MAV_RESULT_DENIED
    assert rig.gcs.message_interval_us(mid) == 15000
    rig.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, float(mid), 0.0)
    assert rig.take(1)[0].result == mavlink.MAV_RESULT_ACCEPTED


def test_safety_parameters_are_locked_in_flight_on_an_unsigned_link(rig):
    """Armed, no signing: MI_R, MI_NO_BLEND and MI_MAX_TILT (the tube, the assistance's switch, what a full
    stick means) are answered with the old value and a STATUSTEXT; a non-safety parameter (MI_LAMBDA0)
    still changes; disarmed, anyone may set them.
    (Armed over a signed link they change: tests/test_signing.py::test_signed_peer_arms_sets_a_parameter_and_flies.)"""
    rig.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
    rig.drain()
    one = _bytewise_float(1)
    for name, value, ptype in ((b"MI_R", 0.3, mavlink.MAV_PARAM_TYPE_REAL32),
                               (b"MI_NO_BLEND", one, mavlink.MAV_PARAM_TYPE_INT32)):
        assert rig.exchange(lambda m: m.param_set_send(1, 1, name, value, ptype)) == []
        pv, *st = rig.drain()  # the old value, then the reason in STATUSTEXT chunks of 50 characters
        assert pv.get_type() == "PARAM_VALUE" and pv.param_id == name.decode()
        assert {m.get_type() for m in st} == {"STATUSTEXT"} and "safety parameter" in "".join(m.text for m in st)
    assert rig.params.get("MI_R") == 0.175 and rig.params.get("MI_NO_BLEND") == 0 and rig.params.version == 0
    assert rig.gcs.counters()["rejected"]["param_locked"] == 2
    rig.drain()
    assert rig.exchange(lambda m: m.param_set_send(1, 1, b"MI_MAX_TILT", 20.0, mavlink.MAV_PARAM_TYPE_REAL32)) == []
    assert rig.params.get("MI_MAX_TILT") == 25.0  # what a full stick means: locked too
    assert rig.exchange(lambda m: m.param_set_send(1, 1, b"MI_LAMBDA0", 0.4, mavlink.MAV_PARAM_TYPE_REAL32)) \
        == [ParamChangedEvent("MI_LAMBDA0", pytest.approx(0.4))]
    rig.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0.0)
    rig.drain()
    assert rig.exchange(lambda m: m.param_set_send(1, 1, b"MI_R", 0.3, mavlink.MAV_PARAM_TYPE_REAL32)) \
        == [ParamChangedEvent("MI_R", pytest.approx(0.3))]


def test_param_set_answers_in_the_type_it_was_asked_in(rig):
    """REAL32 for an INT32 parameter (MAVProxy's `param set MI_NB 12`, MAVSDK's set_param_float): an integer
    value is applied and echoed as REAL32, the setter's type, so MAVSDK's answer matches what happened (it
    reported WRONG_TYPE for a value the service had applied); a fraction is out of range; an integer type
    for a REAL32 parameter has no reading and is refused with the parameter's own type."""
    assert rig.exchange(lambda m: m.param_set_send(1, 1, b"MI_NB", 3.0, mavlink.MAV_PARAM_TYPE_REAL32)) \
        == [ParamChangedEvent("MI_NB", 3)]
    (pv,) = rig.drain()
    assert pv.param_type == mavlink.MAV_PARAM_TYPE_REAL32 and pv.param_value == 3.0 and rig.params.get("MI_NB") == 3
    assert rig.exchange(lambda m: m.param_set_send(1, 1, b"MI_NB", 3.5, mavlink.MAV_PARAM_TYPE_REAL32)) == []
    pv, *st = rig.drain()
    assert pv.param_type == mavlink.MAV_PARAM_TYPE_REAL32 and pv.param_value == 3.0  # unchanged
    assert "integer" in "".join(m.text for m in st)
    rig.exchange(lambda m: m.param_request_read_send(1, 1, b"MI_NB", -1))
    (pv,) = rig.drain()
    assert pv.param_type == mavlink.MAV_PARAM_TYPE_INT32 and _bytewise_int(pv.param_value) == 3  # its own type
    assert rig.exchange(lambda m: m.param_set_send(1, 1, b"MI_R", _bytewise_float(1),
                                                   mavlink.MAV_PARAM_TYPE_INT32)) == []
    pv, *st = rig.drain()
    assert pv.param_type == mavlink.MAV_PARAM_TYPE_REAL32 and pv.param_value == pytest.approx(0.175)
    assert "MI_R is REAL32" in "".join(m.text for m in st)
    assert rig.params.get("MI_R") == 0.175 and rig.gcs.counters()["rejected"]["param_wrong_type"] == 1


def test_param_request_list_flood_costs_one_list_per_interval(rig):
    """20 PARAM_REQUEST_LISTs in one burst: one list now, the rest coalesced into one list sent by tick()
    once PARAM_LIST_INTERVAL_S has passed on the link's clock; never a list per request."""
    from minmpc.service.gcs import PARAM_LIST_INTERVAL_S

    for _ in range(20):
        rig.peer.mav.param_request_list_send(1, 1)
    time.sleep(0.05)
    while rig.gcs.poll(0.2):
        pass
    first = [m for m in rig.drain() if m.get_type() == "PARAM_VALUE"]
    assert len(first) == rig.params.count == 13
    assert rig.gcs.counters()["rejected"]["param_list_coalesced"] == 18  # the 2nd is owed, 3rd-20th add nothing
    rig.gcs.tick()
    assert [m for m in rig.drain() if m.get_type() == "PARAM_VALUE"] == []  # not yet
    rig.clock.t += PARAM_LIST_INTERVAL_S
    rig.gcs.tick()
    assert len([m for m in rig.drain() if m.get_type() == "PARAM_VALUE"]) == 13
    rig.clock.t += PARAM_LIST_INTERVAL_S
    rig.gcs.tick()
    assert [m for m in rig.drain() if m.get_type() == "PARAM_VALUE"] == []  # owed once, sent once


def test_oversize_datagrams_of_valid_requests_are_dropped_unparsed(rig):
    """The issue's trigger: 64 kB datagrams packed with valid PARAM_REQUEST_LIST frames (3000 each).
    Each is read, counted oversize and never parsed: no PARAM_VALUE, no handler work."""
    frame = rig.peer.mav.param_request_list_encode(1, 1).pack(rig.peer.mav)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for _ in range(8):
            sock.sendto(frame * (65000 // len(frame)), ("127.0.0.1", rig.gcs.port))
        time.sleep(0.05)
        for _ in range(3):
            rig.gcs.poll(0.05)
    finally:
        sock.close()
    c = rig.gcs.counters()
    # the kernel's buffer holds only a few 64 kB datagrams (it drops the rest); each one read was refused
    n = c["link"]["rejected"]["oversize"]
    assert n >= 1 and n == c["link"]["datagrams"] - 1  # all but the rig's opening HEARTBEAT
    assert c["received"].get("PARAM_REQUEST_LIST", 0) == 0
    assert [m for m in rig.drain() if m.get_type() == "PARAM_VALUE"] == []


@pytest.mark.parametrize("param1", [65536.0, 1e6, 16777215.0])
def test_get_message_interval_for_an_id_message_interval_cannot_carry_is_denied(rig, param1):
    """MESSAGE_INTERVAL.message_id is uint16: a 24-bit id (valid for REQUEST_MESSAGE) has no answer.
    Until the wire check it was ACCEPTED, then packing the reply raised struct.error and ended the service."""
    rig.command(mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, param1)
    (ack,) = rig.drain()
    assert ack.get_type() == "COMMAND_ACK" and ack.result == mavlink.MAV_RESULT_DENIED
    assert rig.gcs.counters()["rejected"].get("handler_error", 0) == 0  # refused by the check, not the barrier
    rig.command(mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, float(mavlink.MAVLINK_MSG_ID_ATTITUDE))
    assert _types(rig.take(2)) == ["COMMAND_ACK", "MESSAGE_INTERVAL"]  # the link still answers


@pytest.mark.parametrize("interval_us", [2.2e9, 1e38, math.inf, -2.0])
def test_set_message_interval_that_get_could_not_report_is_denied(rig, interval_us):
    """MESSAGE_INTERVAL.interval_us is int32: SET(30, >= 2^31 µs) was accepted and a later GET overflowed."""
    mid = float(mavlink.MAVLINK_MSG_ID_ATTITUDE)
    rig.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mid, interval_us)
    assert rig.take(1)[0].result == mavlink.MAV_RESULT_DENIED
    rig.command(mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, mid)
    ack, mi = rig.take(2)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED and mi.interval_us == 15000  # unchanged: the default


def test_a_handler_that_raises_is_counted_nacked_and_the_link_flies_on(rig, monkeypatch, caplog):
    """The barrier behind the range checks: whatever a handler raises, poll() returns, the command is
    NACKed (FAILED), the error is counted and its traceback logged once per message type."""
    def broken(self, mid, p2):
        raise struct.error("'H' format requires 0 <= number <= 65535")

    monkeypatch.setattr(GroundStationLink, "_request_message", broken)
    with caplog.at_level(logging.WARNING, logger="minmpc.service.gcs"):
        for _ in range(3):
            assert rig.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 0.0) == []
            (ack,) = rig.take(1)
            assert ack.get_type() == "COMMAND_ACK" and ack.result == mavlink.MAV_RESULT_FAILED
    assert rig.gcs.counters()["rejected"]["handler_error"] == 3
    tracebacks = [r for r in caplog.records if r.exc_info is not None]
    assert len(tracebacks) == 1 and "COMMAND_LONG handler raised" in tracebacks[0].getMessage()
    rig.command(mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, float(mavlink.MAVLINK_MSG_ID_ATTITUDE))
    assert _types(rig.take(2)) == ["COMMAND_ACK", "MESSAGE_INTERVAL"]


def test_statustext_chunks(rig):
    rig.gcs.statustext(mavlink.MAV_SEVERITY_INFO, "short")
    (m,) = rig.take(1)
    assert m.text == "short" and m.id == 0
    text = "x" * 60 + "y" * 40
    rig.gcs.statustext(mavlink.MAV_SEVERITY_NOTICE, text)
    a, b = rig.take(2)
    assert a.id == b.id != 0 and (a.chunk_seq, b.chunk_seq) == (0, 1)
    assert a.text + b.text == text and a.severity == mavlink.MAV_SEVERITY_NOTICE


def test_counters_include_link_bad_frames(rig):
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        frame = rig.peer.mav.heartbeat_encode(6, 8, 0, 0, 0).pack(rig.peer.mav)
        bad = bytearray(frame)
        bad[-1] ^= 0xFF  # CRC error
        s.sendto(bytes(bad), ("127.0.0.1", rig.gcs.port))
        rig.gcs.poll(0.3)
    finally:
        s.close()
    c = rig.gcs.counters()
    assert c["link"]["bad_frames"] >= 1
    assert c["received"]["HEARTBEAT"] == 1  # the rig's own announcement


def test_publish_before_any_ground_station():
    params = ParamTable()
    with GroundStationLink("udpin:127.0.0.1:0", params, StickMapping(QuadrotorParams())) as gcs:
        assert not gcs.connected
        assert gcs.publish(0.0, _state(), BLEND, SOLVER, armed=True, step=0) == []
        assert gcs.tick() is True  # heartbeat schedule runs; the link drops the frame (no peer)
        assert gcs.armed


def test_solver_payload_in_microseconds(rig):
    solver = {"prep_us": 4000, "feedback_us": 2000, "total_us": 7500, "qp_status": "qp_failed", "qp_iter": 300,
              "failures": 3, "overruns": 0}
    rig.gcs.publish(0.0, _state(), BLEND, solver, armed=False, step=0)
    got = {m.get_type(): m for m in rig.take(6)}
    sv = got["MINMPC_SOLVER"]
    assert (sv.prep_us, sv.feedback_us, sv.qp_status, sv.qp_iter) == \
        (4000, 2000, mavlink.MINMPC_QP_STATUS_QP_FAILED, 255)  # qp_iter saturates at uint8
    ss = got["SYS_STATUS"]
    assert ss.load == 500
    assert not ss.onboard_control_sensors_health & mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    assert not ss.onboard_control_sensors_enabled & mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
