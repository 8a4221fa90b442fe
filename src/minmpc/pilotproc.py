"""``minmpc pilot`` — the joystick-bridge side of the SITL.

It connects to the service's ground-station link as a ground station would
(HEARTBEAT as MAV_TYPE_GCS, sysid 255 by default), reads the vehicle's
telemetry, runs a pilot (the novice or experienced emulator, or a replayed
stick file; :mod:`minmpc.pilot`) and sends MANUAL_CONTROL.

State seen by the pilot: LOCAL_POSITION_NED (position, NED velocity),
ATTITUDE (roll, pitch, yaw, FRD body rates) and MINMPC_ROTOR_SPEED, paired by
their timestamps (time_boot_ms / time_usec of the same simulated instant),
converted to the model's ENU/FLU state by :func:`minmpc.proto.frames.state_from_telemetry`.

Clock modes:

* real time (default): MANUAL_CONTROL at ``--rate-hz`` (default 50 Hz,
  QGroundControl sends 25 Hz or more) with the sticks computed from the newest
  complete state;
* ``--lockstep``: exactly one MANUAL_CONTROL per complete state set, sent as
  soon as the set is complete; the service (``--lockstep-pilot``) waits for it
  before its feedback phase, so pilot and controller advance with simulated
  time, not the wall clock.  A state set repeated for the same instant (the
  service sends it again when our answer was lost, ``--pilot-resend-s``) is
  answered with the stored MANUAL_CONTROL of that instant: the pilot is not
  stepped twice, so the run is the same as without the loss.
"""

from __future__ import annotations

import argparse
import logging
import math
import signal
import sys
import time
from pathlib import Path

import numpy as np

from minmpc.adversary import AdversaryPilot
from minmpc.cliconv import (EXIT_BAD_INPUT, EXIT_OK, EXIT_RUN_FAILED, add_common_options, add_scenario_arguments,
                            configure_logging, exit_codes_epilog, scenario_argument)
from minmpc.gcsclient import arm_vehicle, send_gcs_heartbeat
from minmpc.heap import settle_heap
from minmpc.ocp import OcpSettings
from minmpc.pilot import PILOT_PROFILES, EmulatedPilot, Pilot, PilotError, ReplayPilot, StickMapping
from minmpc.proto.frames import state_from_telemetry
from minmpc.proto.link import LinkTimeout, MavlinkUdp
from minmpc.proto.manual import encode_manual_control
from minmpc.sim.scenario import Scenario, ScenarioError, add_rotor_factor_option, open_scenario

log = logging.getLogger("minmpc.pilot")


class TelemetryAssembler:
    """Pairs ATTITUDE, LOCAL_POSITION_NED and MINMPC_ROTOR_SPEED of one instant (ms) into ξ."""

    def __init__(self) -> None:
        self._parts: dict[int, dict[str, object]] = {}

    def add(self, m) -> tuple[float, np.ndarray] | None:
        kind = m.get_type()
        t_ms = int(round(m.time_usec / 1000.0)) if kind == "MINMPC_ROTOR_SPEED" else int(m.time_boot_ms)
        parts = self._parts.setdefault(t_ms, {})
        parts[kind] = m
        if len(parts) < 3:
            return None
        for old in [k for k in self._parts if k <= t_ms]:
            del self._parts[old]
        att, pos, rot = parts["ATTITUDE"], parts["LOCAL_POSITION_NED"], parts["MINMPC_ROTOR_SPEED"]
        xi = state_from_telemetry((pos.x, pos.y, pos.z), (pos.vx, pos.vy, pos.vz),
                                  (att.roll, att.pitch, att.yaw), (att.rollspeed, att.pitchspeed, att.yawspeed),
                                  tuple(rot.omega_khz))
        if not np.all(np.isfinite(xi)):
            log.warning("non-finite telemetry at t=%d ms ignored", t_ms)
            return None
        return t_ms / 1000.0, xi


