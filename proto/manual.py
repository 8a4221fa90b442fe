"""Pilot input on the wire -> normalized sticks (:class:`minmpc.layout.StickInput`).

MANUAL_CONTROL (as QGroundControl and PX4 send it, and MAVSDK's manual_control):

* ``x`` pitch, −1000..1000, **+ = stick forward** -> ``pitch = x / 1000``;
* ``y`` roll, −1000..1000, **+ = stick right** -> ``roll = y / 1000``;
* ``z`` thrust, 0..1000 -> ``thrust = z / 1000``;
* ``r`` yaw is read but unused (the paper assumes a zero yaw-rate command);
* an axis equal to INT16_MAX (32767) is *invalid*: that axis keeps its
  previous value (the neutral stick before any value arrived).

RC_CHANNELS_OVERRIDE (as MAVProxy's ``rc`` command sends it), PWM µs 1000..2000,
ArduPilot/PX4 channel order and directions:

* ch1 roll: 2000 = full right; ch2 pitch: **1000 = full forward** (ArduPilot's
  pitch channel is reversed: low PWM is nose down); ch3 throttle: 1000 = 0,
  2000 = full; ch4 yaw unused;
* 0 and UINT16_MAX (65535) mean "not overridden": the axis keeps its value.

Out-of-range or non-integer axes reject the whole message (counted by the
caller): a stick command is used as a whole or not at all.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from minmpc.layout import StickInput

INT16_MAX = 32767
UINT16_MAX = 65535
PWM_MIN, PWM_MAX = 1000, 2000


class InputStatus(enum.Enum):
    ACCEPTED = "accepted"
    OUT_OF_RANGE = "out_of_range"
    NO_AXES = "no_axes"
    RELEASED = "released"  # RC_CHANNELS_OVERRIDE with channels set to 0: the ground station lets go


@dataclass(frozen=True)
class ManualDecode:
    status: InputStatus
    sticks: StickInput
    reason: str = ""


def neutral_sticks(hover_thrust: float) -> StickInput:
    """Centered attitude sticks with the thrust that holds hover (fraction of full thrust)."""
    return StickInput(0.0, 0.0, hover_thrust)


def _is_int(v: object) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def decode_manual_control(x: int, y: int, z: int, r: int, previous: StickInput) -> ManualDecode:
    """MANUAL_CONTROL axes -> sticks; invalid (INT16_MAX) axes keep ``previous``."""
    vals = {"x": x, "y": y, "z": z, "r": r}
    for name, v in vals.items():
        if not _is_int(v):
            return ManualDecode(InputStatus.OUT_OF_RANGE, previous, f"MANUAL_CONTROL.{name} is not an integer")
    for name in ("x", "y", "r"):
        v = vals[name]
        if v != INT16_MAX and not (-1000 <= v <= 1000):
            return ManualDecode(InputStatus.OUT_OF_RANGE, previous, f"MANUAL_CONTROL.{name}={v} outside -1000..1000")
    if z != INT16_MAX and not (0 <= z <= 1000):
        return ManualDecode(InputStatus.OUT_OF_RANGE, previous, f"MANUAL_CONTROL.z={z} outside 0..1000")
    if x == INT16_MAX and y == INT16_MAX and z == INT16_MAX:
        return ManualDecode(InputStatus.NO_AXES, previous, "MANUAL_CONTROL with no valid pitch/roll/thrust axis")
    return ManualDecode(InputStatus.ACCEPTED, StickInput(
        roll=previous.roll if y == INT16_MAX else y / 1000.0,
        pitch=previous.pitch if x == INT16_MAX else x / 1000.0,
        thrust=previous.thrust if z == INT16_MAX else z / 1000.0,
    ))


def encode_manual_control(sticks: StickInput) -> tuple[int, int, int, int]:
    """Sticks -> MANUAL_CONTROL (x, y, z, r), rounded to the wire's integer resolution."""
    x = int(round(max(-1.0, min(1.0, sticks.pitch)) * 1000))
    y = int(round(max(-1.0, min(1.0, sticks.roll)) * 1000))
    z = int(round(max(0.0, min(1.0, sticks.thrust)) * 1000))
    return x, y, z, 0


def decode_rc_override(ch1: int, ch2: int, ch3: int, ch4: int, previous: StickInput) -> ManualDecode:
    """RC_CHANNELS_OVERRIDE channels 1-4 (PWM µs) -> sticks; 0 / UINT16_MAX keep ``previous``."""
    chans = {"chan1_raw": ch1, "chan2_raw": ch2, "chan3_raw": ch3, "chan4_raw": ch4}
    for name, v in chans.items():
        if not _is_int(v):
            return ManualDecode(InputStatus.OUT_OF_RANGE, previous, f"RC_CHANNELS_OVERRIDE.{name} is not an integer")
        if v not in (0, UINT16_MAX) and not (PWM_MIN <= v <= PWM_MAX):
            return ManualDecode(InputStatus.OUT_OF_RANGE, previous,
                                f"RC_CHANNELS_OVERRIDE.{name}={v} outside {PWM_MIN}..{PWM_MAX}")
    keep = (0, UINT16_MAX)
    if ch1 in keep and ch2 in keep and ch3 in keep:
        # MAVLink: 0 releases a channel back to the RC radio, UINT16_MAX ignores the field.  Releasing the
        # attitude and thrust channels (MAVProxy's `rc all 0`) is the ground station letting go, not bad input.
        if 0 in (ch1, ch2, ch3):
            return ManualDecode(InputStatus.RELEASED, previous, "RC_CHANNELS_OVERRIDE releases the override")
        return ManualDecode(InputStatus.NO_AXES, previous, "RC_CHANNELS_OVERRIDE ignores roll, pitch and throttle")
    mid = (PWM_MIN + PWM_MAX) / 2.0
    half = (PWM_MAX - PWM_MIN) / 2.0
    return ManualDecode(InputStatus.ACCEPTED, StickInput(
        roll=previous.roll if ch1 in keep else (ch1 - mid) / half,
        pitch=previous.pitch if ch2 in keep else (mid - ch2) / half,
        thrust=previous.thrust if ch3 in keep else (ch3 - PWM_MIN) / (PWM_MAX - PWM_MIN),
    ))
