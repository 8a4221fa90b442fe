"""Tests of minmpc.proto.manual: pilot input on the wire -> normalized sticks, and the signs end to end.

MANUAL_CONTROL: x pitch (+ forward), y roll (+ right), z thrust 0..1000, each
÷1000; INT16_MAX = axis invalid, keeps its previous value.  RC_CHANNELS_OVERRIDE:
PWM 1000..2000, ch1 roll (2000 = right), ch2 pitch (1000 = forward), ch3
throttle; 0 / UINT16_MAX = not overridden.

The last part checks the documented promise "stick forward makes the vehicle
accelerate forward, stick right makes it accelerate right" through the whole
chain: MAVLink bytes -> decode -> StickMapping -> attitude -> the model's
right-hand side (eq 9) -> inertial acceleration, looked at in the vehicle's
heading frame and in NED.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from minmpc.model import QuadrotorModel, QuadrotorParams, StateIndex, hover_state
from minmpc.pilot import StickInput, StickMapping
from minmpc.proto import mavlink_minmpc as mavlink
from minmpc.proto.frames import T_NED_ENU, rotation_from_quat, rotation_zyx, state_to_ned, vec_flu_to_frd
from minmpc.proto.manual import (
    INT16_MAX,
    UINT16_MAX,
    InputStatus,
    ManualDecode,
    decode_manual_control,
    decode_rc_override,
    encode_manual_control,
    neutral_sticks,
)

PREV = StickInput(roll=0.25, pitch=-0.125, thrust=0.5)
INV = INT16_MAX
# x/1000 and (ch − 1500)/500 are exact or one rounding away in binary64
EXACT = 1e-15


def _sticks(d: ManualDecode) -> tuple[float, float, float]:
    return d.sticks.roll, d.sticks.pitch, d.sticks.thrust


# ---------------------------------------------------------------------------
# MANUAL_CONTROL
# ---------------------------------------------------------------------------


def test_manual_control_axes():
    d = decode_manual_control(500, -1000, 300, 0, PREV)
    assert d.status is InputStatus.ACCEPTED and d.reason == ""
    assert _sticks(d) == pytest.approx((-1.0, 0.5, 0.3), abs=EXACT)
    assert _sticks(decode_manual_control(500, INV, INV, INV, PREV)) == pytest.approx((0.25, 0.5, 0.5))
    assert _sticks(decode_manual_control(INV, -1000, INV, INV, PREV)) == pytest.approx((-1.0, -0.125, 0.5))
    assert _sticks(decode_manual_control(INV, INV, 300, INV, PREV)) == pytest.approx((0.25, -0.125, 0.3))


@pytest.mark.parametrize("x,y,z,expected", [
    (1000, 1000, 1000, (1.0, 1.0, 1.0)),
    (-1000, -1000, 0, (-1.0, -1.0, 0.0)),
    (0, 0, 0, (0.0, 0.0, 0.0)),
    (1, -1, 1, (-0.001, 0.001, 0.001)),
])
def test_manual_control_limits(x, y, z, expected):
    d = decode_manual_control(x, y, z, 0, PREV)
    assert d.status is InputStatus.ACCEPTED
    assert _sticks(d) == pytest.approx(expected, abs=EXACT)


@pytest.mark.parametrize("axis", ["x", "y", "z"])
def test_manual_control_invalid_axis_keeps_previous(axis):
    vals = {"x": 800, "y": -600, "z": 900, axis: INV}
    d = decode_manual_control(vals["x"], vals["y"], vals["z"], 0, PREV)
    assert d.status is InputStatus.ACCEPTED
    fresh = {"roll": -0.6, "pitch": 0.8, "thrust": 0.9}
    kept = {"x": "pitch", "y": "roll", "z": "thrust"}[axis]
    for stick, v in fresh.items():
        assert getattr(d.sticks, stick) == pytest.approx(getattr(PREV, stick) if stick == kept else v, abs=EXACT)


@pytest.mark.parametrize("r", [0, INV, 1000, -1000])
def test_manual_control_all_invalid_is_no_axes(r):
    d = decode_manual_control(INV, INV, INV, r, PREV)
    assert d.status is InputStatus.NO_AXES
    assert d.sticks == PREV
    assert "no valid" in d.reason


def test_yaw_axis_is_read_but_unused():
    a = decode_manual_control(100, 200, 300, 0, PREV)
    b = decode_manual_control(100, 200, 300, -1000, PREV)
    c = decode_manual_control(100, 200, 300, INV, PREV)
    assert a == b == c


@pytest.mark.parametrize("x,y,z,r,field", [
    (1001, 0, 0, 0, "MANUAL_CONTROL.x=1001"),
    (-1001, 0, 0, 0, "MANUAL_CONTROL.x=-1001"),
    (0, -32768, 0, 0, "MANUAL_CONTROL.y=-32768"),
    (0, 1001, 0, 0, "MANUAL_CONTROL.y=1001"),
    (0, 0, -1, 0, "MANUAL_CONTROL.z=-1"),
    (0, 0, 1001, 0, "MANUAL_CONTROL.z=1001"),
    (0, 0, -32768, 0, "MANUAL_CONTROL.z=-32768"),
    (0, 0, 0, 1001, "MANUAL_CONTROL.r=1001"),
    (INV - 1, 0, 0, 0, "MANUAL_CONTROL.x=32766"),
])
def test_manual_control_out_of_range_rejects_the_whole_message(x, y, z, r, field):
    d = decode_manual_control(x, y, z, r, PREV)
    assert d.status is InputStatus.OUT_OF_RANGE
    assert field in d.reason
    assert d.sticks == PREV  # used as a whole or not at all


@pytest.mark.parametrize("bad", [0.5, 500.0, True, False, "300", None, math.nan])
@pytest.mark.parametrize("axis", ["x", "y", "z", "r"])
def test_manual_control_non_integer_is_out_of_range(axis, bad):
    vals = {"x": 0, "y": 0, "z": 0, "r": 0, axis: bad}
    d = decode_manual_control(vals["x"], vals["y"], vals["z"], vals["r"], PREV)
    assert d.status is InputStatus.OUT_OF_RANGE
    assert f"MANUAL_CONTROL.{axis} is not an integer" in d.reason
    assert d.sticks == PREV


def test_encode_decode_round_trip_at_wire_resolution():
    rng = np.random.default_rng(13)
    for _ in range(500):
        s = StickInput(float(rng.uniform(-1, 1)), float(rng.uniform(-1, 1)), float(rng.uniform(0, 1)))
        x, y, z, r = encode_manual_control(s)
        assert all(type(v) is int for v in (x, y, z, r)) and r == 0
        d = decode_manual_control(x, y, z, r, PREV)
        assert d.status is InputStatus.ACCEPTED
        # rounding to the nearest 1/1000: at most half a step (plus binary64 round-off)
        assert abs(d.sticks.roll - s.roll) <= 0.5e-3 + 1e-12
        assert abs(d.sticks.pitch - s.pitch) <= 0.5e-3 + 1e-12
        assert abs(d.sticks.thrust - s.thrust) <= 0.5e-3 + 1e-12


def test_encode_is_exact_on_the_grid_and_clips():
    for k in range(-1000, 1001, 37):
        s = StickInput(k / 1000, -k / 1000, abs(k) / 1000)
        assert encode_manual_control(s) == (-k, k, abs(k), 0)
    assert encode_manual_control(StickInput(2.0, -3.0, 1.5)) == (-1000, 1000, 1000, 0)
    assert encode_manual_control(StickInput(-2.0, 3.0, -0.5)) == (1000, -1000, 0, 0)


def test_manual_control_through_the_wire():
    tx = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    rx = mavlink.MAVLink(None)
    sticks = StickInput(roll=-0.4, pitch=0.75, thrust=0.529)
    x, y, z, r = encode_manual_control(sticks)
    m = rx.parse_buffer(tx.manual_control_encode(1, x, y, z, r, 0).pack(tx))[0]
    d = decode_manual_control(m.x, m.y, m.z, m.r, PREV)
    assert d.status is InputStatus.ACCEPTED
    assert _sticks(d) == pytest.approx((-0.4, 0.75, 0.529), abs=EXACT)
    m = rx.parse_buffer(tx.manual_control_encode(1, INV, INV, INV, INV, 0).pack(tx))[0]
    assert decode_manual_control(m.x, m.y, m.z, m.r, PREV).status is InputStatus.NO_AXES


def test_neutral_sticks():
    assert neutral_sticks(0.53) == StickInput(0.0, 0.0, 0.53)


# ---------------------------------------------------------------------------
# RC_CHANNELS_OVERRIDE
# ---------------------------------------------------------------------------


def test_rc_override_center_and_idle():
    d = decode_rc_override(1500, 1500, 1000, 1500, PREV)
    assert d.status is InputStatus.ACCEPTED and d.reason == ""
    assert _sticks(d) == (0.0, 0.0, 0.0)


@pytest.mark.parametrize("ch1,ch2,ch3,expected", [
    (2000, 1500, 1000, (1.0, 0.0, 0.0)),   # ch1 high = full right
    (1000, 1500, 1000, (-1.0, 0.0, 0.0)),  # ch1 low = full left
    (1500, 1000, 1000, (0.0, 1.0, 0.0)),   # ch2 LOW = full forward (ArduPilot's reversed pitch)
    (1500, 2000, 1000, (0.0, -1.0, 0.0)),  # ch2 high = full back
    (1500, 1500, 2000, (0.0, 0.0, 1.0)),   # ch3 high = full throttle
    (1500, 1500, 1500, (0.0, 0.0, 0.5)),
    (1750, 1250, 1250, (0.5, 0.5, 0.25)),
])
def test_rc_override_channels(ch1, ch2, ch3, expected):
    d = decode_rc_override(ch1, ch2, ch3, 1500, PREV)
    assert d.status is InputStatus.ACCEPTED
    assert _sticks(d) == pytest.approx(expected, abs=EXACT)


@pytest.mark.parametrize("keep", [0, UINT16_MAX])
@pytest.mark.parametrize("channel", [1, 2, 3])
def test_rc_override_released_channel_keeps_previous(channel, keep):
    ch = [2000, 1000, 2000]
    ch[channel - 1] = keep
    d = decode_rc_override(ch[0], ch[1], ch[2], keep, PREV)
    assert d.status is InputStatus.ACCEPTED
    fresh = (1.0, 1.0, 1.0)
    prev = (PREV.roll, PREV.pitch, PREV.thrust)
    expected = tuple(prev[i] if i == channel - 1 else fresh[i] for i in range(3))
    assert _sticks(d) == pytest.approx(expected, abs=EXACT)


@pytest.mark.parametrize("chans", [(0, 0, 0, 0), (0, UINT16_MAX, 0, 1500), (UINT16_MAX, UINT16_MAX, 0, 0)])
def test_rc_override_with_channels_released_is_a_release(chans):
    """MAVLink: 0 releases a channel back to the RC radio (MAVProxy's `rc all 0`): a release, not bad input."""
    d = decode_rc_override(*chans, PREV)
    assert d.status is InputStatus.RELEASED and d.sticks == PREV


def test_rc_override_ignoring_every_axis_is_no_axes():
    d = decode_rc_override(UINT16_MAX, UINT16_MAX, UINT16_MAX, UINT16_MAX, PREV)
    assert d.status is InputStatus.NO_AXES and d.sticks == PREV


@pytest.mark.parametrize("bad", [999, 2001, 1, 65534, -1])
@pytest.mark.parametrize("channel", [1, 2, 3, 4])
def test_rc_override_out_of_range_rejected(channel, bad):
    ch = [1500, 1500, 1200, 1500]
    ch[channel - 1] = bad
    d = decode_rc_override(*ch, PREV)
    assert d.status is InputStatus.OUT_OF_RANGE
    assert f"RC_CHANNELS_OVERRIDE.chan{channel}_raw={bad}" in d.reason
    assert d.sticks == PREV


@pytest.mark.parametrize("bad", [1500.0, True, "1500", None])
def test_rc_override_non_integer_rejected(bad):
    d = decode_rc_override(1500, bad, 1500, 1500, PREV)
    assert d.status is InputStatus.OUT_OF_RANGE
    assert "chan2_raw is not an integer" in d.reason


def test_rc_override_through_the_wire():
    tx = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    rx = mavlink.MAVLink(None)
    msg = tx.rc_channels_override_encode(1, 1, 1750, 1000, 1600, UINT16_MAX, 0, 0, 0, 0)
    m = rx.parse_buffer(msg.pack(tx))[0]
    d = decode_rc_override(m.chan1_raw, m.chan2_raw, m.chan3_raw, m.chan4_raw, PREV)
    assert d.status is InputStatus.ACCEPTED
    assert _sticks(d) == pytest.approx((0.5, 1.0, 0.6), abs=EXACT)


# ---------------------------------------------------------------------------
# Signs through the model
# ---------------------------------------------------------------------------

PARAMS = QuadrotorParams()
MAPPING = StickMapping(PARAMS)
G = PARAMS.gravity_mps2
HOVER_Z = int(round(1000 * PARAMS.mass_kg * G / MAPPING.thrust_max_n))  # thrust stick at hover


@pytest.fixture(scope="module")
def rhs():
    return QuadrotorModel(PARAMS).rhs()


def _accel(rhs, sticks: StickInput, yaw_enu: float):
    """Attitude the sticks command, held at hover thrust / cos(tilt), v_b = 0, ω = 0.

    Returns (state, p̈ in ENU, v̇_b in FLU).  p = R v_b, so p̈ = R v̇_b + Ṙ v_b = R v̇_b at v_b = 0.
    """
    cmd = MAPPING.to_command(sticks)
    xi = hover_state(PARAMS, yaw_rad=yaw_enu)
    xi[StateIndex.ROLL] = cmd.roll_rad
    xi[StateIndex.PITCH] = cmd.pitch_rad
    cos_tilt = math.cos(cmd.roll_rad) * math.cos(cmd.pitch_rad)  # body z · inertial z
    xi[StateIndex.OMEGA] = PARAMS.omega_hover_khz / math.sqrt(cos_tilt)  # thrust m g / cos(tilt)
    tau = np.full(4, PARAMS.tau_hover_nm)
    xi_dot = np.asarray(rhs(xi, tau)).ravel()
    vdot_b = xi_dot[StateIndex.VEL_BODY]
    R = rotation_zyx(*xi[StateIndex.EULER])
    return xi, R @ vdot_b, vdot_b


def _heading_axes(R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit horizontal forward (+x_body projected) and right (−y_body, FLU, projected) axes."""
    fwd = np.array([R[0, 0], R[1, 0], 0.0])
    right = -np.array([R[0, 1], R[1, 1], 0.0])
    return fwd / np.linalg.norm(fwd), right / np.linalg.norm(right)


def _from_manual(x: int, y: int) -> StickInput:
    """MANUAL_CONTROL bytes -> decoded sticks (through a real pack / parse)."""
    tx = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    m = mavlink.MAVLink(None).parse_buffer(tx.manual_control_encode(1, x, y, HOVER_Z, 0, 0).pack(tx))[0]
    d = decode_manual_control(m.x, m.y, m.z, m.r, neutral_sticks(HOVER_Z / 1000))
    assert d.status is InputStatus.ACCEPTED
    return d.sticks


def _from_rc(ch1: int, ch2: int) -> StickInput:
    tx = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    msg = tx.rc_channels_override_encode(1, 1, ch1, ch2, 1000 + HOVER_Z, 1500, 0, 0, 0, 0)
    m = mavlink.MAVLink(None).parse_buffer(msg.pack(tx))[0]
    d = decode_rc_override(m.chan1_raw, m.chan2_raw, m.chan3_raw, m.chan4_raw, neutral_sticks(HOVER_Z / 1000))
    assert d.status is InputStatus.ACCEPTED
    return d.sticks


# (stick source, expected sign of the forward and of the rightward acceleration)
CASES = {
    "forward": ((1000, 0), (1500, 1000), (+1, 0)),
    "back": ((-1000, 0), (1500, 2000), (-1, 0)),
    "right": ((0, 1000), (2000, 1500), (0, +1)),
    "left": ((0, -1000), (1000, 1500), (0, -1)),
    "forward-right": ((700, 700), (1850, 1150), (+1, +1)),
    "back-left": ((-300, -900), (1050, 1650), (-1, -1)),
}


def _check_heading_frame(rhs, sticks: StickInput, yaw: float, signs: tuple[int, int]) -> None:
    xi, a_enu, _ = _accel(rhs, sticks, yaw)
    R = rotation_zyx(*xi[StateIndex.EULER])
    fwd, right = _heading_axes(R)
    a_fwd, a_right = float(a_enu @ fwd), float(a_enu @ right)
    # thrust compensates gravity exactly (m g / cos tilt): no vertical acceleration, to round-off
    assert abs(a_enu[2]) < 1e-9
    for a, sgn, name in ((a_fwd, signs[0], "forward"), (a_right, signs[1], "right")):
        if sgn == 0:
            assert abs(a) < 1e-9, f"{name} acceleration {a} should vanish"
        else:
            # well away from zero: at least 10 % of g tan(tilt) of a 30 % stick
            assert sgn * a > 0.1 * G * math.tan(0.3 * MAPPING.max_tilt_rad), f"{name} acceleration {a}"


@pytest.mark.parametrize("yaw", [0.0, 0.7, -2.5, math.pi / 2, math.pi])
@pytest.mark.parametrize("case", list(CASES))
def test_manual_control_sticks_accelerate_the_promised_way(rhs, case, yaw):
    (x, y), _, signs = CASES[case]
    _check_heading_frame(rhs, _from_manual(x, y), yaw, signs)


@pytest.mark.parametrize("yaw", [0.0, 0.7, -2.5, math.pi / 2, math.pi])
@pytest.mark.parametrize("case", list(CASES))
def test_rc_override_sticks_accelerate_the_promised_way(rhs, case, yaw):
    _, (ch1, ch2), signs = CASES[case]
    _check_heading_frame(rhs, _from_rc(ch1, ch2), yaw, signs)


def test_full_stick_magnitude_is_g_tan_max_tilt(rhs):
    tilt = MAPPING.max_tilt_rad
    for sticks, axis in ((_from_manual(1000, 0), 0), (_from_manual(0, 1000), 1)):
        xi, a_enu, _ = _accel(rhs, sticks, 0.3)
        fwd, right = _heading_axes(rotation_zyx(*xi[StateIndex.EULER]))
        a = float(a_enu @ (fwd, right)[axis])
        assert a == pytest.approx(G * math.tan(tilt), rel=1e-12)


def test_stick_signs_in_the_body_frame(rhs):
    """In FLU: forward stick -> v̇_x > 0; right stick -> v̇_y < 0 (−y is the vehicle's right), +y in FRD."""
    _, _, vdot = _accel(rhs, _from_manual(1000, 0), 0.0)
    assert vdot[0] > 0 and abs(vdot[1]) < 1e-12
    _, _, vdot = _accel(rhs, _from_manual(0, 1000), 0.0)
    assert vdot[1] < 0 and abs(vdot[0]) < 1e-12
    assert vec_flu_to_frd(vdot)[1] > 0


@pytest.mark.parametrize("source", ["manual", "rc"])
def test_facing_north_forward_is_north_right_is_east(rhs, source):
    yaw_north = math.pi / 2  # ENU yaw: the FLU nose along +y = North
    fwd_sticks = _from_manual(1000, 0) if source == "manual" else _from_rc(1500, 1000)
    right_sticks = _from_manual(0, 1000) if source == "manual" else _from_rc(2000, 1500)
    for sticks, axis in ((fwd_sticks, 0), (right_sticks, 1)):
        xi, a_enu, vdot_b = _accel(rhs, sticks, yaw_north)
        s = state_to_ned(xi)
        assert s.euler_ned_rad[2] == pytest.approx(0.0, abs=1e-12)  # MAVLink yaw 0 = facing North
        # two routes to the NED acceleration: inertial ENU -> NED, and FLU -> FRD -> R_ned_frd
        a_ned = T_NED_ENU @ a_enu
        a_ned_2 = rotation_from_quat(s.q_ned_frd) @ vec_flu_to_frd(vdot_b)
        assert np.max(np.abs(a_ned - a_ned_2)) < 1e-12
        expected = G * math.tan(MAPPING.max_tilt_rad)
        assert a_ned[axis] == pytest.approx(expected, rel=1e-12)  # axis 0: North, axis 1: East
        assert abs(a_ned[1 - axis]) < 1e-9 and abs(a_ned[2]) < 1e-9