def make_pilot(profile: str, replay: Path | None, sc: Scenario, mapping: StickMapping) -> Pilot:
    if profile == "replay":
        if replay is None:
            raise PilotError("--profile replay needs --replay FILE")
        return ReplayPilot.from_file(replay, mapping)
    if profile == "adversary":
        if sc.pilot.adversary is None:
            raise PilotError("--profile adversary needs a scenario whose [pilot] is an adversary")
        return AdversaryPilot(sc.pilot.adversary, sc.world, mapping)
    if profile not in PILOT_PROFILES:
        raise PilotError(f"unknown pilot profile {profile!r} (known: {', '.join(PILOT_PROFILES)}, replay, "
                         f"adversary)")
    return EmulatedPilot(sc.model(), PILOT_PROFILES[profile], sc.reference.position_m,
                         mapping, OcpSettings(deadline_s=math.inf)).build()


class PilotBridge:
    def __init__(self, link: MavlinkUdp, pilot: Pilot, mapping: StickMapping, *, target_system: int = 1,
                 lockstep: bool = False, rate_hz: float = 50.0, step_s: float = OcpSettings().dt_s) -> None:
        self.link = link
        self.pilot = pilot
        self.mapping = mapping
        self.target = target_system
        self.lockstep = lockstep
        self.period_s = 1.0 / rate_hz
        self.step_s = step_s  # lockstep: simulated time between two states (the controller period)
        self.sent = 0
        self.states = 0
        self.withheld = 0  # real time: MANUAL_CONTROL not sent while the pilot's input is lost
        self._loss_logged = False
        self.repeats = 0  # lockstep: repeated states answered with the stored MANUAL_CONTROL
        self._answer: tuple[float, object] | None = None  # lockstep: (t_s, MANUAL_CONTROL) of the last state
        self._stop = False
        self._asm = TelemetryAssembler()
        self._started = False

    def stop(self, *_: object) -> None:
        self._stop = True

    def heartbeat(self) -> None:
        send_gcs_heartbeat(self.link)

    def arm(self, timeout_s: float = 5.0) -> None:
        """Arm the vehicle: :func:`minmpc.gcsclient.arm_vehicle` (heartbeats meanwhile)."""
        arm_vehicle(self.link, self.target, timeout_s, stopped=lambda: self._stop)

    def _send_sticks(self, t_s: float, xi: np.ndarray) -> None:
        lost = getattr(self.pilot, "input_lost", None)  # an adversary that loses its input (minmpc.adversary)
        if lost is not None and lost(t_s):
            if not self.lockstep:  # real time: nothing is sent, the service's link-loss rule acts
                if self.withheld == 0:
                    log.warning("pilot input lost at t=%.3f s (the scenario's adversary): no MANUAL_CONTROL", t_s)
                self.withheld += 1
                return
            if not self._loss_logged:  # lockstep: the service waits for every answer; the pilot's own rule flies
                log.warning("input loss at t=%.3f s not emulated in lockstep: the held/neutral sticks are sent", t_s)
                self._loss_logged = True
        cmd = self.pilot.command(t_s, xi)
        sticks = self.mapping.to_sticks(cmd.roll_rad, cmd.pitch_rad, cmd.thrust_n_for(self.mapping.params))
        x, y, z, r = encode_manual_control(sticks)
        msg = self.link.mav.manual_control_encode(self.target, x, y, z, r, 0)
        self._answer = (t_s, msg)
        self.link.send(msg)
        self.sent += 1
        if self.lockstep:
            # the next state comes one controller period later; the service works meanwhile
            self.pilot.prepare_next(t_s + self.step_s)

    def _answer_lockstep(self, t_s: float, xi: np.ndarray) -> None:
        if self._answer is not None and self._answer[0] == t_s:
            self.repeats += 1
            log.warning("state at t=%.3f s received again: our MANUAL_CONTROL was lost; sent again (%d repeats)",
                        t_s, self.repeats)
            self.link.send(self._answer[1])
            self.sent += 1
            return
        self._send_sticks(t_s, xi)

    def run(self, max_states: int | None = None, idle_timeout_s: float = 60.0) -> int:
        last_hb = 0.0
        last_send = 0.0
        last_rx = time.monotonic()
        latest: tuple[float, np.ndarray] | None = None
        while not self._stop:
            now = time.monotonic()
            if now - last_hb >= 1.0:
                self.heartbeat()
                last_hb = now
            m = self.link.recv(0.002 if not self.lockstep else 0.05,
                               ("ATTITUDE", "LOCAL_POSITION_NED", "MINMPC_ROTOR_SPEED"))
            if m is not None:
                last_rx = time.monotonic()
                got = self._asm.add(m)
                if got is not None and self.lockstep and self._answer is not None and got[0] == self._answer[0]:
                    self._answer_lockstep(*got)  # a repeated state: not a new one
                    continue
                if got is not None:
                    self.states += 1
                    if not self._started:
                        self.pilot.reset(got[0], got[1])
                        self._started = True
                    latest = got
                    if self.lockstep:
                        self._answer_lockstep(*got)
                    if max_states is not None and self.states >= max_states:
                        break
            elif time.monotonic() - last_rx > idle_timeout_s:
                log.warning("no telemetry for %.0f s; stopping", idle_timeout_s)
                return 1
            if not self.lockstep and latest is not None and now - last_send >= self.period_s:
                self._send_sticks(*latest)
                last_send = now
        log.info("pilot bridge stopped: %d states seen, %d MANUAL_CONTROL sent (%d repeated, %d withheld)",
                 self.states, self.sent, self.repeats, self.withheld)
        return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="minmpc pilot",
        description="Fly the service from the ground-station side: read telemetry, run a pilot, send "
                    "MANUAL_CONTROL (x = pitch, +1000 forward; y = roll, +1000 right; z = thrust 0..1000 of "
                    "4 C_T (0.09 kHz)^2).  The scenario gives the emulator its reference.",
        epilog=exit_codes_epilog(
            EXIT_OK, EXIT_RUN_FAILED, EXIT_BAD_INPUT,
            say={EXIT_OK: "stopped by SIGINT/SIGTERM",
                 EXIT_RUN_FAILED: "no telemetry from the service for 60 s, or arming failed"}))
    add_scenario_arguments(p, default="helix-novice")
    p.add_argument("--gcs", default="udpout:127.0.0.1:14550",
                   help="the service's ground-station link (default udpout:127.0.0.1:14550)")
    p.add_argument("--profile", default=None,
                   help="novice | experienced | replay | adversary (default: the scenario's [pilot].profile; "
                        "adversary takes the scenario's [pilot] spec)")
    p.add_argument("--replay", default=None, help="stick CSV for --profile replay (default: the scenario's)")
    p.add_argument("--lockstep", action="store_true",
                   help="one MANUAL_CONTROL per telemetry state (with 'minmpc service --lockstep-pilot')")
    p.add_argument("--rate-hz", type=float, default=50.0, help="real-time MANUAL_CONTROL rate, Hz (default 50)")
    p.add_argument("--arm", action="store_true", help="arm the vehicle first (COMMAND_LONG, waits for the ack)")
    p.add_argument("--sysid", type=int, default=255, help="our MAVLink system id (default 255, compid 190)")
    p.add_argument("--target-system", type=int, default=1, help="the vehicle's system id (default 1)")
    p.add_argument("--max-tilt-deg", type=float, default=None, help="full-stick tilt (default: the scenario's)")
    add_rotor_factor_option(p)
    add_common_options(p)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    scenario_argument(parser, args)
    configure_logging(args)
    try:
        sc = open_scenario(args.scenario, args.rotor_factor)
        mapping = StickMapping(sc.quadrotor_params(), math.radians(args.max_tilt_deg or sc.pilot.max_tilt_deg))
        profile = args.profile or sc.pilot.profile
        replay = Path(args.replay) if args.replay else sc.pilot.replay_file
        pilot = make_pilot(profile, replay, sc, mapping)
        if args.rate_hz <= 0:
            raise ValueError("--rate-hz must be positive")
        link = MavlinkUdp(args.gcs, source_system=args.sysid, source_component=190)
    except (ScenarioError, PilotError, ValueError, OSError) as exc:
        print(f"minmpc pilot: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    bridge = PilotBridge(link, pilot, mapping, target_system=args.target_system, lockstep=args.lockstep,
                         rate_hz=args.rate_hz)
    signal.signal(signal.SIGINT, bridge.stop)
    signal.signal(signal.SIGTERM, bridge.stop)
    try:
        if args.arm:
            bridge.arm()
        settle_heap()  # (minmpc.heap)
        return bridge.run()
    except (LinkTimeout, RuntimeError) as exc:
        print(f"minmpc pilot: {exc}", file=sys.stderr)
        return EXIT_RUN_FAILED
    finally:
        link.close()


if __name__ == "__main__":
    sys.exit(main())
