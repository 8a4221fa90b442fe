"""``minmpc service`` — the mixed-initiative controller daemon.

Two MAVLink 2 endpoints (UDP, 127.0.0.1 by default):

* the **ground-station link** (``--gcs``, default ``udpin:127.0.0.1:14550``, the
  port QGroundControl and MAVProxy use): the service is a vehicle there —
  HEARTBEAT, commands, parameters, TIMESYNC, telemetry streams — and takes
  pilot input as MANUAL_CONTROL or RC_CHANNELS_OVERRIDE (:mod:`service.gcs`);
* the **simulator link** (``--sim``, default ``udpout:127.0.0.1:14560``): ODOMETRY
  and MINMPC_ROTOR_SPEED in, HIL_ACTUATOR_CONTROLS out (:mod:`sim.simproc`).

Every controller period the loop runs the shared :class:`~minmpc.service.mistep.MiStep`:
preparation (and the PH blender) *before* the newest state arrives, feedback
when it does, then the command goes out.  A command is only ever computed from
a state that just arrived; if the state is older than one period when the
command leaves (real time), the command is still sent but flagged
``stale_state`` in telemetry and counted.

With ``--lockstep-pilot`` the service waits, after publishing the state of
step k on the ground-station link, for the pilot's MANUAL_CONTROL before the
feedback phase: this is how a SITL scenario run keeps the pilot process in
step with simulated time (see docs/sitl.md).

Links lost and recovered (:mod:`minmpc.service.linkloss`, docs/sitl.md "Link loss"):

* **pilot input** older than COM_RC_LOSS_T (wall clock in real time, sim time
  in lockstep; none yet counts as lost) while armed: λ held at
  ``LAMBDA_LOSS`` = 1e-6 and hover-neutral sticks for νʳ — the automatic
  controller tracks the reference alone; STATUSTEXT WARNING ``minmpc: pilot
  input lost, automatic control`` once.  When input returns (STATUSTEXT INFO)
  the sticks are used at once and λ comes back through a first-order filter
  (τ = 2 s, at most +0.0075 per step) up to the blender's λ;
* **arming with live sticks** (a ground station's arm command while its joystick
  streams) and any controller start mid-flight (a restarted service, the
  simulator link back) hand λ to the pilot through the same filter, from the
  blender's λ_initial (0.5) once its initial hold is over; only the scenario's
  own start (``--arm``, first state at t = 0) keeps the paper's protocol
  (λ_initial held, then the PH index), so that lockstep runs stay equal to
  in-process ones;
* **simulator link** (real time only): a state arriving more than
  ``--sim-stale-s`` (0.1 s) later than the simulator's clock says is stale and
  dropped — nothing is computed or sent from it; no fresh state for that long
  marks the link lost (HEARTBEAT MAV_STATE_CRITICAL, SYS_STATUS control and
  motor health clear, STATUSTEXT CRITICAL ``minmpc: simulator link lost``
  once).  The next fresh state restores it and the controller restarts from
  that state (as on arming), never from the iterate prepared before the gap.
  The newest state is flown: one passed over because a newer one was already
  waiting (a step slower than Δt) is counted in ``skipped_states``.

Counters (rejected input by reason, bad frames of both links, link-loss
events, stale and skipped states, stale commands, solver failures, overruns and
the latest late stage flown) go to the
Zenoh topic ``health`` at 1 Hz of the wall clock and at every link-loss
transition.

Telemetry goes to Zenoh (:mod:`service.telemetry`) and, with ``--out DIR``, to
the same MCAP step log and summary.json as an in-process run.  Both are written
by the service's recorder, a process of its own fed over a pipe
(:mod:`service.recorder`): the loop only hands each step over.  With ``--out DIR``
the service also writes, at start-up, ``DIR/service-ports.json``
(``{"gcs": port, "sim_local": port}``: the bound ground-station port and the
local, ephemeral port of the simulator link) and, at exit,
``DIR/service-counters.json``: ``{"gcs": GroundStationLink.counters(),
"sim_link": {"frames_ok", "bad_frames", "datagrams", "rejected": {reason: n}},
"health": the final health payload, "recorder": {"steps_sent", "steps_dropped", "lost"}}``
(``recorder`` when the recorder runs as a process, :mod:`service.recorder`).  The simulator link only reads datagrams
from the simulator's address (others: ``other_peer``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import select
import signal
import sys
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from minmpc import __version__
from minmpc.cliconv import (EXIT_BAD_INPUT, EXIT_COLLIDED, EXIT_OK, EXIT_RUN_FAILED, add_common_options,
                            add_scenario_arguments, configure_logging, delay_ms, exit_codes_epilog,
                            in_option_terms, scenario_argument)
from minmpc.heap import settle_heap
from minmpc.model import QuadrotorModel, hover_state
from minmpc.pilot import StickMapping
from minmpc.proto import mavlink_minmpc as mav
from minmpc.proto.framepack import frame_encoder
from minmpc.proto.frames import NedState, ned_to_state
from minmpc.proto.link import MavlinkUdp
from minmpc.proto.manual import neutral_sticks
from minmpc.service.blender import PhBlender
from minmpc.service.controller import MiSettings, MixedInitiativeController
from minmpc.service.gcs import (POLL_BUDGET_S, PILOT_STATE_STREAMS, ArmEvent, GroundStationLink, ManualInputEvent,
                                ParamChangedEvent)
from minmpc.service.latency import SentCommand, TorqueSegment, effective_latency_s, held_torques
from minmpc.service.linkloss import SIM_STALE_S, PilotAuthority, SimLinkWatch
from minmpc.service.mistep import BlendMode, MiStep
from minmpc.service.params import BLENDER_PARAMS, ParamTable
from minmpc.service.recorder import (OVERHEAD_PARTS, READY_TIMEOUT_S, Recorder, RecorderError, RecorderProcess,
                                     RecorderSettings, StepExtras, open_recorder)
from minmpc.service.signing import load_signing_key
from minmpc.service.takeover import TakeoverSettings, TorqueTakeover
from minmpc.sim.scenario import (Scenario, ScenarioError, add_rotor_factor_option, add_safety_mode_option,
                                 open_scenario)
from minmpc.summary import StepRecord, blend_fields, solver_payload

log = logging.getLogger("minmpc.service")

EXIT_FAILED = EXIT_RUN_FAILED
_COMMAND = frame_encoder(mav.MAVLink_hil_actuator_controls_message)
_UNUSED_CONTROLS = (0.0,) * 12  # HIL_ACTUATOR_CONTROLS.controls[4:16]: four rotors only



@dataclass(frozen=True)
class _StepTimes:
    """A step's clocks, for its overhead: wall start (perf_counter s), thread CPU at the start and of the RTI's
    own work, the wait for a lockstep pilot, the preparations so far (s)."""

    t_busy: float
    cpu_busy: float
    cpu_rti: float
    wait_s: float
    prep_s: float


@dataclass(frozen=True)
class ServiceSettings:
    """How the daemon runs (see ``minmpc service --help`` for units and defaults)."""

    gcs_url: str = "udpin:127.0.0.1:14550"
    sim_url: str = "udpout:127.0.0.1:14560"
    vehicle: str = "quad1"
    sysid: int = 1
    lockstep_pilot: bool = False
    pilot_timeout_s: float = 5.0
    pilot_resend_s: float = 1.0  # lockstep: state sent to the pilot again after this long without its input
    exit_with_sim: bool = False
    arm_on_start: bool = False
    out_dir: Path | None = None
    zenoh: bool = True
    zenoh_config: Path | None = None
    zenoh_listen: str | None = None
    zenoh_connect: tuple[str, ...] | None = None
    zenoh_allow_remote: bool = False
    zenoh_allow_multicast: bool = False
    sim_timeout_s: float = 30.0
    sim_stale_s: float = SIM_STALE_S  # real time: later states are stale, no fresh one for this long = link lost
    takeover: TakeoverSettings | None = TakeoverSettings()  # slew limit taking over a flight in progress; None: off
    signing_key_file: Path | None = None  # MAVLink 2 signing on the GCS link (service/signing.py); the path only
    recorder_in_process: bool = False  # the recorder's work in the loop's own process (tests stepping the loop)
    inject_solver_delay_s: float = 0.0  # fault injection: every RTI feedback this much slower (OcpSettings)
    latency_compensation: bool = False  # real time: solve a slow step from the predicted state, send its plan

    def __post_init__(self) -> None:
        if not (1 <= self.sysid <= 255):
            raise ValueError(f"ServiceSettings.sysid must be 1..255, got {self.sysid}")
        if not (self.pilot_timeout_s > 0):
            raise ValueError("ServiceSettings.pilot_timeout_s must be positive")
        if not (math.isfinite(self.pilot_resend_s) and self.pilot_resend_s > 0):
            raise ValueError("ServiceSettings.pilot_resend_s must be positive")
        if not (self.sim_timeout_s > 0):
            raise ValueError("ServiceSettings.sim_timeout_s must be positive")
        if not (math.isfinite(self.sim_stale_s) and self.sim_stale_s > 0):
            raise ValueError("ServiceSettings.sim_stale_s must be positive")


PLAN_STAGES = 4
"""Stages a MINMPC_ROTOR_PLAN carries (its 16 controls = 4 stages × 4 rotors)."""


class _StateAssembler:
    """Pairs ODOMETRY and MINMPC_ROTOR_SPEED of the same ``time_usec`` into one ξ."""

    def __init__(self) -> None:
        self._odo: dict[int, object] = {}
        self._rot: dict[int, object] = {}
        self.rejected = 0
        self.applied_tau_nm: np.ndarray | None = None  # MINMPC_ROTOR_SPEED.tau_nm of the latest complete state

    def add(self, m) -> tuple[int, np.ndarray] | None:
        t = int(m.time_usec)
        if m.get_type() == "ODOMETRY":
            if m.frame_id != mav.MAV_FRAME_LOCAL_NED or m.child_frame_id != mav.MAV_FRAME_BODY_FRD:
                self.rejected += 1
                log.warning("ODOMETRY with frame %d/%d ignored (expected LOCAL_NED/BODY_FRD)",
                            m.frame_id, m.child_frame_id)
                return None
            self._odo[t] = m
        else:
            self._rot[t] = m
        if t in self._odo and t in self._rot:
            o, r = self._odo.pop(t), self._rot.pop(t)
            for d in (self._odo, self._rot):  # older halves will never be completed
                for old in [k for k in d if k < t]:
                    del d[old]
            vals = [o.x, o.y, o.z, *o.q, o.vx, o.vy, o.vz, o.rollspeed, o.pitchspeed, o.yawspeed, *r.omega_khz,
                    *r.tau_nm]
            if not all(math.isfinite(v) for v in vals):
                self.rejected += 1
                log.warning("non-finite state at t=%d us rejected", t)
                return None
            try:
                xi = ned_to_state(NedState(
                    pos_ned_m=(o.x, o.y, o.z), q_ned_frd=tuple(o.q), euler_ned_rad=(0.0, 0.0, 0.0),
                    vel_frd_mps=(o.vx, o.vy, o.vz), rate_frd_radps=(o.rollspeed, o.pitchspeed, o.yawspeed),
                    omega_khz=tuple(r.omega_khz)))
            except ValueError as exc:
                self.rejected += 1
                log.warning("state at t=%d us rejected: %s", t, exc)
                return None
            self.applied_tau_nm = np.array(r.tau_nm, float)
            return t, xi
        return None


class ControlService:
    """configure (settings, scenario) -> :meth:`run` until stopped or the simulator finishes."""

    def __init__(self, scenario: Scenario, settings: ServiceSettings = ServiceSettings(),
                 model: QuadrotorModel | None = None) -> None:
        signing_key = None if settings.signing_key_file is None else load_signing_key(settings.signing_key_file)
        self.scenario = scenario
        self.settings = settings
        self.model = scenario.model(model)
        self.params = ParamTable(horizon_steps=MiSettings().ocp.horizon_steps)
        self._apply_scenario_overrides()
        self._params_version = self.params.version
        self.mapping = StickMapping(self.model.params, math.radians(self.params.get("MI_MAX_TILT")))
        deadline = self.params.get("MI_DEADLINE_MS") / 1000.0
        if settings.lockstep_pilot:
            deadline = math.inf  # simulated time waits for us: a slow step is not late
        mi = MiSettings()
        self.mi_settings = dataclasses.replace(mi, ocp=dataclasses.replace(
            mi.ocp, deadline_s=deadline, inject_delay_s=settings.inject_solver_delay_s,
            safety=scenario.safety or mi.ocp.safety))  # the scenario's [safety] section (minmpc.safety)
        self.controller = MixedInitiativeController(self.model, self.mi_settings).build()
        self.blender = PhBlender(self.params.blender_settings())
        self.stepper = MiStep(self.controller, self.blender, scenario.reference, scenario.world, self._blend_mode())
        self.gcs = GroundStationLink(settings.gcs_url, self.params, self.mapping, sysid=settings.sysid, compid=1,
                                     signing_key=signing_key)
        self.sim = MavlinkUdp(settings.sim_url, source_system=settings.sysid, source_component=1)
        if settings.zenoh:
            from minmpc.service.telemetry import load_zenoh_config

            # checked here, so that a bad or non-loopback config fails the service at once (the recorder opens it)
            load_zenoh_config(settings.zenoh_config, settings.zenoh_listen,
                                          None if settings.zenoh_connect is None else list(settings.zenoh_connect),
                                          allow_multicast=settings.zenoh_allow_multicast,
                                          allow_remote=settings.zenoh_allow_remote)
        self.armed = settings.arm_on_start
        self.gcs.set_armed(self.armed)
        # Only the last step is kept: a daemon flies for hours, so the summary is reduced step by step.
        self.steps = 0
        self._last_rec: StepRecord | None = None
        # this step's work besides the RTI by kind, s (the recorder's summary service_overhead_split_ms)
        self._split_s = dict.fromkeys(OVERHEAD_PARTS, 0.0)
        self.stale_commands = 0
        self.skipped_states = 0  # real time: complete states passed over for a newer one already waiting
        self._pending_state: tuple[int, np.ndarray] | None = None  # real time: the newest state, not yet flown
        self._sent: deque[SentCommand] = deque(maxlen=8)  # the last commands sent (latency compensation)
        self._expected_eff_s = 0.0  # real time: when this step's command is expected to take effect, s after its state
        self._skip_warned_at = -math.inf
        self._restart_log: str | None = None  # the simulator link's restore, logged at the restart it causes
        self._prepared_for_s = 0.0  # the sample time the controller's last preparation was for, s
        self.pilot_timeouts = 0
        self.pilot_resends = 0
        self.outcome = "interrupted"
        self._stop = False
        self._assembler = _StateAssembler()
        self._last_cmd: tuple[int, tuple] | None = None  # (t_us, HIL_ACTUATOR_CONTROLS fields) for a resend
        self._last_state_t: int | None = None
        self._deferred: tuple | None = None  # the last step for the recorder, handed over at the next state
        self._warned_disarmed = False
        self.authority = PilotAuthority()
        self._ramp_at_start = False  # the next controller start hands λ to the pilot through the filter
        self.takeover = TorqueTakeover(self.mi_settings.ocp.horizon_steps, self.model.params.tau_max_nm,
                                       settings.takeover or TakeoverSettings())
        self.sim_watch = SimLinkWatch(settings.sim_stale_s)
        self.controller_restarts = 0
        self._input_sim_t: float | None = None  # lockstep: sim time of the step the latest input was for
        self._t_last_s = 0.0
        self._warned_no_input = False
        self._stale_warned_at = -math.inf
        self._sim_finished = False  # the simulator's latest MINMPC_SIM_STATUS said FINISHED
        self._gcs_poll_max_s = 0.0  # longest ground-station poll of the loop (health gcs_poll_max_ms)
        self._gcs_poll_cpu_max_s = 0.0  # the same in this thread's CPU time (the work, not the waits for a core)
        self._gcs_window_end = -math.inf  # end of the current control period's ground-station budget
        self._gcs_spent_s = 0.0  # ground-station time spent in it
        self._last_sim_hb = 0.0  # when the loop last sent the simulator a HEARTBEAT (monotonic s)
        self._last_health = -math.inf  # ... and published the health topic
        self.recorder: Recorder | RecorderProcess | None = None
        self._recorder_since: float | None = None  # real time: when run() started, until the recorder is ready
        if settings.recorder_in_process:
            self.recorder = open_recorder(self._recorder_settings(), scenario, config_provider=self.params.as_dict)
        elif settings.zenoh or settings.out_dir is not None:
            # started now so that its start-up overlaps the rest of ours; run() waits for it
            self.recorder = RecorderProcess(self._recorder_settings(), block_when_full=settings.lockstep_pilot)

    # ------------------------------------------------------------ settings
    def _apply_scenario_overrides(self) -> None:
        wanted = {BLENDER_PARAMS[k]: v for k, v in self.scenario.blender_overrides().items()}
        wanted["MI_MAX_TILT"] = self.scenario.pilot.max_tilt_deg
        for name, value in wanted.items():
            res = self.params.set(name, value)
            if not res.accepted:
                raise ValueError(f"{self.scenario.path.name}: {res.message}")

    def _recorder_settings(self) -> RecorderSettings:
        s = self.settings
        return RecorderSettings(
            scenario=self.scenario.path, horizon_steps=self.mi_settings.ocp.horizon_steps,
            omega_min_khz=self.model.params.omega_min_khz,
            omega_max_khz=self.model.params.omega_max_khz, tau_max_nm=self.model.params.tau_max_nm,
            out_dir=s.out_dir, vehicle=s.vehicle,
            zenoh=s.zenoh, blend=self.stepper.mode.blend, metadata=tuple(sorted({
                "scenario": self.scenario.name, "scenario_path": str(self.scenario.path),
                "rotor_factor": self.model.params.rotor_factor.value, "mode": "sitl", "minmpc_version": __version__,
                "gcs": s.gcs_url, "sim": s.sim_url}.items())),
            zenoh_config=s.zenoh_config, zenoh_listen=s.zenoh_listen, zenoh_connect=s.zenoh_connect,
            zenoh_allow_remote=s.zenoh_allow_remote, zenoh_allow_multicast=s.zenoh_allow_multicast,
            verbose=2 if log.isEnabledFor(logging.DEBUG) else 1 if log.isEnabledFor(logging.INFO) else 0)

    def _send_config(self) -> None:
        if self.recorder is not None:
            t0 = time.perf_counter()
            self.recorder.set_config(self.params.as_dict())
            self._split_s["zenoh"] += time.perf_counter() - t0

    def _blend_mode(self) -> BlendMode:
        return BlendMode(blend=not bool(self.params.get("MI_NO_BLEND")),
                         no_blend_lambda=float(self.params.get("MI_NOBLEND_LAM")))

    def _apply_params_if_changed(self) -> None:
        """Parameters set over MAVLink take effect here, at the next preparation phase."""
        if self.params.version == self._params_version:
            return
        self._params_version = self.params.version
        self.stepper.set_blender(self.params.blender_settings())
        self._send_config()  # the config queryable's answer; MI_R reaches the summary with each step
        self.stepper.mode = self._blend_mode()
        self.mapping = StickMapping(self.model.params, math.radians(self.params.get("MI_MAX_TILT")))
        self.gcs.mapping = self.mapping
        if not self.settings.lockstep_pilot:
            self.controller.ocp.set_deadline(self.params.get("MI_DEADLINE_MS") / 1000.0)
        log.info("parameters applied (version %d)", self._params_version)

    def stop(self, *_: object) -> None:
        self._stop = True

    # ---------------------------------------------------------------- loop
    def _handle_gcs_events(self, events: list) -> bool:
        got_input = False
        for ev in events:
            if isinstance(ev, ArmEvent):
                if ev.armed and not self.armed:
                    self._last_state_t = None  # restart the controller from the next state
                    self._ramp_at_start = True  # a ground station arms: its sticks may already be live
                if ev.armed != self.armed:  # (arming an armed vehicle changes nothing: not logged either)
                    log.info("%s by ground station", "armed" if ev.armed else "disarmed")
                self.armed = ev.armed
            elif isinstance(ev, ManualInputEvent):
                got_input = True
            elif isinstance(ev, ParamChangedEvent):
                log.info("param %s = %g", ev.name, ev.value)
        return got_input

    def _wait_pilot_input(self, resend=None) -> bool:
        """Lockstep: wait for this step's pilot input; True if it came.

        ``resend()`` re-publishes this step's state to the pilot every ``pilot_resend_s`` while
        nothing came (a datagram lost either way); the pilot answers a repeated state with its
        stored answer for that instant, so the step's input is the same as without the loss.
        """
        start = time.monotonic()
        deadline = start + self.settings.pilot_timeout_s
        next_resend = start + self.settings.pilot_resend_s
        while not self._stop:
            now = time.monotonic()
            left = deadline - now
            if resend is not None and now >= next_resend and left > 0:
                self.pilot_resends += 1
                log.warning("no pilot input %.2f s after the state at t=%.3f s in lockstep: state sent again "
                            "(%d resends so far)", now - start, self._t_last_s, self.pilot_resends)
                resend()
                next_resend = now + self.settings.pilot_resend_s
            if left <= 0:
                self.pilot_timeouts += 1
                log.warning("no pilot input within %.1f s in lockstep; using the last sticks",
                            self.settings.pilot_timeout_s)
                self.gcs.statustext(mav.MAV_SEVERITY_WARNING, "minmpc: pilot input timeout (lockstep)")
                return False
            if self._handle_gcs_events(self.gcs.poll(max(min(left, next_resend - now, 0.05), 0.0))):
                return True
        return False

    def _pilot_input_fresh(self, t_s: float) -> bool:
        """Input at most COM_RC_LOSS_T old: wall clock in real time, sim time in lockstep."""
        if not self.settings.lockstep_pilot:
            return self.gcs.input_fresh()
        return self._input_sim_t is not None and t_s - self._input_sim_t <= self.params.input_timeout_s + 1e-9

    def _pilot_authority(self, t_s: float) -> float | None:
        """This step's λ cap from the pilot-input state (:class:`PilotAuthority`); announces transitions."""
        cap, transition = self.authority.update(self._pilot_input_fresh(t_s), self.stepper.mode_lambda,
                                                self.stepper.dt_s)
        if transition == "lost":
            log.warning("pilot input lost at t=%.3f s (older than COM_RC_LOSS_T = %g s): automatic control, "
                        "lambda = %g, hover-neutral sticks", t_s, self.params.input_timeout_s,
                        self.authority.lambda_loss)
            self.gcs.statustext(mav.MAV_SEVERITY_WARNING, "minmpc: pilot input lost, automatic control")
            self._publish_health()
        elif transition == "restored":
            log.info("pilot input back at t=%.3f s: lambda returns to the blender's over tau = %g s", t_s,
                     self.authority.recovery_tau_s)
            self.gcs.statustext(mav.MAV_SEVERITY_INFO, "minmpc: pilot input back, authority returning")
            self._publish_health()
        elif transition == "first_input":
            log.info("first pilot input at t=%.3f s: lambda rises to the blender's over tau = %g s", t_s,
                     self.authority.recovery_tau_s)
            self.gcs.statustext(mav.MAV_SEVERITY_INFO, "minmpc: pilot input received, authority returning")
        elif transition == "ramp":
            log.info("controller started at t=%.3f s with pilot input live: lambda rises from %g to the "
                     "blender's over tau = %g s", t_s, self.authority.lam, self.authority.recovery_tau_s)
        elif transition == "handover":
            log.info("pilot authority back at t=%.3f s: lambda = %.6f from the blender again", t_s,
                     self.authority.lam)
        elif self.authority.input_lost and not self.authority.had_input and not self._warned_no_input:
            self._warned_no_input = True
            log.warning("armed without pilot input at t=%.3f s: automatic control until input arrives", t_s)
            self.gcs.statustext(mav.MAV_SEVERITY_WARNING, "minmpc: no pilot input, automatic control")
        return cap

    def _send_command(self, t_us: int, tau_nm: np.ndarray) -> None:
        controls = (*(np.asarray(tau_nm, float) / self.model.params.tau_max_nm).tolist(), *_UNUSED_CONTROLS)
        mode = mav.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0
        flags = mav.HIL_ACTUATOR_CONTROLS_FLAGS_LOCKSTEP if self.settings.lockstep_pilot else 0
        fields = (t_us, controls, mode, flags)
        self._last_cmd = (t_us, fields)
        _COMMAND.send(self.sim.mav, *fields)
        self._sent.append(SentCommand(time.monotonic(), np.array(tau_nm, float)))  # (latency compensation's)

    def _on_state(self, t_us: int, xi: np.ndarray) -> None:
        self._t_last_s = t_us * 1e-6
        if not self.armed:
            self._on_state_disarmed(t_us, xi)
            return
        arrived = time.monotonic()
        t_busy = time.perf_counter()
        cpu_busy = time.thread_time()
        wait_s = 0.0
        t_s = t_us * 1e-6
        dt = self.stepper.dt_s
        lockstep = self.settings.lockstep_pilot
        publish_state = self._publish_for_pilot(t_s, xi) if lockstep else None
        prep_s, cpu_rti = self._begin_step(t_s, xi)  # cpu_rti: thread CPU of the RTI's own work (not overhead)
        self._last_state_t = t_us
        if publish_state is not None:
            t_w, c0 = time.perf_counter(), time.thread_time()
            got = self._wait_pilot_input(publish_state)
            wait_s = time.perf_counter() - t_w
            cpu_rti += time.thread_time() - c0
            if got:
                self._input_sim_t = t_s
        cap = self._pilot_authority(t_s)
        # input lost: the stale sticks are not used, hover-neutral ones stand in for them
        sticks = neutral_sticks(self.gcs.hover_thrust) if self.authority.input_lost else self.gcs.sticks()
        nu = self.mapping.to_command(sticks).nu_ref()
        c0 = time.thread_time()
        latency = self._held_until_command(t_s) if self.settings.latency_compensation and not lockstep else None
        res = self.stepper.command(xi, nu, lam_cap=cap, tau_box_nm=self.takeover.box(), latency=latency)
        cpu_rti += time.thread_time() - c0
        tau = res.tau_nm
        event = None
        if self.takeover.active:
            tau = self.takeover.clip(res.tau_nm)
            event = self.takeover.update(tau)
        t0 = time.perf_counter()
        self._send_command(t_us, tau)
        if self.settings.latency_compensation and not lockstep:
            self._send_plan(t_us, res)
        self._split_s["mavlink"] += time.perf_counter() - t0
        # The command is out: the bookkeeping and the next preparation run while the simulator steps.
        if event is not None:
            log.info("takeover slew limit %s at t=%.3f s (%d steps on the limit so far)", event.value, t_s,
                     self.takeover.limited_steps)
        stale = (time.monotonic() - arrived) > dt and not lockstep
        if stale:
            self.stale_commands += 1
            log.warning("command for t=%.3f s left %.1f ms after its state", t_s,
                        1e3 * (time.monotonic() - arrived))
        self._book_step(t_s, xi, nu, sticks, res, tau, stale,
                        _StepTimes(t_busy=t_busy, cpu_busy=cpu_busy, cpu_rti=cpu_rti, wait_s=wait_s, prep_s=prep_s))

    def _held_until_command(self, t_s: float) -> list[TorqueSegment]:
        """Real time: the torques the vehicle flies from the state of ``t_s`` until this step's command takes
        effect (:func:`minmpc.service.latency.held_torques`): the state's age now, read off the simulator
        clock's offset, plus the expected feedback time."""
        applied = self._assembler.applied_tau_nm
        self._expected_eff_s = 0.0
        if applied is None:
            return []
        feedback_s = self.stepper.latency.estimate.expected_s
        if feedback_s < self.stepper.dt_s:
            # A feedback phase shorter than Δt may or may not make the simulator's next tick, by a state age of
            # a few ms: predicting a whole period then is as often wrong as right, and a period's error each
            # time is worse than none (measured: a slow CI machine, steps of 5-15 ms, every step predicted a
            # period ahead, and the vehicle sank into the floor in 1.5 s).  A solver slower than Δt misses it
            # for sure: only then is the latency compensated.
            return []
        now = time.monotonic()
        age = max(self.sim_watch.lateness_s(t_s, now), 0.0)
        latency = age + feedback_s
        self._expected_eff_s = effective_latency_s(latency, self.stepper.dt_s)
        return held_torques(list(self._sent), now - age, t_s, applied, latency, self.stepper.dt_s)

    def _send_plan(self, t_us: int, res) -> None:
        """Real time, after the command: the plan's next stages (MINMPC_ROTOR_PLAN), for the periods after the
        one the command is expected to take effect in, which the vehicle flies if no newer command comes (a
        step slower than Δt sends a command every other period)."""
        j = int(res.plan_stage)
        stages = np.asarray(res.u_pred[j + 1: j + 1 + PLAN_STAGES], float)
        if stages.shape[0] == 0 or not self.armed:
            return
        tmax = self.model.params.tau_max_nm
        stages = np.clip(stages, -tmax, tmax)
        period_us = int(round(self.stepper.dt_s * 1e6))
        start_us = t_us + int(round(self._expected_eff_s * 1e6)) + period_us
        controls = np.zeros(PLAN_STAGES * 4)
        controls[: stages.size] = (stages / tmax).ravel()
        self.sim.send(self.sim.mav.minmpc_rotor_plan_encode(start_us, stages.shape[0], controls.tolist()))
        self._sent[-1] = dataclasses.replace(self._sent[-1], plan_start_s=start_us * 1e-6, plan_nm=stages)

    def _on_state_disarmed(self, t_us: int, xi: np.ndarray) -> None:
        """Disarmed: no rotor commands at all, the state published.  In real time the simulator then flies its
        own failsafe (sim/failsafe.py); the controller restarts from the current state when armed."""
        if not self._warned_disarmed:
            log.warning("disarmed: state received, no rotor commands sent until armed")
            self._warned_disarmed = True
        self._flush_deferred()
        self.gcs.publish(t_us * 1e-6, xi, self._blend_payload(), self._solver_payload(), False,
                         self.steps, tau_nm=self._last_tau())

    def _publish_for_pilot(self, t_s: float, xi: np.ndarray) -> Callable[..., None]:
        """Lockstep: the state to the pilot (with the last step's other streams), the last step to the
        recorder; returns the state's (re)publisher for the wait for the pilot's input."""
        t0 = time.perf_counter()
        self._handle_gcs_events(self.gcs.poll(0.0))  # inputs of earlier steps are not this step's

        def publish_state(streams: frozenset[int] | None = PILOT_STATE_STREAMS) -> None:
            self.gcs.publish(t_s, xi, self._blend_payload(), self._solver_payload(), self.armed,
                             self.steps, tau_nm=self._last_tau(), force_state=True, streams=streams)

        # The pilot's view of the state first, with the other streams (BLEND/SOLVER of the last step)
        # in the same datagram; the pilot answers while we do the last step's books.  (A resend below
        # repeats the state only.)
        publish_state(None)
        self._split_s["mavlink"] += time.perf_counter() - t0
        self._flush_deferred()
        return publish_state

    def _begin_step(self, t_s: float, xi: np.ndarray) -> tuple[float, float]:
        """The controller's start at the first state (a reset, the λ ramp, a takeover), or the catch-up of
        the preparation to a state later than the one prepared for; returns (preparation s, its thread CPU s)."""
        dt = self.stepper.dt_s
        prep_s = cpu = 0.0
        if self._last_state_t is None:
            self._start_controller(t_s, xi)
            c0 = time.thread_time()
            prep_s += self._timed_prepare(t_s)  # (otherwise the last step prepared this one)
            cpu += time.thread_time() - c0
        elif t_s > self._prepared_for_s + 0.5 * dt:
            # real time, states passed over or dropped as stale: the plan and the reference move on to this
            # state's sample (one shift and preparation per period missed), so the step is solved and
            # recorded against the reference of its own time, not of the sample it was prepared for
            c0 = time.thread_time()
            while t_s > self._prepared_for_s + 0.5 * dt:
                prep_s += self._timed_prepare(self._prepared_for_s + dt, shift=True)
            cpu += time.thread_time() - c0
        return prep_s, cpu

    def _start_controller(self, t_s: float, xi: np.ndarray) -> None:
        """Reset the controller at the state of ``t_s``; mid-flight, ramp λ and take over under the slew limit."""
        if self._restart_log is not None:
            log.warning("%s: controller restarted from the state at t=%.3f s", self._restart_log, t_s)
            self._restart_log = None
        k0 = int(round(t_s / self.stepper.dt_s))
        applied = self._assembler.applied_tau_nm
        self.stepper.reset(xi, k0=k0, tau_nm=applied if k0 > 0 else None)
        if k0 > 0 or self._ramp_at_start:
            # Not the scenario's own start (--arm at t = 0, the paper's protocol: λ_initial held, then
            # the PH index): a ground station arming with its sticks live, or a start mid-flight.  The
            # pilot gets λ through the recovery filter from the hold's value, as after an input loss,
            # not the PH index at once (a jump 0.5 -> 1 in one step).
            b = self.stepper.blender.settings
            self.authority.ramp_from(b.lambda_initial, b.lambda_initial_hold_steps)
        self._ramp_at_start = False
        if k0 > 0 and self.settings.takeover is not None:  # a flight in progress: from the torque applied now
            held = applied if applied is not None else self._last_tau()
            self.takeover.start(held)
            log.info("taking over the flight at t=%.3f s from tau = %s N·m (slew limit %g N·m per step, "
                     "doubling every %d steps)",
                     t_s, np.array2string(held, precision=6, floatmode="fixed"),
                     self.takeover.settings.slew_nm_per_step, self.takeover.settings.doubling_steps)

    def _book_step(self, t_s: float, xi: np.ndarray, nu: np.ndarray, sticks, res, tau: np.ndarray, stale: bool,
                   times: "_StepTimes") -> None:
        """After the command is out: the step's record, its telemetry (real time), parameter changes, the next
        sample's preparation, and the step handed to the recorder at the next state with its timings."""
        lockstep = self.settings.lockstep_pilot
        dt = self.stepper.dt_s
        t0 = time.perf_counter()
        rec = self.stepper.record(t_s, xi, nu, res, check_world=False)  # (the recorder checks)
        if tau is not res.tau_nm and not np.array_equal(tau, res.tau_nm):
            rec = dataclasses.replace(rec, tau_nm=tau)
        k = self.steps
        self.steps += 1
        self._last_rec = rec
        href = self.stepper.reference_horizon
        pred = res.x_pred[:, 0:3] if self.recorder is not None else None
        age = self.gcs.input_age_s()
        self._split_s["record"] += time.perf_counter() - t0
        if not lockstep:  # (lockstep: they go out with the next state, to the pilot first)
            t0 = time.perf_counter()
            self.gcs.publish(t_s, xi, self._blend_payload(rec), solver_payload(rec), self.armed, k, tau_nm=tau)
            self._split_s["mavlink"] += time.perf_counter() - t0
            self._flush_deferred()  # the last step to the recorder, this one's command being out
        self._apply_params_if_changed()
        cpu_work = time.thread_time() - times.cpu_busy - times.cpu_rti  # (before the next preparation)
        prep_s = times.prep_s + self._timed_prepare(t_s + dt, shift=True)  # the next sample's, before its state
        busy = time.perf_counter() - times.t_busy - times.wait_s
        overhead = max(busy - prep_s - res.feedback_s, 0.0)
        split = tuple(self._split_s.values())
        for part in self._split_s:
            self._split_s[part] = 0.0
        if self.recorder is not None:
            # the step goes to the recorder at the next state (its hand-off is that step's work, "record")
            self._deferred = (k, rec, StepExtras(
                sticks=(sticks.roll, sticks.pitch, sticks.thrust), input_age_s=age, stale=stale,
                tube_radius_m=self.stepper.blender.settings.radius_m, overhead_s=overhead,
                overhead_cpu_s=max(cpu_work, 0.0), split_s=(*split, max(overhead - sum(split), 0.0)),
                pred_pos_m=pred, href_pos_m=href))

    def _flush_deferred(self) -> None:
        """The last step to the recorder (:mod:`minmpc.service.recorder`): log, summary, Zenoh telemetry."""
        if self._deferred is None:
            return
        t0 = time.perf_counter()
        self.recorder.add(*self._deferred)
        self._deferred = None
        self._split_s["record"] += time.perf_counter() - t0

    def _timed_prepare(self, t_s: float, shift: bool = False) -> float:
        """The preparation phase for the sample at ``t_s`` (``shift``: first the RTI's shift of the last
        step's iterate, :meth:`MiStep.advance`); returns its wall time (s)."""
        t0 = time.perf_counter()
        if shift:
            self.stepper.advance()
        self.stepper.prepare(t_s)
        self._prepared_for_s = t_s
        return time.perf_counter() - t0

    def _warm_up(self) -> None:
        """One throwaway RTI step at hover before the loop: the QP solver's first call allocates its
        workspace (measured ~15 ms), which would otherwise make the first real command late."""
        t0 = time.perf_counter()
        ocp = self.controller.ocp
        deadline = ocp.deadline_s
        ocp.set_deadline(math.inf)  # the slow first call is the point: it must not count as an overrun
        try:
            xi = hover_state(self.model.params, np.asarray(self.scenario.start_pos_m, float))
            self.stepper.reset(xi)
            self.stepper.prepare(0.0)
            self.stepper.feedback(0.0, xi, self.mapping.to_command(neutral_sticks(self.gcs.hover_thrust)).nu_ref())
        finally:
            ocp.set_deadline(deadline)
        self.stepper.blender.reset()
        log.debug("controller warmed up in %.1f ms", 1e3 * (time.perf_counter() - t0))

    def _last_tau(self) -> np.ndarray:
        if self._last_rec is not None:
            return self._last_rec.tau_nm
        return np.full(4, self.model.params.tau_hover_nm)

    def _blend_payload(self, rec: StepRecord | None = None) -> dict:
        r = self._last_rec if rec is None else rec
        if r is None:
            return {"lambda": self.params.get("MI_LAMBDA0"), "d_res_m": 0.0, "d_max_m": 0.0, "d_sat_m": 0.0}
        return blend_fields(r)

    def _solver_payload(self, rec: StepRecord | None = None) -> dict:
        return solver_payload(self._last_rec if rec is None else rec)

    def health_payload(self) -> dict:
        """The ``health`` telemetry payload: link states and the reliability counters."""
        gc = self.gcs.counters()
        c = self.controller.counters
        authority = self.authority.state
        if authority is None:  # no armed step yet
            fresh = self._pilot_input_fresh(self._t_last_s)
            authority = PilotAuthority.PILOT if fresh else PilotAuthority.AUTOMATIC
        return {"t_s": float(self._t_last_s), "step": max(self.steps - 1, 0), "armed": bool(self.armed),
                "authority": authority, "sim_link_lost": bool(self.sim_watch.lost),
                "rejected": {str(k): int(v) for k, v in gc["rejected"].items()},
                "rejected_inputs": int(gc["rejected_inputs"]),
                "bad_frames": {"gcs": int(gc["link"]["bad_frames"]), "sim": int(self.sim.counters.bad_frames)},
                "rejected_states": int(self._assembler.rejected),
                "pilot_loss_events": int(self.authority.losses),
                "sim_link_loss_events": int(self.sim_watch.events),
                "stale_states": int(self.sim_watch.stale_states),
                "controller_restarts": int(self.controller_restarts),
                "stale_commands": int(self.stale_commands),
                "skipped_states": int(self.skipped_states),
                "latency_compensated": int(self.stepper.latency.predictions),
                "pilot_timeouts": int(self.pilot_timeouts),
                "pilot_resends": int(self.pilot_resends),
                "takeovers": int(self.takeover.takeovers),
                "solver_failures": int(c.solver_failures), "overruns": int(c.overruns),
                "late_stage_max": int(c.late_stage_max),
                "guess_resimulations": int(c.resimulations),
                "gcs_poll_max_ms": 1e3 * self._gcs_poll_max_s,
                "gcs_poll_cpu_max_ms": 1e3 * self._gcs_poll_cpu_max_s}

    def _publish_health(self) -> None:
        if self.recorder is not None:
            t0 = time.perf_counter()
            self.recorder.health(self.health_payload())
            self._split_s["zenoh"] += time.perf_counter() - t0

    def _on_sim_link_lost(self) -> None:
        if self._sim_finished:
            # the simulator said it finished its scenario: its silence is the end of a run, not a failure
            log.info("simulator finished; no more states (t=%.3f s)", self._t_last_s)
            self.gcs.set_sim_link_ok(False)
            self._publish_health()
            return
        log.warning("simulator link lost: no current state for %.0f ms (--sim-stale-s %g) after t=%.3f s; "
                    "nothing is computed or sent until states are current again",
                    1e3 * self.sim_watch.since_fresh_s(), self.settings.sim_stale_s, self._t_last_s)
        self.gcs.set_sim_link_ok(False)
        self.gcs.statustext(mav.MAV_SEVERITY_CRITICAL, "minmpc: simulator link lost")
        self._publish_health()

    def _on_sim_link_restored(self, t_us: int) -> None:
        self._last_state_t = None  # restart the controller from this state, as on arming
        if self.armed:
            self.controller_restarts += 1
        restored = f"simulator link restored at t={t_us * 1e-6:.3f} s ({self.sim_watch.stale_states} stale states " \
                   "dropped so far)"
        if self.armed:  # logged at the restart, with the state it flies from (the newest, if more are waiting)
            self._restart_log = restored
        else:
            log.warning("%s", restored)
        self.gcs.set_sim_link_ok(True)
        self.gcs.statustext(mav.MAV_SEVERITY_INFO, "minmpc: simulator link back, controller restarted")
        self._publish_health()

    def _fresh_sim_state(self, t_us: int) -> bool:
        """Real time: pass a complete state through the :class:`SimLinkWatch`; False drops it as stale."""
        if self.settings.lockstep_pilot:
            return True
        was_lost = self.sim_watch.lost
        now = time.monotonic()
        if not self.sim_watch.on_state(t_us * 1e-6, now):
            if now - self._stale_warned_at >= 1.0:
                self._stale_warned_at = now
                log.warning("stale simulator state t=%.3f s dropped (%.0f ms late; %d so far)", t_us * 1e-6,
                            1e3 * self.sim_watch.lateness_s(t_us * 1e-6, now), self.sim_watch.stale_states)
            return False
        if was_lost:
            self._on_sim_link_restored(t_us)
        return True

    def _queue_newest_state(self, got: tuple[int, np.ndarray]) -> None:
        """Real time: keep ``got`` (t_us, ξ) as the state to fly once the link has nothing newer.  A step
        slower than Δt (a bound, a loaded core, ``--inject-solver-delay-ms``) leaves states waiting in the
        socket; flying them in order put the service ever further behind, on states up to ``--sim-stale-s``
        old (measured: a 20 ms solver hit the floor 1.3 s into a flight), so the older ones are passed over,
        counted in ``skipped_states`` and logged once a second."""
        if self._pending_state is not None:
            self.skipped_states += 1
            now = time.monotonic()
            if now - self._skip_warned_at >= 1.0:
                self._skip_warned_at = now
                log.warning("state t=%.3f s passed over for the newer t=%.3f s already waiting (%d so far): "
                            "the controller is slower than the simulator", self._pending_state[0] * 1e-6,
                            got[0] * 1e-6, self.skipped_states)
        self._pending_state = got

    def _poll_recorder(self, now: float) -> None:
        """Real time, until the recorder process says it is recording: take its answer if it has come
        (without waiting for it); RecorderError if it failed, or said nothing for READY_TIMEOUT_S."""
        waited = now - self._recorder_since
        readable, _, _ = select.select([self.recorder.proc.stdout], [], [], 0.0)
        if readable or waited >= READY_TIMEOUT_S:
            self.recorder.wait_ready(max(READY_TIMEOUT_S - waited, 1.0))  # the line is there: returns at once
            self._recorder_since = None
            log.info("recorder ready %.2f s after the loop started (%d steps flown meanwhile)", waited, self.steps)

    def run(self) -> int:
        s = self.settings
        self._start()
        t_wall = time.perf_counter()
        last_sim_rx = time.monotonic()
        code = EXIT_OK
        try:
            while not self._stop:
                self._housekeeping(time.monotonic())
                if s.lockstep_pilot and not self.gcs.connected:
                    # lockstep: the pilot must see state 0 too, so wait for a ground station first
                    self._handle_gcs_events(self.gcs.poll(0.01))
                    continue
                pending = self._pending_state is not None
                m = self.sim.recv(0.0 if pending else 0.005, ("ODOMETRY", "MINMPC_ROTOR_SPEED",
                                                              "MINMPC_SIM_STATUS", "MINMPC_COLLISION"))
                if m is None and pending:  # nothing newer waits: fly the newest state
                    got, self._pending_state = self._pending_state, None
                    self._on_state(*got)
                    continue
                if m is None:
                    if s.exit_with_sim and time.monotonic() - last_sim_rx > s.sim_timeout_s:
                        log.error("no message from the simulator for %.0f s", s.sim_timeout_s)
                        self.outcome = "interrupted"
                        code = EXIT_FAILED
                        break
                    continue
                last_sim_rx = time.monotonic()
                done = self._on_sim_message(m)
                if done is not None:
                    code = done
                    break
        finally:
            wall = time.perf_counter() - t_wall
            self._finish(wall)
        return code

    def _start(self) -> None:
        """Before the loop: the recorder's start (waited for in lockstep), the config and ports, the warm-up."""
        s = self.settings
        if isinstance(self.recorder, RecorderProcess):
            if s.lockstep_pilot:
                self.recorder.wait_ready()  # (RecorderError: main reports it)
            else:
                # Real time: the recorder's start-up (a process of its own, at nice +10, the last to get a
                # busy CPU) must not keep commands from a vehicle that is already flying: a service restarted
                # mid-flight takes over at once and its steps wait in the pipe.  A flight from rest (t = 0)
                # still waits for the recorder, and one that cannot start still ends the service (exit 1).
                # Measured on one core beside a CPU hog: the recorder ready 1.45 s after the service's own
                # start-up, while the vehicle, coasting in the simulator's FAILSAFE, hit a pillar 2.0 s after
                # the last command of the service that had been killed.
                self._recorder_since = time.monotonic()
        self._send_config()
        if s.out_dir is not None:
            s.out_dir.mkdir(parents=True, exist_ok=True)
            (s.out_dir / "service-ports.json").write_text(
                json.dumps({"gcs": self.gcs.port, "sim_local": self.sim.local_port}) + "\n")
        log.info("minmpc service: ground station %s (port %d), simulator %s, vehicle %s", s.gcs_url,
                 self.gcs.port, s.sim_url, s.vehicle)
        if not s.lockstep_pilot:
            self._warm_up()

    def _housekeeping(self, now: float) -> None:
        """Each loop pass: the recorder's start, HEARTBEATs, the ground station within its per-period budget,
        the health topic, the simulator link's watch."""
        if self._recorder_since is not None:
            self._poll_recorder(now)
        self.gcs.tick()
        if now >= self._gcs_window_end:  # the ground-station budget is per control period
            self._gcs_window_end, self._gcs_spent_s = now + self.stepper.dt_s, 0.0
        budget = POLL_BUDGET_S - self._gcs_spent_s
        if budget > 0:  # spent: input waits for the next period, the simulator link comes first
            cpu0 = time.thread_time()
            events = self.gcs.poll(0.0, budget_s=budget)
            spent = time.monotonic() - now
            self._gcs_spent_s += spent
            self._gcs_poll_max_s = max(self._gcs_poll_max_s, spent)
            self._gcs_poll_cpu_max_s = max(self._gcs_poll_cpu_max_s, time.thread_time() - cpu0)
            self._handle_gcs_events(events)
        if now - self._last_sim_hb >= 1.0:
            self.sim.send(self.sim.mav.heartbeat_encode(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_GENERIC,
                                                        0, 0, mav.MAV_STATE_ACTIVE))
            self._last_sim_hb = now
        if now - self._last_health >= 1.0:
            self._publish_health()
            self._last_health = now
        if not self.settings.lockstep_pilot and self.sim_watch.check(now):
            self._on_sim_link_lost()

    def _on_sim_message(self, m) -> int | None:
        """One message from the simulator; returns the exit code when it ends the service, else None."""
        s = self.settings
        mt = m.get_type()
        if mt in ("ODOMETRY", "MINMPC_ROTOR_SPEED"):
            t_us = int(m.time_usec)
            if self.armed and self._last_state_t is not None and t_us <= self._last_state_t:
                if self._last_cmd is not None and t_us == self._last_cmd[0] and mt == "ODOMETRY":
                    _COMMAND.send(self.sim.mav, *self._last_cmd[1])  # the simulator re-sent: ours was lost
                return None
            got = self._assembler.add(m)
            # (t > 0 while the recorder starts: the simulator's clock runs, a flight is in progress)
            if got is not None and self._fresh_sim_state(got[0]) and (self._recorder_since is None or got[0] > 0):
                if s.lockstep_pilot:
                    self._on_state(*got)
                else:
                    self._queue_newest_state(got)
        elif mt == "MINMPC_COLLISION":
            log.warning("simulator reports a collision at t=%.3f s (obstacle %d)", m.time_usec * 1e-6,
                        m.obstacle_index)
            self.gcs.statustext(mav.MAV_SEVERITY_CRITICAL, "minmpc: collision")
        elif mt == "MINMPC_SIM_STATUS":
            finished = m.state == mav.MINMPC_SIM_STATE_FINISHED
            if finished and not self._sim_finished:
                self.gcs.statustext(mav.MAV_SEVERITY_INFO, "minmpc: simulator finished its scenario")
            self._sim_finished = finished
            if finished and s.exit_with_sim:
                self.outcome = "completed"
                return EXIT_OK
            if m.state == mav.MINMPC_SIM_STATE_COLLIDED and s.exit_with_sim:
                self.outcome = "collision"
                return EXIT_COLLIDED
        return None

    def _finish(self, wall_s: float) -> None:
        self._flush_deferred()
        health = self.health_payload()
        events = health["pilot_loss_events"] + health["sim_link_loss_events"] + health["stale_states"]
        log.log(logging.WARNING if events else logging.INFO, "health at exit: %s",
                json.dumps({k: v for k, v in health.items() if k not in ("t_s", "step")}, sort_keys=True))
        if self.recorder is not None:
            # the recorder writes the summary (and summary.json) before this returns
            self.recorder.health(health)
            self.recorder.finish(self.outcome, wall_s, self.stepper.mode.blend)
        if self.settings.out_dir is not None:
            lc = self.sim.counters
            counters = {"gcs": self.gcs.counters(),
                        "sim_link": {"frames_ok": lc.frames_ok, "bad_frames": lc.bad_frames,
                                     "datagrams": lc.datagrams, "rejected": dict(lc.rejected)},
                        "health": health}
            if isinstance(self.recorder, RecorderProcess):
                counters["recorder"] = self.recorder.counters()  # (after finish: a recorder lost at the end counts)
            (self.settings.out_dir / "service-counters.json").write_text(json.dumps(counters, indent=2) + "\n")
        self.gcs.close()
        self.sim.close()
        log.info("service stopped after %d steps (%s)", self.steps, self.outcome)


