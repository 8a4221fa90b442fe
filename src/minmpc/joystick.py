"""``minmpc joystick`` — a USB gamepad bridged to MANUAL_CONTROL for the service.

The gamepad is read through SDL2's joystick API (pygame, imported only when a
device is opened; ``pip install 'minmpc[joystick]'``). The bridge talks to the
service's ground-station link as a ground station would, like ``minmpc pilot``:
HEARTBEAT as MAV_TYPE_GCS at 1 Hz (sysid 255, compid 190 by default) and
MANUAL_CONTROL to target system 1 at ``--rate-hz`` (default 50 Hz), over
:class:`minmpc.proto.link.MavlinkUdp` (loopback only). ``--arm`` arms the
vehicle first (COMMAND_LONG MAV_CMD_COMPONENT_ARM_DISARM until acknowledged).

Axis mapping (SDL axis indices; ``--roll-axis``, ``--pitch-axis``,
``--thrust-axis``). The defaults are Mode 2 on SDL's standard gamepad layout
(the axis order of SDL's HIDAPI drivers for Xbox, PlayStation and Switch Pro
controllers: 0 left X, 1 left Y, 2 right X, 3 right Y, 4 left trigger, 5 right
trigger): roll = right stick X (2), pitch = right stick Y (3), thrust = left
stick Y (1). Other drivers order axes differently (Linux ``xpad``: 0 left X,
1 left Y, 2 left trigger, 3 right X, 4 right Y, 5 right trigger: use
``--roll-axis 3 --pitch-axis 4``; RC transmitters in USB joystick mode usually
report roll, pitch, thrust as 0, 1, 2); ``--list`` shows what SDL sees.

SDL reports an axis in [-1, 1] with X + = right and Y + = towards the pilot
(stick pulled back / down). The sticks sent (:class:`minmpc.layout.StickInput`):

* ``roll  = D(+a_roll)``   (+1 = full right);
* ``pitch = D(-a_pitch)``  (+1 = stick pushed forward: SDL's Y sign is flipped);
* ``--thrust-mode stick`` (default; a spring-centred or free left stick):
  ``thrust = (1 + D(-a_thrust)) / 2`` — stick fully up = 1, centred = 0.5
  (just under the default model's hover thrust m g / F_max ≈ 0.53), fully
  down = 0;
* ``--thrust-mode trigger`` (an analog trigger resting at -1):
  ``thrust = D((1 + a_thrust) / 2)`` — released = 0, fully pressed = 1;

where ``D`` is the dead zone with rescaling, ``D(x) = 0`` for ``|x| < dz``,
else ``sign(x) (|x| - dz) / (1 - dz)`` (``--deadzone``, default 0.05; the
stick's full travel still reaches ±1). ``--invert-roll``, ``--invert-pitch``,
``--invert-thrust`` negate the raw axis first, for devices with the other sign.

On the wire (:func:`minmpc.proto.manual.encode_manual_control`) MANUAL_CONTROL
axes are in 1/1000 of full stick: ``x = 1000 pitch``, ``y = 1000 roll``
(−1000..1000), ``z = 1000 thrust`` (0..1000), ``r = 0`` (the service ignores
yaw). Turning normalized sticks into roll/pitch angles [rad] in the model
frame and a rotor speed is the service's business (its stick mapping).

Safety. When the device disconnects (SDL's device-removed event), a mapped
axis is missing, an axis value is not finite, or — with ``--input-timeout-s``
T > 0 — the mapped axes have not changed for T seconds, the bridge stops
sending MANUAL_CONTROL (it never substitutes neutral or hover sticks) and logs
a warning: the service's input-loss handling (COM_RC_LOSS_T) takes over. It
resumes, with a log line, when the same kind of device (same SDL GUID) is back
or the axes move again. HEARTBEAT continues meanwhile. The input timeout is off
by default because SDL sends no events while the sticks are held still.

Exit codes: 0 stopped by SIGINT/SIGTERM; 1 arming failed; 2 bad options, no
device (the error names SDL's device count), pygame missing.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

from minmpc.cliconv import (EXIT_BAD_INPUT, EXIT_OK, EXIT_RUN_FAILED, add_common_options, configure_logging,
                            exit_codes_epilog, plain_text)
from minmpc.gcsclient import arm_vehicle, send_gcs_heartbeat
from minmpc.layout import StickInput
from minmpc.proto.link import LinkError, LinkTimeout, MavlinkUdp
from minmpc.proto.manual import encode_manual_control

log = logging.getLogger(__name__)

THRUST_MODES = ("stick", "trigger")
HEARTBEAT_PERIOD_S = 1.0
GCS_COMPONENT_ID = 190  # MAV_COMP_ID_MISSIONPLANNER, as minmpc pilot and QGroundControl use
MAX_RECV_WAIT_S = 0.05
"""Longest single wait in the loop: a stop request is seen within this."""


class JoystickError(RuntimeError):
    """No usable joystick (none found, bad index, missing axes, pygame not installed)."""


# ----------------------------------------------------------------- mapping


def apply_deadzone(x: float, deadzone: float) -> float:
    """Dead zone with rescaling on [-1, 1]: 0 for ``|x| < dz``, else ``sign(x) (|x| - dz) / (1 - dz)``.

    ``x`` is clipped to [-1, 1] first (pygame reports -32768 as exactly -1 and
    32767 as 0.99997).
    """
    x = min(max(x, -1.0), 1.0)
    mag = abs(x)
    if mag < deadzone:
        return 0.0
    return math.copysign((mag - deadzone) / (1.0 - deadzone), x)


def _check_axis(name: str, v: object) -> None:
    if isinstance(v, bool) or not isinstance(v, int) or v < 0:
        raise ValueError(f"JoystickMapping.{name} must be a non-negative integer SDL axis index, got {v!r}")


@dataclass(frozen=True)
class JoystickMapping:
    """SDL axes -> normalized sticks (module docstring: signs, dead zone, thrust modes).

    ``roll_axis``, ``pitch_axis``, ``thrust_axis``: distinct SDL axis indices
    (defaults: Mode 2 on SDL's standard gamepad layout). ``thrust_mode``:
    ``"stick"`` ([-1, 1], up = full) or ``"trigger"`` (rest -1 = none,
    pressed +1 = full). ``deadzone`` in [0, 1) of the axis range.
    ``invert_*`` negate the raw axis. ``rate_hz``: MANUAL_CONTROL rate, 1..500 Hz.
    """

    roll_axis: int = 2
    pitch_axis: int = 3
    thrust_axis: int = 1
    thrust_mode: str = "stick"
    deadzone: float = 0.05
    invert_roll: bool = False
    invert_pitch: bool = False
    invert_thrust: bool = False
    rate_hz: float = 50.0

    def __post_init__(self) -> None:
        for name in ("roll_axis", "pitch_axis", "thrust_axis"):
            _check_axis(name, getattr(self, name))
        axes = {"roll_axis": self.roll_axis, "pitch_axis": self.pitch_axis, "thrust_axis": self.thrust_axis}
        if len(set(axes.values())) != 3:
            text = ", ".join(f"{k}={v}" for k, v in axes.items())
            raise ValueError(f"JoystickMapping axes must be distinct, got {text}")
        if self.thrust_mode not in THRUST_MODES:
            raise ValueError(f"JoystickMapping.thrust_mode must be one of {', '.join(THRUST_MODES)}, "
                             f"got {self.thrust_mode!r}")
        if isinstance(self.deadzone, bool) or not isinstance(self.deadzone, (int, float)) or \
                not (0.0 <= self.deadzone < 1.0):
            raise ValueError(f"JoystickMapping.deadzone must be in [0, 1), got {self.deadzone!r}")
        if isinstance(self.rate_hz, bool) or not isinstance(self.rate_hz, (int, float)) or \
                not (1.0 <= self.rate_hz <= 500.0):
            raise ValueError(f"JoystickMapping.rate_hz must be in 1..500 Hz, got {self.rate_hz!r}")
        for name in ("invert_roll", "invert_pitch", "invert_thrust"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"JoystickMapping.{name} must be a bool, got {getattr(self, name)!r}")

    @property
    def axes(self) -> tuple[int, int, int]:
        """(roll, pitch, thrust) SDL axis indices."""
        return self.roll_axis, self.pitch_axis, self.thrust_axis

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz

    def sticks(self, roll_raw: float, pitch_raw: float, thrust_raw: float) -> StickInput:
        """Raw SDL axis values in [-1, 1] -> sticks (roll, pitch in [-1, 1], thrust in [0, 1])."""
        dz = self.deadzone
        roll = apply_deadzone(-roll_raw if self.invert_roll else roll_raw, dz)
        pitch = apply_deadzone(pitch_raw if self.invert_pitch else -pitch_raw, dz)
        t = -thrust_raw if self.invert_thrust else thrust_raw
        if self.thrust_mode == "stick":
            thrust = 0.5 * (1.0 + apply_deadzone(-t, dz))
        else:
            thrust = apply_deadzone(0.5 * (1.0 + min(max(t, -1.0), 1.0)), dz)
        return StickInput(roll=roll, pitch=pitch, thrust=thrust)


# ------------------------------------------------------------------ device


class AxisSource(Protocol):
    """A joystick as the bridge sees it; tests pass a fake.

    ``poll()`` processes pending device events and returns False while the
    device is disconnected. ``num_axes`` is the number of axes (0 while
    disconnected) and ``get_axis(i)`` axis ``i`` in [-1, 1] (SDL's signs).
    """

    @property
    def num_axes(self) -> int: ...

    def get_axis(self, index: int) -> float: ...

    def poll(self) -> bool: ...


def _import_pygame() -> Any:
    """pygame with SDL set up for a headless joystick reader (environment of this process only)."""
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")  # its banner would go to our stdout
    # No window is ever opened: let joystick events through without focus.
    os.environ.setdefault("SDL_JOYSTICK_ALLOW_BACKGROUND_EVENTS", "1")
    if sys.platform.startswith(("linux", "freebsd", "openbsd", "netbsd")) and not (
            os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        # SDL's event queue (which updates joystick state) needs its video subsystem; headless: the dummy driver
        os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    try:
        import pygame
    except ImportError as exc:
        raise JoystickError(f"pygame is not installed ({exc}); pip install 'minmpc[joystick]'") from None
    pygame.display.init()
    pygame.joystick.init()
    return pygame


def list_devices() -> list[dict[str, Any]]:
    """What SDL sees: one dict per device (index, name, guid, axes, buttons, hats)."""
    pg = _import_pygame()
    out = []
    try:
        for i in range(pg.joystick.get_count()):
            j = pg.joystick.Joystick(i)
            out.append({"index": i, "name": j.get_name(), "guid": j.get_guid(), "axes": j.get_numaxes(),
                        "buttons": j.get_numbuttons(), "hats": j.get_numhats()})
    finally:
        pg.joystick.quit()
        pg.display.quit()
    return out


class PygameAxisSource:
    """An :class:`AxisSource` on SDL device ``device_index`` (pygame's joystick module).

    Raises :class:`JoystickError` naming SDL's device count when there is no
    such device. Disconnection is SDL's JOYDEVICEREMOVED for our instance; a
    device added later with the same GUID (the same model, e.g. re-plugged)
    is opened in its place.
    """

    def __init__(self, device_index: int = 0) -> None:
        self._pg = _import_pygame()
        n = self._pg.joystick.get_count()
        if n == 0:
            self.close()
            raise JoystickError("no joystick found: SDL reports 0 devices (SDL_NumJoysticks() = 0); plug in "
                                "a gamepad and check read access to /dev/input/event* (Linux)")
        if not (0 <= device_index < n):
            self.close()
            raise JoystickError(f"no joystick at --device {device_index}: SDL reports {n} device(s) "
                                f"(indices 0..{n - 1}; see 'minmpc joystick --list')")
        self._joy: Any = None
        self._open(self._pg.joystick.Joystick(device_index))
        self._guid = self._joy.get_guid()

    def _open(self, joy: Any) -> None:
        joy.init()
        self._joy = joy
        self._instance_id = joy.get_instance_id()
        self.name = joy.get_name()
        log.info("joystick %r (SDL instance %d, GUID %s): %d axes", self.name, self._instance_id,
                 joy.get_guid(), joy.get_numaxes())

    @property
    def connected(self) -> bool:
        return self._joy is not None

    @property
    def num_axes(self) -> int:
        return 0 if self._joy is None else int(self._joy.get_numaxes())

    def get_axis(self, index: int) -> float:
        if self._joy is None:
            raise JoystickError("joystick disconnected")
        return float(self._joy.get_axis(index))

    def poll(self) -> bool:
        pg = self._pg
        for ev in pg.event.get():  # also pumps SDL, which updates the axis values
            if ev.type == pg.JOYDEVICEREMOVED and self._joy is not None and ev.instance_id == self._instance_id:
                log.warning("joystick %r disconnected", self.name)
                self._joy = None
            elif ev.type == pg.JOYDEVICEADDED and self._joy is None:
                joy = pg.joystick.Joystick(ev.device_index)
                if joy.get_guid() == self._guid:
                    self._open(joy)
                else:
                    log.info("ignoring joystick %r (GUID %s): not the kind that was disconnected (%s)",
                             joy.get_name(), joy.get_guid(), self._guid)
        return self._joy is not None

    def close(self) -> None:
        try:
            self._pg.joystick.quit()
            self._pg.display.quit()
        except Exception as exc:  # noqa: BLE001 - shutting down anyway
            log.debug("pygame shutdown: %s", exc)


# ------------------------------------------------------------------ bridge


class JoystickBridge:
    """Joystick -> MANUAL_CONTROL on ``link``, plus HEARTBEAT at 1 Hz.

    :meth:`tick` is one sample (poll, map, send or not); :meth:`run` calls it
    at ``mapping.rate_hz`` of ``clock`` (s) until :meth:`stop`, reading and
    discarding what the vehicle sends in between (its first HEARTBEAT is
    logged). ``input_timeout_s`` > 0: no change of the mapped axes for that
    long counts as input loss (0 = off). Counters: ``sent`` (MANUAL_CONTROL),
    ``heartbeats``, ``losses`` (transitions to "not sending").
    """

    def __init__(self, link: MavlinkUdp, source: AxisSource, mapping: JoystickMapping, *,
                 target_system: int = 1, input_timeout_s: float = 0.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if not (1 <= target_system <= 255):
            raise ValueError(f"target_system must be 1..255, got {target_system!r}")
        if not (input_timeout_s >= 0 and math.isfinite(input_timeout_s)):
            raise ValueError(f"input_timeout_s must be >= 0 s (0 = off), got {input_timeout_s!r}")
        self.link = link
        self.source = source
        self.mapping = mapping
        self.target = target_system
        self.input_timeout_s = float(input_timeout_s)
        self.clock = clock
        self.sent = 0
        self.heartbeats = 0
        self.losses = 0
        self.sending = True
        self.last_sticks: StickInput | None = None
        self._last_raw: tuple[float, float, float] | None = None
        self._last_change_s = -math.inf
        self._vehicle_seen = False
        self._stop = threading.Event()

    def stop(self, *_: object) -> None:
        self._stop.set()

    def check_axes(self) -> None:
        """Raise :class:`JoystickError` if the device lacks a mapped axis."""
        n = self.source.num_axes
        for name, axis in zip(("roll", "pitch", "thrust"), self.mapping.axes):
            if axis >= n:
                raise JoystickError(f"--{name}-axis {axis} does not exist: the joystick has {n} axes "
                                    f"(0..{n - 1}; see 'minmpc joystick --list')")

    # -- MAVLink
    def heartbeat(self) -> None:
        send_gcs_heartbeat(self.link)
        self.heartbeats += 1

    def arm(self, timeout_s: float = 5.0) -> None:
        """Arm as ``minmpc pilot --arm``: :func:`minmpc.gcsclient.arm_vehicle` (heartbeats meanwhile)."""
        arm_vehicle(self.link, self.target, timeout_s, stopped=self._stop.is_set)

    # -- one sample
    def _read(self, now: float) -> tuple[tuple[float, float, float] | None, str]:
        try:
            if not self.source.poll():
                return None, "the joystick is disconnected"
            n = self.source.num_axes
            if max(self.mapping.axes) >= n:
                return None, f"the joystick has {n} axes, the mapping needs axis {max(self.mapping.axes)}"
            r, q, t = (float(self.source.get_axis(i)) for i in self.mapping.axes)
        except Exception as exc:  # noqa: BLE001 - a failing device is a lost device, not a crash
            return None, f"reading the joystick failed: {exc}"
        raw = (r, q, t)
        if not all(math.isfinite(v) for v in raw):
            return None, f"non-finite axis value {raw}"
        if raw != self._last_raw:
            self._last_raw = raw
            self._last_change_s = now
        elif self.input_timeout_s > 0 and now - self._last_change_s > self.input_timeout_s:
            return None, f"no joystick input for {now - self._last_change_s:.1f} s (--input-timeout-s)"
        return raw, ""

    def tick(self, now: float | None = None) -> StickInput | None:
        """Read the joystick and send one MANUAL_CONTROL; None (nothing sent) while input is lost."""
        now = self.clock() if now is None else now
        raw, why = self._read(now)
        if raw is None:
            if self.sending:
                self.sending = False
                self.losses += 1
                log.warning("%s: MANUAL_CONTROL stopped, the service's input-loss handling (COM_RC_LOSS_T) "
                            "takes over", why)
            return None
        if not self.sending:
            self.sending = True
            log.warning("joystick input back: sending MANUAL_CONTROL again")
        sticks = self.mapping.sticks(*raw)
        x, y, z, r = encode_manual_control(sticks)
        self.link.send(self.link.mav.manual_control_encode(self.target, x, y, z, r, 0))
        self.sent += 1
        self.last_sticks = sticks
        return sticks

    # -- loop
    def _wait_until(self, t: float) -> None:
        """Read (and drop) the vehicle's messages until ``t`` or a stop request."""
        while not self._stop.is_set():
            left = t - self.clock()
            if left <= 0:
                return
            m = self.link.recv(min(left, MAX_RECV_WAIT_S))
            if m is not None and not self._vehicle_seen and m.get_type() == "HEARTBEAT" \
                    and m.get_srcSystem() == self.target:
                self._vehicle_seen = True
                log.info("vehicle %d heard on %s", self.target, self.link.url)

    def run(self, duration_s: float | None = None) -> int:
        """Send at ``mapping.rate_hz`` until :meth:`stop` (or ``duration_s`` of ``clock``); returns 0."""
        period = self.mapping.period_s
        start = self.clock()
        next_t = start
        last_hb = -math.inf
        while not self._stop.is_set():
            now = self.clock()
            if duration_s is not None and now - start >= duration_s:
                break
            if now - last_hb >= HEARTBEAT_PERIOD_S:
                self.heartbeat()
                last_hb = now
            self.tick(now)
            next_t += period
            if next_t < now - period:
                next_t = now  # fell behind (a stalled process): no burst of MANUAL_CONTROL to catch up
            self._wait_until(next_t)
        log.info("joystick bridge stopped: %d MANUAL_CONTROL, %d HEARTBEAT sent, %d input losses",
                 self.sent, self.heartbeats, self.losses)
        return 0


# ----------------------------------------------------------------- command


def build_parser() -> argparse.ArgumentParser:
    d = JoystickMapping()
    p = argparse.ArgumentParser(prog="minmpc joystick", description=plain_text(__doc__),
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=exit_codes_epilog(EXIT_OK, EXIT_RUN_FAILED, EXIT_BAD_INPUT, say={
                                    EXIT_OK: "stopped by Ctrl-C/SIGTERM (or --list printed)",
                                    EXIT_RUN_FAILED: "arming failed or the link failed",
                                    EXIT_BAD_INPUT: "bad input (an option, no such joystick, too few axes), "
                                                    "one line on stderr"}))
    p.add_argument("--gcs", default="udpout:127.0.0.1:14550",
                   help="the service's ground-station link (default udpout:127.0.0.1:14550)")
    p.add_argument("--device", type=int, default=0, metavar="INDEX", help="SDL joystick index (default 0)")
    p.add_argument("--list", action="store_true", help="list the joysticks SDL sees (index, name, axes) and exit")
    p.add_argument("--rate-hz", type=float, default=d.rate_hz,
                   help=f"MANUAL_CONTROL rate, Hz, 1..500 (default {d.rate_hz:g})")
    p.add_argument("--deadzone", type=float, default=d.deadzone,
                   help=f"dead zone, fraction of the axis range in [0, 1), rescaled outside (default {d.deadzone:g})")
    p.add_argument("--roll-axis", type=int, default=d.roll_axis,
                   help=f"SDL axis for roll, + = right (default {d.roll_axis}: right stick X)")
    p.add_argument("--pitch-axis", type=int, default=d.pitch_axis,
                   help=f"SDL axis for pitch, SDL - = forward (default {d.pitch_axis}: right stick Y)")
    p.add_argument("--thrust-axis", type=int, default=d.thrust_axis,
                   help=f"SDL axis for thrust (default {d.thrust_axis}: left stick Y)")
    p.add_argument("--thrust-mode", choices=THRUST_MODES, default=d.thrust_mode,
                   help="stick: up = full, centre = half, down = none; trigger: released (-1) = none, "
                        f"pressed (+1) = full (default {d.thrust_mode})")
    p.add_argument("--invert-roll", action="store_true", help="negate the roll axis")
    p.add_argument("--invert-pitch", action="store_true", help="negate the pitch axis")
    p.add_argument("--invert-thrust", action="store_true", help="negate the thrust axis")
    p.add_argument("--input-timeout-s", type=float, default=0.0,
                   help="stop sending when the mapped axes have not changed for this long, s (default 0 = off: "
                        "SDL sends nothing while the sticks are held still)")
    p.add_argument("--arm", action="store_true", help="arm the vehicle first (COMMAND_LONG, waits for the ack)")
    p.add_argument("--arm-timeout-s", type=float, default=5.0, help="--arm: wait for the ack, s (default 5)")
    p.add_argument("--sysid", type=int, default=255, help=f"our MAVLink system id (default 255, compid "
                                                          f"{GCS_COMPONENT_ID})")
    p.add_argument("--target-system", type=int, default=1, help="the vehicle's system id (default 1)")
    add_common_options(p)
    return p


def _print_devices() -> int:
    try:
        devices = list_devices()
    except JoystickError as exc:
        print(f"minmpc joystick: {exc}", file=sys.stderr)
        return 2
    if not devices:
        print("no joystick: SDL reports 0 devices")
    for dev in devices:
        print(f"{dev['index']}: {dev['name']}  (GUID {dev['guid']}; {dev['axes']} axes, {dev['buttons']} buttons, "
              f"{dev['hats']} hats)")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(None if argv is None else list(argv))
    configure_logging(args)  # input loss and recovery are warnings: visible by default (-q too)
    if args.list:
        return _print_devices()
    try:
        mapping = JoystickMapping(roll_axis=args.roll_axis, pitch_axis=args.pitch_axis,
                                  thrust_axis=args.thrust_axis, thrust_mode=args.thrust_mode,
                                  deadzone=args.deadzone, invert_roll=args.invert_roll,
                                  invert_pitch=args.invert_pitch, invert_thrust=args.invert_thrust,
                                  rate_hz=args.rate_hz)
        if not (args.arm_timeout_s > 0):
            raise ValueError(f"--arm-timeout-s must be positive, got {args.arm_timeout_s:g}")
        link = MavlinkUdp(args.gcs, source_system=args.sysid, source_component=GCS_COMPONENT_ID)
    except (ValueError, LinkError, OSError) as exc:
        print(f"minmpc joystick: {exc}", file=sys.stderr)
        return 2
    source: PygameAxisSource | None = None
    try:
        try:
            source = PygameAxisSource(args.device)
            bridge = JoystickBridge(link, source, mapping, target_system=args.target_system,
                                    input_timeout_s=args.input_timeout_s)
            bridge.check_axes()
        except (JoystickError, ValueError) as exc:
            print(f"minmpc joystick: {exc}", file=sys.stderr)
            return 2
        old = ({s: signal.signal(s, bridge.stop) for s in (signal.SIGINT, signal.SIGTERM)}
               if threading.current_thread() is threading.main_thread() else {})
        try:
            if args.arm:
                bridge.arm(args.arm_timeout_s)
            return bridge.run()
        except (LinkTimeout, RuntimeError) as exc:
            print(f"minmpc joystick: {exc}", file=sys.stderr)
            return 1
        finally:
            for s, h in old.items():
                signal.signal(s, h)
    finally:
        link.close()
        if source is not None:
            source.close()


__all__ = [
    "AxisSource",
    "JoystickBridge",
    "JoystickError",
    "JoystickMapping",
    "PygameAxisSource",
    "THRUST_MODES",
    "apply_deadzone",
    "build_parser",
    "list_devices",
    "main",
]


if __name__ == "__main__":
    sys.exit(main())
