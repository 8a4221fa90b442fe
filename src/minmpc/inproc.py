"""The closed loop in one process: plant, pilot, MI controller and PH blender.

Per controller period Δt (15 ms), in the order a real-time loop runs them:

1. **preparation** of the MI NMPC (linearization at the shifted previous
   solution) — needs no fresh data;
2. **blender**: λ_k from the previous solution's predicted positions (shifted,
   so row i is time t_{k+i}) against the reference at t_k .. t_{k+N_b}
   (eqs 5-8); λ = λ_initial at k = 0;
3. the newest **state** ξ_k arrives (here: read from the plant);
4. the **pilot** turns what it sees into νʳ (sticks);
5. **feedback** phase: QP with ξ_k embedded → τ_k;
6. the **plant** holds τ_k for Δt (1 ms RK4 sub-steps); the controller shifts.

The same roles (:mod:`minmpc.service.controller`, :mod:`minmpc.service.blender`,
:mod:`minmpc.pilot`, :mod:`minmpc.sim.plant`) run in separate processes in SITL.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from minmpc import __version__
from minmpc.model import QuadrotorModel, hover_state
from minmpc.ocp import OcpSettings
from minmpc.pilot import PILOT_PROFILES, EmulatedPilot, Pilot, PilotCommand, ReplayPilot, StickMapping
from minmpc.proto.manual import decode_manual_control, encode_manual_control
from minmpc.service.blender import BlenderSettings, PhBlender
from minmpc.service.controller import MiSettings, MixedInitiativeController
from minmpc.service.mistep import BlendMode, MiStep
from minmpc.service.runlog import RunLogWriter
from minmpc.sim.plant import QuadrotorPlant, TransportDelay
from minmpc.service.latency import LatencySettings, effective_latency_s
from minmpc.sim.scenario import Scenario
from minmpc.summary import StepRecord, step_message, summarize

log = logging.getLogger(__name__)


class RunOutcome(enum.Enum):
    COMPLETED = "completed"
    COLLISION = "collision"
    INTERRUPTED = "interrupted"


@dataclass(frozen=True)
class RunOptions:
    """How to run a scenario in process.

    ``blend``: False fixes λ at ``no_blend_lambda`` (the pilot alone through the
    same controller); ``plant_dt_s``: plant RK4 step (s); ``steps``: override
    the number of controller steps (default duration / Δt); ``deadline_s``:
    RTI overrun deadline (default: the scenario's, else Δt; ``math.inf`` for
    runs that must not depend on the machine's speed); ``stop_on_collision``;
    ``write_log``: the MCAP step log (off for benchmarks that only need times);
    ``wire_sticks``: pass the pilot's sticks through MANUAL_CONTROL's integer
    encoding (1/1000 of full stick), as a SITL run does, so the two can be
    compared to the precision of the rest of the wire (float32);
    ``inject_solver_delay_s``: fault injection, every RTI feedback phase this
    much slower (:class:`minmpc.ocp.OcpSettings` ``inject_delay_s``; default 0);
    its commands then take effect late in simulated time, as the real-time
    simulator would apply them (floor(delay/Δt) periods after their state,
    :class:`minmpc.sim.plant.TransportDelay`), and the feedback phase predicts
    the state over that latency (``latency``, :mod:`minmpc.service.latency`).
    """

    blend: bool = True
    no_blend_lambda: float = 1.0 - 1e-4
    plant_dt_s: float = 0.001
    steps: int | None = None
    deadline_s: float | None = None
    stop_on_collision: bool = True
    write_log: bool = True
    validate_log: bool = False
    wire_sticks: bool = False
    inject_solver_delay_s: float = 0.0
    latency: LatencySettings = LatencySettings()

    def __post_init__(self) -> None:
        if not isinstance(self.latency, LatencySettings):
            raise ValueError(f"RunOptions.latency must be a LatencySettings, got {self.latency!r}")
        if not (0.0 < self.no_blend_lambda < 1.0):
            raise ValueError("RunOptions.no_blend_lambda must lie strictly inside (0, 1)")
        if self.steps is not None and not (isinstance(self.steps, int) and self.steps >= 1):
            raise ValueError("RunOptions.steps must be an integer >= 1")
        if self.deadline_s is not None and not (self.deadline_s > 0):
            raise ValueError("RunOptions.deadline_s must be positive")
        try:  # the range is OcpSettings' (one definition): checked here, before anything is built
            OcpSettings(inject_delay_s=self.inject_solver_delay_s)
        except ValueError as exc:
            raise ValueError(f"RunOptions.inject_solver_delay_s: {exc}") from None


@dataclass
class RunResult:
    outcome: RunOutcome
    summary: dict
    records: list[StepRecord]
    log_path: Path | None


def make_pilot(scenario: Scenario, model: QuadrotorModel, ocp: OcpSettings) -> Pilot:
    """The scenario's pilot: an emulator profile or a replayed stick file."""
    sticks = StickMapping(model.params, math.radians(scenario.pilot.max_tilt_deg))
    if scenario.pilot.profile == "replay":
        if scenario.pilot.replay_file is None:
            raise ValueError(f"{scenario.path.name}: replay pilot without replay_file")
        return ReplayPilot.from_file(scenario.pilot.replay_file, sticks)
    if scenario.pilot.adversary is not None:
        from minmpc.adversary import AdversaryPilot
        return AdversaryPilot(scenario.pilot.adversary, scenario.world, sticks)
    profile = PILOT_PROFILES[scenario.pilot.profile]
    pilot_ocp = dataclasses.replace(ocp, deadline_s=math.inf)
    return EmulatedPilot(model, profile, scenario.reference.position_m, sticks, pilot_ocp).build()


class ClosedLoop:
    """Configure from a scenario -> :meth:`run`.  One instance per run."""

    def __init__(self, scenario: Scenario, options: RunOptions = RunOptions(),
                 model: QuadrotorModel | None = None, mi_settings: MiSettings | None = None) -> None:
        self.scenario = scenario
        self.options = options
        self.model = scenario.model(model)
        base = mi_settings or MiSettings()
        deadline = options.deadline_s or scenario.controller_deadline_s or base.ocp.dt_s
        self.mi_settings = dataclasses.replace(base, ocp=dataclasses.replace(
            base.ocp, deadline_s=deadline, inject_delay_s=options.inject_solver_delay_s,
            safety=scenario.safety or base.ocp.safety))  # a scenario's [safety] section, else the caller's
        self.blender_settings = BlenderSettings(**scenario.blender_overrides())
        self.blender_settings.validate_horizon(self.mi_settings.ocp.horizon_steps)
        self.controller = MixedInitiativeController(self.model, self.mi_settings).build()
        self.pilot = make_pilot(scenario, self.model, self.mi_settings.ocp)
        self.sticks = StickMapping(self.model.params, math.radians(scenario.pilot.max_tilt_deg))
        self.blender = PhBlender(self.blender_settings)
        self.stepper = MiStep(self.controller, self.blender, scenario.reference, scenario.world,
                              BlendMode(options.blend, options.no_blend_lambda), options.latency)

    @property
    def dt_s(self) -> float:
        return self.mi_settings.ocp.dt_s

    def _through_wire(self, cmd: PilotCommand) -> PilotCommand:
        m = self.sticks
        st = m.to_sticks(cmd.roll_rad, cmd.pitch_rad, cmd.thrust_n_for(m.params))
        x, y, z, r = encode_manual_control(st)
        return m.to_command(decode_manual_control(x, y, z, r, st).sticks)

    def run(self, out_dir: Path | None = None) -> RunResult:
        sc, opt = self.scenario, self.options
        dt, N = self.dt_s, self.mi_settings.ocp.horizon_steps
        steps = opt.steps or int(round(sc.duration_s / dt))
        xi0 = hover_state(self.model.params, np.array(sc.start_pos_m))
        plant = QuadrotorPlant(self.model, xi0, dt, opt.plant_dt_s)
        # A slowed solver is a late command: it takes effect where the real-time simulator would apply one
        # sent the injected delay after its state (minmpc.service.latency.effective_latency_s), in simulated
        # time, so the run does not depend on the machine (sim.plant.TransportDelay)
        vehicle = TransportDelay(plant, effective_latency_s(opt.inject_solver_delay_s, dt))
        self.stepper.reset(xi0)
        self.pilot.reset(0.0, xi0)
        writer = None
        log_path = None
        if out_dir is not None and opt.write_log:
            out_dir.mkdir(parents=True, exist_ok=True)
            log_path = out_dir / "log.mcap"
            writer = RunLogWriter(log_path, validate=opt.validate_log, metadata={
                "scenario": sc.name, "scenario_path": str(sc.path),
                "rotor_factor": self.model.params.rotor_factor.value, "pilot": self.pilot.name, "mode": "inproc",
                "blend": str(opt.blend),
                "minmpc_version": __version__, "dt_s": repr(dt), "horizon_steps": str(N)})
        records: list[StepRecord] = []
        outcome = RunOutcome.COMPLETED
        t_wall = time.perf_counter()
        try:
            for k in range(steps):
                t = k * dt
                self.stepper.prepare(t)
                xi = plant.state
                cmd = self.pilot.command(t, xi)
                if opt.wire_sticks:
                    cmd = self._through_wire(cmd)
                nu = cmd.nu_ref()
                res, rec = self.stepper.feedback(t, xi, nu, latency=vehicle.pending())
                records.append(rec)
                if writer is not None:
                    writer.write_step(step_message(k, rec))
                if rec.collided:
                    log.warning("collision at t=%.3f s (clearance %.3f m)", t, rec.clearance_m)
                    if opt.stop_on_collision:
                        outcome = RunOutcome.COLLISION
                        break
                vehicle.send(res.tau_nm)
                vehicle.advance(dt)
                self.stepper.advance()
        except KeyboardInterrupt:
            outcome = RunOutcome.INTERRUPTED
            log.warning("interrupted after %d steps", len(records))
        wall = time.perf_counter() - t_wall
        summary = summarize(records, pilot=self.pilot.name, scenario=sc.name, mode="inproc", blend=opt.blend,
                            tube_radius_m=self.blender_settings.radius_m, wall_s=wall,
                            omega_min_khz=self.model.params.omega_min_khz,
                            omega_max_khz=self.model.params.omega_max_khz, tau_max_nm=self.model.params.tau_max_nm)
        summary["outcome"] = outcome.value
        summary["guess_resimulations"] = int(self.controller.ocp.counters.resimulations)
        if writer is not None:
            writer.write_summary(summary)
            writer.close()
        if out_dir is not None:
            out_dir.mkdir(parents=True, exist_ok=True)
            (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
        return RunResult(outcome=outcome, summary=summary, records=records, log_path=log_path)


def run_scenario_inproc(scenario: Scenario, out_dir: Path | None, options: RunOptions = RunOptions()) -> RunResult:
    """Build the closed loop for ``scenario`` and run it; writes ``summary.json`` and ``log.mcap``."""
    return ClosedLoop(scenario, options).run(out_dir)