SERVICE_OPTIONS = {"gcs_url": "--gcs", "sim_url": "--sim", "inject_solver_delay_s": "--inject-solver-delay-ms",
                   "out_dir": "--out", "signing_key_file": "--signing-key-file"}
"""ServiceSettings' fields whose command-line option is not the field's name with dashes."""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="minmpc service",
        description="The mixed-initiative controller daemon: MAVLink vehicle on the ground-station link, "
                    "rotor commands to the simulator, telemetry on Zenoh. Δt = 15 ms, N = 50; frames on the "
                    "wire NED/FRD, rotor speeds kHz, torques N·m.  The scenario gives the reference, world and "
                    "blender settings.",
        epilog=exit_codes_epilog(
            EXIT_OK, EXIT_RUN_FAILED, EXIT_BAD_INPUT, EXIT_COLLIDED,
            say={EXIT_OK: "stopped by SIGINT/SIGTERM, or (--exit-with-sim) the simulator finished",
                 EXIT_RUN_FAILED: "the simulator fell silent (--exit-with-sim) or the recorder failed",
                 EXIT_COLLIDED: "the simulator reported a collision (--exit-with-sim)"}))
    add_scenario_arguments(p, default="helix-novice")
    p.add_argument("--gcs", default="udpin:127.0.0.1:14550",
                   help="ground-station link URL (default udpin:127.0.0.1:14550, QGroundControl's port)")
    p.add_argument("--sim", default="udpout:127.0.0.1:14560",
                   help="simulator link URL (default udpout:127.0.0.1:14560)")
    p.add_argument("--vehicle", default="quad1", help="vehicle id in Zenoh keys minmpc/<vehicle>/... (default quad1)")
    p.add_argument("--sysid", type=int, default=1, help="MAVLink system id of the vehicle (default 1; compid 1)")
    p.add_argument("--lockstep-pilot", action="store_true",
                   help="after each state, wait for the pilot's MANUAL_CONTROL before the feedback phase "
                        "(SITL scenario runs; default: use the latest input, real time)")
    p.add_argument("--pilot-timeout-s", type=float, default=5.0,
                   help="lockstep: seconds to wait for pilot input before using the last sticks (default 5)")
    p.add_argument("--pilot-resend-s", type=float, default=1.0,
                   help="lockstep: seconds without pilot input after which the state is sent to the pilot again "
                        "(a lost datagram; the pilot repeats its answer for that instant; default 1)")
    p.add_argument("--takeover-slew-nm", type=float, default=TakeoverSettings().slew_nm_per_step,
                   help="taking over a flight in progress (restart, re-arm, simulator link back): the first "
                        "command moves at most this far from the applied torque, N·m, the limit doubling every "
                        f"{TakeoverSettings().doubling_steps} steps (default %(default)g; 0: full authority at "
                        "once; see service/takeover.py for the trade-off)")
    p.add_argument("--sim-stale-s", type=float, default=SIM_STALE_S,
                   help=f"real time: a simulator state later than this (s) is dropped as stale, and no current "
                        f"state for this long marks the simulator link lost (controller restarts from the next "
                        f"current state; default {SIM_STALE_S:g})")
    p.add_argument("--exit-with-sim", action="store_true",
                   help="exit when the simulator reports FINISHED or COLLIDED (scenario runs)")
    p.add_argument("--arm", action="store_true", help="start armed (default: wait for an arm command)")
    p.add_argument("--no-blend", action="store_true", help="start with MI_NO_BLEND = 1 (λ fixed near 1)")
    p.add_argument("--out", default=None, help="write log.mcap and summary.json here")
    p.add_argument("--no-zenoh", action="store_true", help="do not publish telemetry on Zenoh")
    p.add_argument("--signing-key-file", default=None, metavar="PATH",
                   help="MAVLink 2 signing on the ground-station link: PATH holds the 32-byte key as 64 hex "
                        "characters; everything sent is signed, unsigned input (except HEARTBEAT, RADIO_STATUS) "
                        "is rejected (docs/sitl.md, Message signing)")
    p.add_argument("--latency-compensation", action="store_true",
                   help="real time: when the solver is slower than the 15 ms period, solve each step from the state "
                        "predicted for the instant its command takes effect and send the plan's next four stages "
                        "with it (MINMPC_ROTOR_PLAN), which the simulator flies between commands (docs/controller.md, "
                        "'Latency compensation'; default off: measured to help a solver slowed past the period, and "
                        "not yet to be safe on a loaded machine)")
    p.add_argument("--inject-solver-delay-ms", type=delay_ms, default=0.0, metavar="MS",
                   help="fault injection for tests and demonstrations: make every RTI feedback phase this much "
                        "slower, ms (default 0). Steps then overrun the deadline (MI_DEADLINE_MS) and the "
                        "overrun rule flies the late plans (docs/controller.md)")
    add_rotor_factor_option(p)
    add_safety_mode_option(p)
    from minmpc.service.telemetry import add_zenoh_arguments

    add_zenoh_arguments(p)
    add_common_options(p)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    scenario_argument(parser, args)
    configure_logging(args)
    try:
        scenario = open_scenario(args.scenario, args.rotor_factor, args.safety_mode)
        settings = ServiceSettings(gcs_url=args.gcs, sim_url=args.sim, vehicle=args.vehicle, sysid=args.sysid,
                                   lockstep_pilot=args.lockstep_pilot, pilot_timeout_s=args.pilot_timeout_s,
                                   pilot_resend_s=args.pilot_resend_s,
                                   exit_with_sim=args.exit_with_sim, arm_on_start=args.arm,
                                   sim_stale_s=args.sim_stale_s,
                                   takeover=(TakeoverSettings(slew_nm_per_step=args.takeover_slew_nm)
                                             if args.takeover_slew_nm != 0 else None),
                                   out_dir=Path(args.out) if args.out else None, zenoh=not args.no_zenoh,
                                   zenoh_config=args.zenoh_config, zenoh_listen=args.zenoh_listen,
                                   zenoh_connect=None if args.zenoh_connect is None else tuple(args.zenoh_connect),
                                   zenoh_allow_remote=args.zenoh_allow_remote,
                                   zenoh_allow_multicast=args.zenoh_allow_multicast,
                                   signing_key_file=Path(args.signing_key_file) if args.signing_key_file else None,
                                   inject_solver_delay_s=args.inject_solver_delay_ms / 1000.0,
                                   latency_compensation=args.latency_compensation)
        service = ControlService(scenario, settings)
        if args.no_blend:
            service.params.set("MI_NO_BLEND", 1)
            service._apply_params_if_changed()
    except (ScenarioError, ValueError, OSError) as exc:
        print(f"minmpc service: {in_option_terms(parser, str(exc), SERVICE_OPTIONS)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    signal.signal(signal.SIGINT, service.stop)
    signal.signal(signal.SIGTERM, service.stop)
    settle_heap()  # start-up is over: no full collection walks it again (minmpc.heap)
    try:
        return service.run()
    except RecorderError as exc:
        print(f"minmpc service: {exc}", file=sys.stderr)
        return EXIT_FAILED


if __name__ == "__main__":
    sys.exit(main())
