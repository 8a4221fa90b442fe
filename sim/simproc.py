"""The simulator process: a scenario's world and plant behind one MAVLink 2 link.

``minmpc sim SCENARIO --link udpin:127.0.0.1:PORT [--lockstep | --realtime]``
(or ``python -m minmpc.sim.simproc ...``) owns the scenario's world (arena,
obstacles, collision detection) and a :class:`~minmpc.sim.plant.QuadrotorPlant`
that starts hovering at ``scenario.start_pos_m`` (``hover_state``), sim time 0,
step 0.  One controller period is ``period_s`` (default 0.015 s), integrated
with ``plant_dt_s`` (default 0.001 s) RK4 sub-steps under a zero-order hold.

Link
----
MAVLink 2 on one ``udpin`` link, ``sysid 1``, ``compid 200``
(:data:`SIM_SYSTEM_ID`, :data:`SIM_COMPONENT_ID`).  The simulator learns its
peer from the first valid frame it receives (the service sends HEARTBEAT at
1 Hz); it sends nothing before that.  It then keeps that peer while it is
alive (:mod:`minmpc.proto.link` peer_mode ``"sticky"``): datagrams from any
other address are dropped and counted as the link's ``other_peer`` rejection,
so a stray sender can neither redirect the state nor command the vehicle.  A
frame from the peer's own system/component id (a restarted service, on a new
port) takes over at once; anyone may after the peer
has sent nothing valid for ``PEER_TAKEOVER_S`` (2 s; the service sends
HEARTBEAT at 1 Hz).  At exit the ``outcome`` log line ends with the link counters as JSON
(``link counters {"frames_ok": …, "bad_frames": …, "datagrams": …,
"rejected": {reason: n}}``).  Port 0 binds an ephemeral port (:attr:`Simulator.port`; the
``listening on`` log line names it).  Non-MAVLink datagrams are counted by the
link (``LinkCounters.bad_frames``) and ignored.

Received:

* ``HIL_ACTUATOR_CONTROLS``: ``controls[0..3] = τ_i / τ_max`` (rotors 1..4 as
  in eq 11, τ_max = 0.1285 N·m; ``controls[4..15]`` ignored); ``mode`` bit
  ``MAV_MODE_FLAG_SAFETY_ARMED`` (128) set when armed; ``flags`` bit
  ``HIL_ACTUATOR_CONTROLS_FLAGS_LOCKSTEP`` (1) set by a lockstep peer (a
  mismatch with the simulator's mode is logged once and counted, the command
  is still used); ``time_usec`` = sim time (µs) of the state the command was
  computed from.  **Disarmed** (bit 128 clear): the controls are ignored and
  zero torque is applied, so the rotors spin down (``Ω̇ = -k(C_D Ω² + d Ω)``)
  and the vehicle falls (in real time only once the clock runs: before the
  first armed command the vehicle rests, see "Clock modes").  **Armed** with any of ``controls[0..3]`` non-finite
  or ``|c| > 1``: the command is rejected (counted by reason in
  :class:`SimCounters`) and the previously applied torque is kept.
* ``MINMPC_ROTOR_PLAN`` (real time): the next stages of the plan the last
  command came from, ``stages`` × 4 controls (τ/τ_max) of which stage 1 starts
  at ``time_usec``.  A period in which no newer command arrived flies the plan's
  stage for that period (its last stage held after it) instead of the held
  command: a controller slower than the period sends a command every other
  period, and its plan, not its first input, says what the vehicle should do
  between (``plans``, ``plan_periods`` counted; an invalid plan is rejected by
  reason and the held command stays).  A newer command supersedes the plan;
  the FAILSAFE timeout counts from the last command, not the last plan.  In
  lockstep it is ignored (every period has its command).
* anything else (HEARTBEAT, ...) only serves to learn the peer.

Sent (once a peer is known):

* ``HEARTBEAT`` at 1 Hz (``MAV_TYPE_GENERIC``, ``MAV_AUTOPILOT_INVALID``,
  base_mode 0, system_status STANDBY before the first command, ACTIVE after),
  each followed by a ``MINMPC_SIM_STATUS``;
* after every step, and for step 0 as soon as the peer is known, the state at
  float32 precision, in this order:

  1. ``ODOMETRY``: time_usec = sim time, frame_id ``MAV_FRAME_LOCAL_NED``,
     child_frame_id ``MAV_FRAME_BODY_FRD``; x, y, z = position NED (m); q =
     (w, x, y, z) body FRD -> NED; vx, vy, vz = velocity in the **body FRD**
     frame (m/s, as child_frame_id says); roll/pitch/yawspeed = FRD body rates
     (rad/s); pose/velocity covariance all NaN (first element NaN = unknown);
     reset_counter 0; estimator_type ``MAV_ESTIMATOR_TYPE_NAIVE`` (common.xml
     has no SIM type); quality 100.  All via :func:`minmpc.proto.frames.state_to_ned`.
  2. ``MINMPC_ROTOR_SPEED``: rotor speeds Ω (kHz) and the torques (N·m) applied
     over the step that ends at time_usec (for step 0: τ_hov, the torque the
     initial hover state is in equilibrium with).
  3. ``MINMPC_SIM_STATUS(time_usec, step, state)``.

* on a collision (``World.check`` of the ENU position says collided; step 0
  included): the state as above, then ``MINMPC_COLLISION(time_usec,
  obstacle_index (-1 = arena), clearance (m, negative = penetration), x, y, z
  NED)`` once, then ``MINMPC_SIM_STATUS`` COLLIDED 3 times 10 ms apart; exit 3.
* at the end (``steps`` = round(duration / period), ``--steps`` overrides):
  ``MINMPC_SIM_STATUS`` FINISHED (the state at t = duration is not published)
  3 times 10 ms apart; exit 0.

Sim time is ``step * round(period_s * 1e6)`` µs exactly (no accumulated
rounding); ``period_s`` must be a whole number of microseconds.

Clock modes
-----------
* **lockstep** (default): the simulator owns sim time.  After publishing state
  k it waits for the ``HIL_ACTUATOR_CONTROLS`` whose ``time_usec`` equals the
  current sim time; commands for any other time are ignored and counted as
  ``stale``.  On arrival it integrates one period with that command (a
  rejected, i.e. non-finite or out-of-range, command for the right time
  advances with the previously applied torque: "keep the previous command"),
  and publishes state k+1.  Without a matching command for ``resend_s``
  (0.25 s) it re-publishes state k (UDP loss; counted in ``resends``); after
  ``lockstep_timeout_s`` (30 s) without a matching command it exits with code 4.
* **real time** (``--realtime``): **at rest until armed.**  Once the peer is
  known the simulator publishes state 0 (the start state: hovering at
  ``start_pos_m``, zero velocity, rotors at hover speed, τ_hov reported,
  state WAITING) every period, with ``time_usec`` = 0, and integrates
  nothing: its clock is held, like PX4's SITL vehicle resting on the ground
  until it is armed.  Disarmed commands meanwhile are counted
  (``commands_disarmed``) and change nothing; a rejected armed one neither.
  The first valid **armed** command starts the clock: that instant is
  t = 0, the command (computed from state 0) is applied over the first
  period, and from then on sim time follows the wall clock; every period the
  last valid command is held (zero-order hold) and the state is published
  (``time_usec`` of commands is not checked).  Why held and not a running
  clock with the vehicle frozen: the scenario's reference and duration are
  in sim time from t = 0, so a flight armed a minute after the simulator
  started still begins where the reference begins (no leap to a reference
  far ahead of the resting vehicle, no run that ends before arming), as
  in lockstep.  If no valid command arrived for ``command_timeout_s`` of sim time (0.5 s;
  PX4's COM_RC_LOSS_T is of this order; counted from the clock start, so
  never while at rest) the simulator enters **FAILSAFE** and flies what the
  vehicle's own autopilot would (``failsafe``, :mod:`minmpc.sim.failsafe`):
  ``hold`` (the default) levels the vehicle and damps its velocity, as PX4's
  and ArduPilot's Hold modes do when their offboard controller falls silent,
  so a restarted controller finds it level and nearly still, close to where
  it was; ``hover-torque`` applies the hover torque τ_hov to every rotor (each
  rotor speed converges to Ω_hov, nothing stabilizes the attitude, a tilted
  vehicle coasts and falls).  It is not a landing.  The
  next valid command ends FAILSAFE (state RUNNING).  A disarmed command
  after the clock started is zero torque as in lockstep: the vehicle falls.
  A process that falls behind the wall clock catches up by integrating the
  missed periods back to back (counted in ``late_ticks``).

Waiting for the peer's first frame is bounded by ``start_timeout_s`` (30 s,
exit 4) in both modes.  SIGINT/SIGTERM (installed by :func:`main` only) stop
the loop within ~0.05 s; the socket is closed and the exit code is 0 (nothing
more is sent: MINMPC_SIM_STATE has no "interrupted" value).

Exit codes: 0 finished or interrupted, 2 bad input (scenario, option, link
URL, port in use), 3 collision, 4 timeout (no peer / no lockstep command).
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import enum
import json
import logging
import math
import signal
import sys
import threading
import time
from dataclasses import dataclass
from types import FrameType

import numpy as np

from minmpc.cliconv import (EXIT_BAD_INPUT, EXIT_COLLIDED, EXIT_OK, EXIT_TIMEOUT, add_common_options,
                            add_scenario_arguments, configure_logging, exit_codes_epilog, in_option_terms,
                            scenario_argument)
from minmpc.heap import settle_heap
from minmpc.model import NU, QuadrotorModel, StateIndex, hover_state
from minmpc.proto import mavlink_minmpc as mavlink
from minmpc.proto.frames import state_to_ned
from minmpc.proto.link import LinkError, LinkUrl, MavlinkUdp
from minmpc.sim.failsafe import FAILSAFE_MODES, FailsafeMode, HoldFailsafe
from minmpc.sim.plant import QuadrotorPlant
from minmpc.sim.scenario import Scenario, ScenarioError, add_rotor_factor_option, open_scenario
from minmpc.sim.world import CollisionCheck

__all__ = [
    "EXIT_BAD_INPUT", "EXIT_COLLIDED", "EXIT_OK", "EXIT_TIMEOUT", "SIM_COMPONENT_ID", "SIM_SYSTEM_ID",
    "CommandDecision", "SimCounters", "SimOutcome", "SimSettings", "Simulator", "StepResult",
    "build_parser", "encode_odometry", "encode_state_messages", "main",
]

log = logging.getLogger(__name__)

SIM_SYSTEM_ID = 1
"""MAVLink system id of the simulator."""
SIM_COMPONENT_ID = 200
"""MAVLink component id of the simulator."""


TERMINAL_REPEATS = 3
"""How many times FINISHED / COLLIDED status is sent (UDP loss)."""
TERMINAL_SPACING_S = 0.01
"""Spacing of the terminal status repeats, s."""
POLL_S = 0.05
"""Longest single wait on the socket, s: bounds the reaction time to a stop request."""

ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED
LOCKSTEP_FLAG = mavlink.HIL_ACTUATOR_CONTROLS_FLAGS_LOCKSTEP
NAN21 = [math.nan] * 21


class SimOutcome(enum.Enum):
    """How a run ended, with the process exit code."""

    FINISHED = "finished"
    COLLIDED = "collided"
    TIMEOUT = "timeout"
    INTERRUPTED = "interrupted"

    @property
    def exit_code(self) -> int:
        return {SimOutcome.FINISHED: EXIT_OK, SimOutcome.INTERRUPTED: EXIT_OK,
                SimOutcome.COLLIDED: EXIT_COLLIDED, SimOutcome.TIMEOUT: EXIT_TIMEOUT}[self]


def _positive(name: str, value: object) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
        raise ValueError(f"SimSettings.{name} must be a finite number > 0, got {value!r}")


@dataclass(frozen=True)
class SimSettings:
    """Options of one simulator run (units in the names; defaults as in ``--help``).

    * ``link``: ``udpin:HOST:PORT`` on loopback; port 0 binds an ephemeral port;
    * ``lockstep``: True = lockstep clock, False = real time;
    * ``period_s``: controller period Δt, a whole number of µs and a multiple of ``plant_dt_s``;
    * ``plant_dt_s``: RK4 sub-step of the plant;
    * ``duration_s``: simulated time, None = the scenario's ``duration_s``;
    * ``steps``: number of periods, overrides ``duration_s`` (None: round(duration / period));
    * ``resend_s``: lockstep: re-publish the state after this long without its command;
    * ``lockstep_timeout_s``: lockstep: give up (exit 4) after this long without its command;
    * ``command_timeout_s``: real time: FAILSAFE after this long of sim time without a valid command (the
      vehicle's own clock: a simulator catching up late periods counts them), counted from
      the first armed command (until then the clock is held and the vehicle rests at its start);
    * ``failsafe``: what FAILSAFE flies (:class:`~minmpc.sim.failsafe.FailsafeMode`: level hold, or hover
      torque);
    * ``start_timeout_s``: both modes: give up (exit 4) if no peer frame arrives in this time;
    * ``heartbeat_period_s``: HEARTBEAT (+ SIM_STATUS) period once a peer is known.
    """

    link: str = "udpin:127.0.0.1:0"
    lockstep: bool = True
    period_s: float = 0.015
    plant_dt_s: float = 0.001
    duration_s: float | None = None
    steps: int | None = None
    resend_s: float = 0.25
    lockstep_timeout_s: float = 30.0
    command_timeout_s: float = 0.5
    failsafe: FailsafeMode = FailsafeMode.HOLD
    start_timeout_s: float = 30.0
    heartbeat_period_s: float = 1.0

    def __post_init__(self) -> None:
        if not isinstance(self.link, str):
            raise ValueError(f"SimSettings.link must be a string like udpin:127.0.0.1:14560, got {self.link!r}")
        try:
            url = LinkUrl.parse(self.link)
        except LinkError as exc:
            raise ValueError(f"SimSettings.link: {exc}") from None
        if url.mode != "udpin":
            raise ValueError(f"SimSettings.link must be a udpin URL (the simulator binds its port), got {self.link!r}")
        if not isinstance(self.lockstep, bool):
            raise ValueError(f"SimSettings.lockstep must be a bool, got {self.lockstep!r}")
        if not isinstance(self.failsafe, FailsafeMode):
            raise ValueError(f"SimSettings.failsafe must be a FailsafeMode ({', '.join(FAILSAFE_MODES)}), "
                             f"got {self.failsafe!r}")
        for name in ("period_s", "plant_dt_s", "resend_s", "lockstep_timeout_s", "command_timeout_s",
                     "start_timeout_s", "heartbeat_period_s"):
            _positive(name, getattr(self, name))
        if self.duration_s is not None:
            _positive("duration_s", self.duration_s)
        us = self.period_s * 1e6
        if abs(us - round(us)) > 1e-6 * max(1.0, us):
            raise ValueError(f"SimSettings.period_s must be a whole number of microseconds, got {self.period_s!r}")
        ratio = self.period_s / self.plant_dt_s
        if ratio < 1 - 1e-9 or abs(ratio - round(ratio)) > 1e-9:
            raise ValueError(f"SimSettings.plant_dt_s must divide period_s={self.period_s!r} "
                             f"a whole number of times, got {self.plant_dt_s!r}")
        if self.steps is not None and (isinstance(self.steps, bool) or not isinstance(self.steps, int)
                                       or self.steps < 1):
            raise ValueError(f"SimSettings.steps must be an int >= 1 or None, got {self.steps!r}")

    @property
    def period_us(self) -> int:
        return int(round(self.period_s * 1e6))

    def n_steps(self, scenario: Scenario) -> int:
        """Periods to simulate: ``steps`` or round(duration / period_s) (at least 1)."""
        if self.steps is not None:
            return self.steps
        duration = scenario.duration_s if self.duration_s is None else self.duration_s
        return max(1, int(round(duration / self.period_s)))


@dataclass
class SimCounters:
    """What the simulator did and rejected.

    ``rejected`` counts by reason: ``stale`` (lockstep: time_usec is not the
    current sim time; ignored), ``non_finite`` and ``out_of_range`` (armed
    controls[0..3] NaN/inf or |c| > 1; previous torque kept).  ``rest_states``: real time, state 0
    re-published while at rest (clock held until the first armed command); ``commands_disarmed``
    includes the disarmed commands ignored at rest; ``plan_*`` reasons: an invalid MINMPC_ROTOR_PLAN
    (its stage count, a non-finite or out-of-range control; the held command stays).
    """

    steps: int = 0
    commands_applied: int = 0
    commands_disarmed: int = 0
    rejected: collections.Counter = dataclasses.field(default_factory=collections.Counter)
    flag_mismatch: int = 0
    other_messages: int = 0
    states_published: int = 0
    resends: int = 0
    heartbeats_sent: int = 0
    failsafe_entries: int = 0
    late_ticks: int = 0
    plans: int = 0  # real time: MINMPC_ROTOR_PLANs accepted
    plan_periods: int = 0  # real time: periods flown on a plan's stage (no newer command had come)
    rest_states: int = 0

    def as_dict(self) -> dict[str, object]:
        d = dataclasses.asdict(self)
        d["rejected"] = dict(self.rejected)
        return d


@dataclass(frozen=True)
class CommandDecision:
    """What :meth:`Simulator.accept_command` made of one HIL_ACTUATOR_CONTROLS.

    ``matched``: the command is for the current sim time (always True in real
    time); ``tau_nm``: torque to apply (4,), or None if rejected (keep the previous one);
    ``reason``: rejection reason (``stale``, ``non_finite``, ``out_of_range``) or ``""``.
    """

    matched: bool
    tau_nm: np.ndarray | None
    reason: str = ""


@dataclass(frozen=True)
class StepResult:
    """State after one :meth:`Simulator.step_once`: step k, sim time (µs), ξ (16,), torque applied, collision."""

    step: int
    time_usec: int
    state: np.ndarray
    tau_nm: np.ndarray
    collision: CollisionCheck


def encode_odometry(mav: mavlink.MAVLink, time_usec: int, xi: np.ndarray) -> mavlink.MAVLink_odometry_message:
    """ODOMETRY for state ξ (ENU/FLU) at ``time_usec``: LOCAL_NED pose, BODY_FRD velocity and rates."""
    s = state_to_ned(xi)
    x, y, z = s.pos_ned_m
    vx, vy, vz = s.vel_frd_mps
    p, q, r = s.rate_frd_radps
    return mav.odometry_encode(
        time_usec, mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD, x, y, z, list(s.q_ned_frd),
        vx, vy, vz, p, q, r, NAN21, NAN21, reset_counter=0,
        estimator_type=mavlink.MAV_ESTIMATOR_TYPE_NAIVE, quality=100)


def encode_state_messages(mav: mavlink.MAVLink, time_usec: int, step: int, xi: np.ndarray, tau_nm: np.ndarray,
                          sim_state: int | None) -> list[mavlink.MAVLink_message]:
    """ODOMETRY, MINMPC_ROTOR_SPEED and (unless ``sim_state`` is None) MINMPC_SIM_STATUS, in send order."""
    om = xi[StateIndex.OMEGA]
    msgs: list[mavlink.MAVLink_message] = [
        encode_odometry(mav, time_usec, xi),
        mav.minmpc_rotor_speed_encode(time_usec, [float(w) for w in om], [float(t) for t in tau_nm]),
    ]
    if sim_state is not None:
        msgs.append(mav.minmpc_sim_status_encode(time_usec, step, sim_state))
    return msgs


class Simulator:
    """World + plant + link.  ``open()`` binds (optional), ``run()`` runs to an outcome and closes.

    The socket-free core is :meth:`accept_command` (validate a HIL_ACTUATOR_CONTROLS)
    and :meth:`step_once` (advance one period under a torque); tests drive both directly.
    """

    def __init__(self, scenario: Scenario, settings: SimSettings | None = None,
                 model: QuadrotorModel | None = None) -> None:
        self.scenario = scenario
        self.settings = settings or SimSettings()
        self.model = scenario.model(model)
        p = self.model.params
        self.tau_max_nm = p.tau_max_nm
        self.tau_hover_nm = np.full(NU, p.tau_hover_nm)
        self._hold = (HoldFailsafe(p, self.settings.period_s) if self.settings.failsafe is FailsafeMode.HOLD
                      else None)
        self.plant = QuadrotorPlant(self.model, hover_state(p, np.asarray(scenario.start_pos_m, float)),
                                    period_s=self.settings.period_s, plant_dt_s=self.settings.plant_dt_s)
        self.n_steps = self.settings.n_steps(scenario)
        self.step = 0
        self.last_tau_nm = self.tau_hover_nm.copy()
        self.last_collision: CollisionCheck = scenario.world.check(self.plant.state[StateIndex.POS])
        self.counters = SimCounters()
        self.link: MavlinkUdp | None = None
        self.outcome: SimOutcome | None = None
        self.sim_state = mavlink.MINMPC_SIM_STATE_WAITING
        self._stop = threading.Event()
        self._stop_reason = ""
        self._warned: set[str] = set()
        self._next_heartbeat = 0.0
        self._had_command = False

    # ------------------------------------------------------------------ core (no sockets)

    @property
    def time_usec(self) -> int:
        """Current sim time, µs (step · period)."""
        return self.step * self.settings.period_us

    @property
    def state(self) -> np.ndarray:
        return self.plant.state

    def _warn_once(self, key: str, message: str, *args: object) -> None:
        if key in self._warned:
            log.debug(message, *args)
        else:
            self._warned.add(key)
            log.warning(message + " (further ones at DEBUG level)", *args)

    def accept_command(self, msg: mavlink.MAVLink_hil_actuator_controls_message,
                       expected_time_usec: int | None = None) -> CommandDecision:
        """Validate a rotor command and count the verdict.

        ``expected_time_usec``: lockstep's current sim time (None in real time: any time is taken).
        Disarmed -> zero torque; armed -> ``controls[0..3] * τ_max`` if all finite and |c| <= 1.
        """
        if expected_time_usec is not None and int(msg.time_usec) != expected_time_usec:
            self.counters.rejected["stale"] += 1
            log.debug("stale command for t=%d us ignored (sim time %d us)", msg.time_usec, expected_time_usec)
            return CommandDecision(False, None, "stale")
        want_lockstep = expected_time_usec is not None
        if bool(int(msg.flags) & LOCKSTEP_FLAG) != want_lockstep:
            self.counters.flag_mismatch += 1
            self._warn_once("flags", "HIL_ACTUATOR_CONTROLS flags=%d: the LOCKSTEP bit says the peer is %s, "
                            "this simulator is %s", msg.flags, "in lockstep" if not want_lockstep else "in real time",
                            "lockstep" if want_lockstep else "real time")
        if not int(msg.mode) & ARMED:
            self.counters.commands_disarmed += 1
            self.counters.commands_applied += 1
            return CommandDecision(True, np.zeros(NU))
        c = np.asarray(list(msg.controls)[:NU], float)
        if not np.all(np.isfinite(c)):
            reason = "non_finite"
        elif np.any(np.abs(c) > 1.0):
            reason = "out_of_range"
        else:
            self.counters.commands_applied += 1
            return CommandDecision(True, c * self.tau_max_nm)
        self.counters.rejected[reason] += 1
        self._warn_once(reason, "rejected rotor command at t=%d us (%s): controls[0..3]=%s; keeping the previous "
                        "torque", msg.time_usec, reason, c.tolist())
        return CommandDecision(True, None, reason)

    def step_once(self, tau_nm: np.ndarray | None) -> StepResult:
        """Integrate one period holding ``tau_nm`` (4,) N·m (None: the last applied torque); check collision."""
        tau = self.last_tau_nm if tau_nm is None else np.asarray(tau_nm, float)
        self.plant.advance(tau)
        self.last_tau_nm = np.array(tau, float)
        self.step += 1
        self.counters.steps = self.step
        xi = self.plant.state
        self.last_collision = self.scenario.world.check(xi[StateIndex.POS])
        return StepResult(self.step, self.time_usec, xi, self.last_tau_nm.copy(), self.last_collision)

    def state_messages(self, sim_state: int | None) -> list[mavlink.MAVLink_message]:
        """The messages that publish the current state (see :func:`encode_state_messages`)."""
        mav = self.link.mav if self.link is not None else mavlink.MAVLink(None, SIM_SYSTEM_ID, SIM_COMPONENT_ID)
        return encode_state_messages(mav, self.time_usec, self.step, self.plant.state, self.last_tau_nm, sim_state)

    # ------------------------------------------------------------------ link

    def open(self) -> int:
        """Bind the link (idempotent); returns the bound port.  Raises LinkError/OSError."""
        if self.link is None:
            self.link = MavlinkUdp(self.settings.link, source_system=SIM_SYSTEM_ID,
                                   source_component=SIM_COMPONENT_ID, peer_mode="sticky")
            s = self.settings
            log.info("listening on udpin:%s:%d (sysid %d, compid %d): scenario %r, %s, %d steps of %g ms "
                     "(plant dt %g ms), start %s m ENU", self.link.url.host, self.link.local_port, SIM_SYSTEM_ID,
                     SIM_COMPONENT_ID, self.scenario.name, "lockstep" if s.lockstep else "real time",
                     self.n_steps, s.period_s * 1e3, s.plant_dt_s * 1e3, list(self.scenario.start_pos_m))
        return self.link.local_port

    @property
    def port(self) -> int:
        if self.link is None:
            raise RuntimeError("Simulator.port: call open() first")
        return self.link.local_port

    def close(self) -> None:
        if self.link is not None:
            self.link.close()

    def request_stop(self, reason: str = "stop requested") -> None:
        """Ask :meth:`run` to return INTERRUPTED (thread- and signal-safe)."""
        self._stop_reason = reason
        self._stop.set()

    def _send(self, msgs: list[mavlink.MAVLink_message]) -> None:
        assert self.link is not None
        with self.link.batch():  # one datagram per instant
            for m in msgs:
                self.link.send(m)

    def _publish(self) -> None:
        self._send(self.state_messages(self.sim_state))
        self.counters.states_published += 1

    def _heartbeat(self, now: float) -> None:
        assert self.link is not None
        if self.link.peer is None or now < self._next_heartbeat:
            return
        self._next_heartbeat = now + self.settings.heartbeat_period_s
        status = mavlink.MAV_STATE_ACTIVE if self._had_command else mavlink.MAV_STATE_STANDBY
        self._send([self.link.mav.heartbeat_encode(mavlink.MAV_TYPE_GENERIC, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                                   status),
                    self.link.mav.minmpc_sim_status_encode(self.time_usec, self.step, self.sim_state)])
        self.counters.heartbeats_sent += 1

    def _terminal(self, sim_state: int) -> None:
        """Send the terminal SIM_STATUS ``TERMINAL_REPEATS`` times, ``TERMINAL_SPACING_S`` apart."""
        assert self.link is not None
        self.sim_state = sim_state
        for i in range(TERMINAL_REPEATS):
            if i:
                time.sleep(TERMINAL_SPACING_S)
            self._send([self.link.mav.minmpc_sim_status_encode(self.time_usec, self.step, sim_state)])

    def _finish_if_done(self) -> SimOutcome | None:
        """After publishing-worthy progress: handle collision / end of run (sends the state itself)."""
        assert self.link is not None
        col = self.last_collision
        if col.collided:
            self._send(self.state_messages(None))
            self.counters.states_published += 1
            x, y, z = state_to_ned(self.plant.state).pos_ned_m
            self._send([self.link.mav.minmpc_collision_encode(self.time_usec, col.obstacle_index, col.clearance_m,
                                                              x, y, z)])
            self._terminal(mavlink.MINMPC_SIM_STATE_COLLIDED)
            what = "the arena" if col.obstacle_index == -1 else f"obstacle {col.obstacle_index}"
            log.warning("collision with %s at step %d (t = %.3f s): clearance %.3f m, position %s m ENU",
                        what, self.step, self.time_usec * 1e-6, col.clearance_m,
                        np.round(self.plant.state[StateIndex.POS], 3).tolist())
            return SimOutcome.COLLIDED
        if self.step >= self.n_steps:
            # The state at t = duration is not published: no command is wanted for
            # it, and an in-process run of n steps records states 0..n-1 too.
            self._terminal(mavlink.MINMPC_SIM_STATE_FINISHED)
            log.info("finished: %d steps, sim time %.3f s", self.step, self.time_usec * 1e-6)
            return SimOutcome.FINISHED
        return None

    def _wait_peer(self) -> SimOutcome | mavlink.MAVLink_message | None:
        """Wait for the first valid frame; returns it, or an outcome (TIMEOUT / INTERRUPTED)."""
        assert self.link is not None
        t0 = time.monotonic()
        while True:
            if self._stop.is_set():
                return SimOutcome.INTERRUPTED
            left = t0 + self.settings.start_timeout_s - time.monotonic()
            if left <= 0:
                log.error("no MAVLink frame from a peer on port %d within %g s (--start-timeout-s); is the "
                          "service running with its link pointed at this port? exiting with code %d",
                          self.link.local_port, self.settings.start_timeout_s, EXIT_TIMEOUT)
                return SimOutcome.TIMEOUT
            msg = self.link.recv(min(left, POLL_S))
            if self.link.peer is not None:
                log.info("peer %s:%d", *self.link.peer)
                return msg

    # ------------------------------------------------------------------ loops

    def run(self) -> SimOutcome:
        """Run to an outcome (FINISHED, COLLIDED, TIMEOUT, INTERRUPTED); closes the link."""
        try:
            self.open()
            outcome = self._run_lockstep() if self.settings.lockstep else self._run_realtime()
        finally:
            self.close()
        if outcome is SimOutcome.INTERRUPTED:
            log.info("stopped (%s) at step %d (t = %.3f s); socket closed", self._stop_reason or "stop requested",
                     self.step, self.time_usec * 1e-6)
        assert self.link is not None
        lc = self.link.counters
        log.info("outcome %s (exit %d); counters %s; link frames ok %d, bad frames %d; link counters %s",
                 outcome.value, outcome.exit_code, self.counters.as_dict(), lc.frames_ok, lc.bad_frames,
                 json.dumps({"frames_ok": lc.frames_ok, "bad_frames": lc.bad_frames, "datagrams": lc.datagrams,
                             "rejected": dict(lc.rejected)}, sort_keys=True))
        self.outcome = outcome
        return outcome

    def _handle_other(self, msg: mavlink.MAVLink_message) -> None:
        if msg.get_type() != "HEARTBEAT":
            self.counters.other_messages += 1

    def _run_lockstep(self) -> SimOutcome:
        assert self.link is not None
        first = self._wait_peer()
        if isinstance(first, SimOutcome):
            return first
        s = self.settings
        now = time.monotonic()
        self._heartbeat(now)
        self._publish()
        done = self._finish_if_done()  # a start inside an obstacle
        if done is not None:
            return done
        last_pub = last_accept = now
        pending = [first] if first is not None else []
        while True:
            if self._stop.is_set():
                return SimOutcome.INTERRUPTED
            now = time.monotonic()
            self._heartbeat(now)
            if now - last_accept > s.lockstep_timeout_s:
                log.error("lockstep: no HIL_ACTUATOR_CONTROLS for t=%d us (step %d) within %g s "
                          "(--lockstep-timeout-s); the controller stopped answering. exiting with code %d",
                          self.time_usec, self.step, s.lockstep_timeout_s, EXIT_TIMEOUT)
                return SimOutcome.TIMEOUT
            if now - last_pub >= s.resend_s:
                self._publish()
                self.counters.resends += 1
                last_pub = now
                log.debug("re-published state for t=%d us", self.time_usec)
            if pending:
                msg = pending.pop()
            else:
                wait = min(POLL_S, last_pub + s.resend_s - now, last_accept + s.lockstep_timeout_s - now)
                msg = self.link.recv(max(wait, 0.0))
            if msg is None:
                continue
            if msg.get_type() != "HIL_ACTUATOR_CONTROLS":
                self._handle_other(msg)
                continue
            decision = self.accept_command(msg, self.time_usec)
            if not decision.matched:
                continue
            self._had_command = True
            self.sim_state = mavlink.MINMPC_SIM_STATE_RUNNING
            self.step_once(decision.tau_nm)
            last_accept = time.monotonic()
            done = self._finish_if_done()
            if done is not None:
                return done
            self._publish()
            last_pub = last_accept

    def _run_realtime(self) -> SimOutcome:
        assert self.link is not None
        first = self._wait_peer()
        if isinstance(first, SimOutcome):
            return first
        s = self.settings
        t0 = time.monotonic()
        self._heartbeat(t0)
        self._publish()
        done = self._finish_if_done()
        if done is not None:
            return done
        # The clock is held (the vehicle rests at its start, state 0 re-published every period) until
        # the first armed command: a service that is not yet armed, or not yet started, must find the
        # vehicle where the scenario starts it, at t = 0 with the reference, not falling in FAILSAFE.
        clk = _RealtimeClock(t0=t0, rest_since=t0, next_rest_pub=t0 + s.period_s, held=self.tau_hover_nm.copy(),
                             last_cmd_us=0)
        pending = [first] if first is not None else []
        while True:
            got = self._realtime_receive(clk, pending)
            if isinstance(got, SimOutcome):
                return got
            tick, now = got
            if clk.resting:
                # Nothing is integrated: the state stays the start state, its time stays 0.
                clk.next_rest_pub += s.period_s
                if clk.next_rest_pub <= now:  # fell behind: no burst of identical states
                    clk.next_rest_pub = now + s.period_s
                self.counters.rest_states += 1
                self._publish()
                continue
            if now - tick > s.period_s:
                self.counters.late_ticks += 1
            self.step_once(self._realtime_torque(clk))
            done = self._finish_if_done()
            if done is not None:
                return done
            self._publish()

    def _realtime_receive(self, clk: "_RealtimeClock", pending: list) -> tuple[float, float] | SimOutcome:
        """Handle what arrives until the next tick (the next rest publication while resting, else the end
        of the current period); returns (that tick, now), or INTERRUPTED."""
        s = self.settings
        assert self.link is not None
        while True:
            # (recomputed each pass: the first armed command starts the clock inside this loop)
            tick = clk.next_rest_pub if clk.resting else clk.t0 + (self.step + 1) * s.period_s
            if self._stop.is_set():
                return SimOutcome.INTERRUPTED
            now = time.monotonic()
            self._heartbeat(now)
            if pending:
                msg = pending.pop()
            elif now >= tick:
                return tick, now
            else:
                msg = self.link.recv(min(tick - now, POLL_S))
            if msg is None:
                continue
            if msg.get_type() == "MINMPC_ROTOR_PLAN":
                self._accept_plan(msg, clk)
                continue
            if msg.get_type() != "HIL_ACTUATOR_CONTROLS":
                self._handle_other(msg)
                continue
            if clk.resting and not int(msg.mode) & ARMED:
                # disarmed on the ground: the rotors stay off and the vehicle rests (not applied)
                self.counters.commands_disarmed += 1
                continue
            decision = self.accept_command(msg, None)
            if decision.tau_nm is None:
                continue  # rejected (counted): the previous torque, or the rest, is kept
            if clk.resting:
                clk.resting = False
                clk.t0 = time.monotonic()  # sim time 0 is now: this command was computed from state 0
                log.info("real time: first armed command after %.3f s at rest (%d disarmed commands "
                         "ignored meanwhile): the clock starts, t = 0 is now", clk.t0 - clk.rest_since,
                         self.counters.commands_disarmed)
            self._hold_command(clk, decision.tau_nm)

    def _hold_command(self, clk: "_RealtimeClock", tau_nm: np.ndarray) -> None:
        """Real time: a valid command (4,) N·m is the one held from this period on; it supersedes any plan."""
        clk.held = tau_nm
        clk.plan = None  # (a plan belongs to the command before it)
        clk.last_cmd_us = self.time_usec  # (sim time: the vehicle's own clock decides its failsafe)
        self._had_command = True

    def plan_stages(self, msg: mavlink.MAVLink_minmpc_rotor_plan_message) -> np.ndarray | None:
        """A MINMPC_ROTOR_PLAN's stages as torques (S, 4) N·m, or None if invalid (counted, logged once)."""
        n = int(msg.stages)
        c = np.asarray(list(msg.controls), float)
        if not 1 <= n <= c.size // NU:
            reason = "plan_stages"
        elif not np.all(np.isfinite(c[: n * NU])):
            reason = "plan_non_finite"
        elif np.any(np.abs(c[: n * NU]) > 1.0):
            reason = "plan_out_of_range"
        else:
            return c[: n * NU].reshape(n, NU) * self.tau_max_nm
        self.counters.rejected[reason] += 1
        self._warn_once(reason, "rejected rotor plan at t=%d us (%s, %d stages); the held command stays",
                        msg.time_usec, reason, n)
        return None

    def _accept_plan(self, msg: mavlink.MAVLink_minmpc_rotor_plan_message, clk: "_RealtimeClock") -> None:
        """Real time: the held command's next stages (MINMPC_ROTOR_PLAN), flown if no newer command comes."""
        if clk.resting or not self._had_command:
            self.counters.other_messages += 1  # (no command to continue yet)
            return
        stages = self.plan_stages(msg)
        if stages is not None:
            clk.plan = (int(msg.time_usec), stages)
            self.counters.plans += 1

    def _realtime_torque(self, clk: "_RealtimeClock") -> np.ndarray:
        """The torque of this period: the last valid command (zero-order hold), or its plan's stage for the
        period (MINMPC_ROTOR_PLAN; its last stage held after it); in FAILSAFE, once no valid command came for
        ``command_timeout_s``, the failsafe's (``SimSettings.failsafe``)."""
        s = self.settings
        quiet_s = (self.time_usec - clk.last_cmd_us) * 1e-6  # of sim time, as the states the service sees
        stage: np.ndarray | None = None
        if clk.plan is not None:
            start_us, stages = clk.plan
            j = (self.time_usec - start_us) // s.period_us
            stage = stages[min(j, len(stages) - 1)] if j >= 0 else None  # (its last stage held after it)
        if quiet_s > s.command_timeout_s:
            if not clk.failsafe:
                clk.failsafe = True
                self.counters.failsafe_entries += 1
                what = ("level hold (attitude level, velocity damped)" if self._hold is not None
                        else f"holding hover torque {self.tau_hover_nm[0]:.4f} N·m")
                log.warning("real time: no valid rotor command for %.3f s (--command-timeout-s %g) at t=%.3f s: "
                            "FAILSAFE, %s", quiet_s, s.command_timeout_s, self.time_usec * 1e-6, what)
            self.sim_state = mavlink.MINMPC_SIM_STATE_FAILSAFE
            return self.tau_hover_nm if self._hold is None else self._hold.torque_nm(self.plant.state)
        if clk.failsafe:
            clk.failsafe = False
            log.info("real time: commands resumed at t=%.3f s, leaving FAILSAFE", self.time_usec * 1e-6)
        self.sim_state = mavlink.MINMPC_SIM_STATE_RUNNING
        if stage is not None:  # no newer command this period: the plan's stage for it
            self.counters.plan_periods += 1
            return stage
        return clk.held


@dataclass
class _RealtimeClock:
    """The real-time loop's state: resting (clock held at t = 0) until the first armed command, the wall time
    of sim time 0 (``t0``), the next rest publication, the held command and the sim time it came at, FAILSAFE."""

    t0: float
    rest_since: float
    next_rest_pub: float
    held: np.ndarray
    last_cmd_us: int
    resting: bool = True
    failsafe: bool = False
    plan: tuple[int, np.ndarray] | None = None  # the held command's MINMPC_ROTOR_PLAN: (stage 1's µs, (S, 4) N·m)


# ---------------------------------------------------------------------- command line


def build_parser(prog: str = "minmpc sim") -> argparse.ArgumentParser:
    """Parser of ``minmpc sim`` (and ``python -m minmpc.sim.simproc``)."""
    d = SimSettings()
    parser = argparse.ArgumentParser(
        prog=prog,
        description="Quadrotor simulator process: the scenario's world and plant behind a MAVLink 2 udpin link "
                    f"(sysid {SIM_SYSTEM_ID}, compid {SIM_COMPONENT_ID}).  Receives HIL_ACTUATOR_CONTROLS "
                    "(controls[0..3] = rotor torque / 0.1285 N·m; mode bit 128 = armed, disarmed = zero torque, "
                    "rotors spin down; time_usec = sim time of the state the command was computed from), sends "
                    "ODOMETRY (LOCAL_NED pose, BODY_FRD velocity and rates), MINMPC_ROTOR_SPEED and "
                    "MINMPC_SIM_STATUS after every step, MINMPC_COLLISION on a collision, HEARTBEAT at 1 Hz.",
        epilog=exit_codes_epilog(
            EXIT_OK, EXIT_BAD_INPUT, EXIT_COLLIDED, EXIT_TIMEOUT,
            say={EXIT_OK: "finished or stopped by SIGINT/SIGTERM",
                 EXIT_BAD_INPUT: "bad input (scenario, option, link, port in use), one line on stderr",
                 EXIT_TIMEOUT: "timeout (no peer, or no lockstep command)"},
            extra="Real time: at rest (clock held at t = 0) until the first armed command; FAILSAFE (no valid "
                  "command for --command-timeout-s after that) flies --failsafe."))
    add_scenario_arguments(parser)
    parser.add_argument("--link", required=True, metavar="udpin:127.0.0.1:PORT",
                        help="where to listen (loopback only; PORT 0 = ephemeral, logged at start)")
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--lockstep", dest="lockstep", action="store_true", default=True,
                      help="the simulator owns sim time: one step per matching command (default)")
    mode.add_argument("--realtime", dest="lockstep", action="store_false",
                      help="integrate at wall-clock rate with a zero-order hold of the last command; until "
                           "the first armed command the clock is held at t = 0 and the vehicle rests at its "
                           "start (state 0, zero velocity, re-published every period; disarmed commands "
                           "ignored), like PX4's SITL vehicle on the ground until armed")
    parser.add_argument("--period-s", type=float, default=d.period_s,
                        help=f"controller period Δt, s; a whole number of µs (default {d.period_s:g})")
    parser.add_argument("--plant-dt-s", type=float, default=d.plant_dt_s,
                        help=f"plant RK4 sub-step, s; must divide --period-s (default {d.plant_dt_s:g})")
    parser.add_argument("--duration-s", type=float, default=None,
                        help="simulated time, s (default: the scenario's duration_s)")
    parser.add_argument("--steps", type=int, default=None,
                        help="number of periods, >= 1; overrides --duration-s (default round(duration / period))")
    parser.add_argument("--resend-s", type=float, default=d.resend_s,
                        help=f"lockstep: re-publish the state after this long without its command, s "
                             f"(default {d.resend_s:g})")
    parser.add_argument("--lockstep-timeout-s", type=float, default=d.lockstep_timeout_s,
                        help=f"lockstep: exit {EXIT_TIMEOUT} after this long without the awaited command, s "
                             f"(default {d.lockstep_timeout_s:g})")
    parser.add_argument("--command-timeout-s", type=float, default=d.command_timeout_s,
                        help=f"real time: FAILSAFE after this long without a valid command, s, counted from "
                             f"the first armed command (default {d.command_timeout_s:g})")
    parser.add_argument("--failsafe", choices=FAILSAFE_MODES, default=d.failsafe.value,
                        help="real time: what the vehicle flies in FAILSAFE: 'hold' levels it and damps its "
                             "velocity, as a flight controller's Hold mode; 'hover-torque' holds every rotor at "
                             "hover torque, the attitude unstabilized (default %(default)s)")
    parser.add_argument("--start-timeout-s", type=float, default=d.start_timeout_s,
                        help=f"exit {EXIT_TIMEOUT} if no frame from a peer arrives within this time, s "
                             f"(default {d.start_timeout_s:g})")
    add_rotor_factor_option(parser)
    add_common_options(parser, base=logging.INFO)
    return parser


def main(argv: list[str] | None = None) -> int:
    """``minmpc sim``: returns the exit code (see module docstring); bad input is one plain line on stderr
    (``minmpc sim: ...``), as every command's, not a log line."""
    parser = build_parser()
    args = parser.parse_args(argv)
    scenario_argument(parser, args)
    configure_logging(args, base=logging.INFO)
    try:
        scenario = open_scenario(args.scenario, args.rotor_factor)
        settings = SimSettings(link=args.link, lockstep=args.lockstep, period_s=args.period_s,
                               plant_dt_s=args.plant_dt_s, duration_s=args.duration_s, steps=args.steps,
                               resend_s=args.resend_s, lockstep_timeout_s=args.lockstep_timeout_s,
                               command_timeout_s=args.command_timeout_s, start_timeout_s=args.start_timeout_s,
                               failsafe=FailsafeMode(args.failsafe))
        sim = Simulator(scenario, settings)
    except (ScenarioError, ValueError) as exc:
        print(f"minmpc sim: {in_option_terms(parser, str(exc))}", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        sim.open()
    except (LinkError, OSError) as exc:
        print(f"minmpc sim: --link {args.link}: cannot open it ({exc})", file=sys.stderr)
        return EXIT_BAD_INPUT

    previous: dict[int, object] = {}
    if threading.current_thread() is threading.main_thread():
        def _on_signal(signum: int, frame: FrameType | None) -> None:
            sim.request_stop(signal.Signals(signum).name)

        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, _on_signal)
        settle_heap()  # a process of its own: a full collection would stall a real-time step (minmpc.heap)
    try:
        outcome = sim.run()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)  # type: ignore[arg-type]
    return outcome.exit_code


if __name__ == "__main__":
    sys.exit(main())
