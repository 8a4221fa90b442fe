"""One mixed-initiative step, the same in process and in the SITL service.

The order is the paper's (Fig. 1) and the RTI scheme's:

1. :meth:`MiStep.prepare` — preparation phase of the MI NMPC (linearize at the
   shifted previous solution) and the PH blender (eqs 5-8 on that shifted
   prediction against the reference at t_k .. t_k+N_b).  Needs neither the
   newest state nor the newest pilot input, so it runs *before* they arrive.
2. :meth:`MiStep.feedback` — the newest state ξ_k and the pilot's νʳ go into
   the QP; returns the command and the step's :class:`StepRecord`.
3. :meth:`MiStep.advance` — shift the iterate for the next sample.

Settings that the service may change live (blender parameters, "no blend")
are applied at the next :meth:`prepare`.

λ at the start: for the first ``BlenderSettings.lambda_initial_hold_steps``
steps after every :meth:`MiStep.reset` (a restart of the controller holds
again) the blender is not evaluated and λ = ``lambda_initial`` (the paper's
λ = 0.5 "during the first iterations"): eq 5 would otherwise read the warm
start, not a prediction.  The step's record says so (``StepRecord.lam_held``).
"""

from __future__ import annotations

import math
import time

from dataclasses import dataclass

import numpy as np

from minmpc.model import StateIndex
from minmpc.ocp import RtiResult
from minmpc.safety import tube_halfspaces
from minmpc.service.blender import BlenderSettings, BlendResult, PhBlender, edge_taper
from minmpc.service.controller import MixedInitiativeController
from minmpc.service.latency import LatencyCompensator, LatencySettings, TorqueSegment
from minmpc.service.lookahead import PilotInputLookahead
from minmpc.sim.reference import Reference
from minmpc.sim.world import World
from minmpc.summary import StepRecord

_MI_STAGE1 = np.r_[StateIndex.ROLL, StateIndex.PITCH, np.arange(16)[StateIndex.OMEGA]]
"""StepRecord.mi_stage1: the predicted φ, θ, Ω ×4 at stage 1, picked from ξ."""


@dataclass(frozen=True)
class BlendMode:
    """``blend`` False fixes λ = ``no_blend_lambda`` (the pilot alone through the controller)."""

    blend: bool = True
    no_blend_lambda: float = 1.0 - 1e-4

    def __post_init__(self) -> None:
        if not (0.0 < self.no_blend_lambda < 1.0):
            raise ValueError("BlendMode.no_blend_lambda must lie strictly inside (0, 1)")


class MiStep:
    """Controller + blender + reference + world, stepped at Δt."""

    def __init__(self, controller: MixedInitiativeController, blender: PhBlender, reference: Reference,
                 world: World, mode: BlendMode = BlendMode(),
                 latency: LatencySettings = LatencySettings()) -> None:
        self.controller = controller
        self.latency = LatencyCompensator(controller.model, controller.settings.ocp.dt_s, latency)
        params = controller.model.params
        self.lookahead = PilotInputLookahead(controller.settings.ocp.safety, controller.horizon_steps,
                                             controller.settings.ocp.dt_s, controller.settings.attitude_scale_rad,
                                             (params.omega_min_khz, params.omega_max_khz))
        controller.set_tube_radius(blender.settings.radius_m)  # (one r: the blender's is the cost's scale)
        self.blender = blender
        self.reference = reference
        self.world = world
        self.mode = mode
        self._k = 0
        self._prep_s = 0.0
        self._lookahead_k: int | None = None  # the step of the look-ahead's last input
        self._blend: BlendResult | None = None
        self._ref_h: np.ndarray | None = None
        self._lam_used: float | None = None  # the λ of the last command (for its record)
        self._since_reset = 0  # steps prepared since the last reset (the initial hold counts these)
        self._hold = False  # the prepared step is inside the initial hold
        self._lam_held = False  # the last command's λ was the hold's (for its record)
        self._late = False  # the last command's RTI step overran (the safety layer waits for one on time)

    @property
    def dt_s(self) -> float:
        return self.controller.settings.ocp.dt_s

    @property
    def horizon_steps(self) -> int:
        return self.controller.horizon_steps

    def reset(self, xi0: np.ndarray, k0: int = 0, tau_nm: np.ndarray | None = None) -> None:
        """Start (or restart) at state ``xi0`` (16,), step ``k0``; ``tau_nm`` (4,) N·m the torques applied
        now (the guess' inputs; default hover torque)."""
        self.controller.initialize(xi0, tau_nm)
        self.blender.reset()
        self.lookahead.reset()
        self._lookahead_k = None
        self._k = k0
        self._since_reset = 0  # k0 > 0 (a restart mid-flight) holds as well: the guess is a hover guess again
        self._blend = None
        self._lam_used = None
        self._lam_held = False
        self._late = False

    def set_blender(self, settings: BlenderSettings) -> None:
        """New blender settings from the next :meth:`prepare` on; the controller's cost follows their r
        (:meth:`MixedInitiativeController.set_tube_radius`)."""
        settings.validate_horizon(self.horizon_steps)
        self.blender.settings = settings
        self.controller.set_tube_radius(settings.radius_m)

    def prepare(self, t_s: float) -> None:
        """Preparation phase for the sample at ``t_s``.  Its time (``RtiResult.prep_s``) is all of it: the
        linearization, the reference horizon, the blender and the factorization (the reference and the
        blender, ~0.3-0.8 ms, had run between two timed calls and were reported as nobody's time)."""
        self._prep_s = self.controller.prepare()
        t_rest = time.perf_counter()
        self._ref_h = self.reference.horizon(t_s, self.horizon_steps + 1, self.dt_s)
        # the first steps after a reset: λ = λ_initial (Table II text), no residual read from the warm start
        self._hold = self._since_reset < self.blender.settings.lambda_initial_hold_steps
        if self._hold:
            self._blend = self.blender.initial()
        else:
            self._blend = self.blender.step(self.controller.predicted_positions(), self._ref_h)
        if self.safety.mode.tube_rows:
            # the tube's half-spaces, linearized at the same shifted prediction eq 5 reads
            rows = tube_halfspaces(self.controller.predicted_positions(), self._ref_h,
                                   self.blender.settings.radius_m, self.safety)
            self.controller.ocp.set_tube_rows(rows)
        # λ is known now, so the weights are: the QP's matrix work is done before the state arrives
        lam, oml = self._mode_weights()
        self.controller.prepare_weights(lam, oml)
        self._prep_s += time.perf_counter() - t_rest

    @property
    def safety(self):
        """The safety layer the controller was built with (:class:`minmpc.safety.SafetySettings`)."""
        return self.controller.settings.ocp.safety

    def _mode_weights(self) -> tuple[float, float]:
        """(λ, 1 − λ) of the prepared step by the blend mode (PH index, or the fixed no-blend λ), with the
        safety layer's λ taper (:func:`minmpc.service.blender.edge_taper`) on blended steps."""
        b = self._blend
        if not self.mode.blend:
            return self.mode.no_blend_lambda, 1.0 - self.mode.no_blend_lambda
        sf = self.safety
        # (not after an overrun: with late plans the taper's quick weight changes made it worse,
        # helix-experienced with every feedback 40 ms slow: 0.50 m against blending alone's 0.24 m)
        if sf.mode.taper and not self._hold and not self._late:
            f = edge_taper(b.d_max_m, self.blender.settings.radius_m, sf.taper_start_fraction)
            if f < 1.0:  # (f = 1: the blender's own pair, 1 − λ without cancellation)
                lam = max(b.lam * f, self.blender.settings.lambda_floor)
                return lam, 1.0 - lam
        return b.lam, b.one_minus_lam

    @property
    def mode_lambda(self) -> float:
        """The λ the blend mode chose for the prepared step (PH index, or the fixed no-blend λ)."""
        if self._blend is None:
            raise RuntimeError("MiStep.mode_lambda before prepare()")
        return self._mode_weights()[0]

    def feedback(self, t_s: float, xi: np.ndarray, nu_ref: np.ndarray,
                 lam_cap: float | None = None,
                 tau_box_nm: tuple[np.ndarray, np.ndarray] | None = None,
                 latency: list[TorqueSegment] | None = None) -> tuple[RtiResult, StepRecord]:
        """:meth:`command` then :meth:`record`: the feedback phase and the step's record."""
        res = self.command(xi, nu_ref, lam_cap=lam_cap, tau_box_nm=tau_box_nm, latency=latency)
        return res, self.record(t_s, xi, nu_ref, res)

    def command(self, xi: np.ndarray, nu_ref: np.ndarray, lam_cap: float | None = None,
                tau_box_nm: tuple[np.ndarray, np.ndarray] | None = None,
                latency: list[TorqueSegment] | None = None) -> RtiResult:
        """Feedback phase with the newest state ``xi`` (16,) and pilot νʳ (6,): the command, nothing else.

        ``latency`` the torques the vehicle holds from the instant ``xi`` was taken until the command
        reaches it (:mod:`minmpc.service.latency`; None or empty: no latency, the lockstep case): the
        QP then starts from the predicted state (``LatencySettings.compensate``), the record keeps ``xi``.

        ``lam_cap`` (in (0, 1), or None for no limit) caps the pilot's weight:
        λ = min(λ, lam_cap) after the blend mode has chosen λ (the service's
        pilot-input-loss authority, :class:`minmpc.service.linkloss.PilotAuthority`).
        With ``[safety] pilot_lookahead = "extrapolate"`` the QP weighs the plan against νʳ carried on
        by its recent rate (:mod:`minmpc.service.lookahead`), else νʳ held (the paper).
        ``tau_box_nm`` tightens the torque bounds of the first stages (the service's
        takeover slew limit, :class:`minmpc.service.takeover.TorqueTakeover`).
        The bookkeeping (:meth:`record`) can wait until the command is out.
        """
        t_start = time.perf_counter()  # the feedback phase: from here to the command (RtiResult.feedback_s)
        if self._ref_h is None or self._blend is None:
            raise RuntimeError("MiStep.command() before prepare()")
        lam, oml = self._mode_weights()
        if lam_cap is not None:
            if not (0.0 < lam_cap < 1.0):
                raise ValueError(f"lam_cap must lie strictly inside (0, 1), got {lam_cap!r}")
            if lam_cap < lam:
                lam, oml = float(lam_cap), 1.0 - float(lam_cap)
        self._lam_used = lam
        # held: the λ the QP uses is the hold's (not the no-blend λ, not lowered by the cap)
        self._lam_held = self._hold and self.mode.blend and lam == self._blend.lam
        xi_fb, compensated_s = np.asarray(xi, float), 0.0
        if latency and self.latency.settings.compensate:
            xi_fb, compensated_s = self.latency.predict(xi_fb, latency)
        nu_h = nu_ref
        if self.lookahead.extrapolates:
            # (the input's previous step may be more than one ago: a real-time service passes over states,
            # preparing and advancing through each, so the step count is the samples' distance)
            last, self._lookahead_k = self._lookahead_k, self._k
            periods = 1 if last is None else max(1, self._k - last)
            nu_h = self.lookahead.horizon(nu_ref, periods * self.dt_s)
        res = self.controller.feedback(xi_fb, lam, self._ref_h, nu_h, prep_s=self._prep_s, one_minus_lam=oml,
                                       tau_box_nm=tau_box_nm, t_start_s=t_start,
                                       latency_compensated_s=compensated_s)
        self.latency.estimate.observe(res.feedback_s)
        self._late = res.plan_stage > 0  # (a late step whose latency was compensated flies its stage 0)
        return res

    def record(self, t_s: float, xi: np.ndarray, nu_ref: np.ndarray, res: RtiResult, *,
               check_world: bool = True) -> StepRecord:
        """The record of the step just commanded by :meth:`command` (before :meth:`advance`): the λ
        the QP used, the blender's distances, timings, counters, the collision check of ``xi``.

        ``check_world`` False leaves the check to whoever records the step (the service's recorder,
        :mod:`minmpc.service.recorder`): ``clearance_m`` NaN, ``collided`` False."""
        if self._ref_h is None or self._lam_used is None:
            raise RuntimeError("MiStep.record() before command()")
        b = self._blend
        mi1 = res.x_pred[1, _MI_STAGE1]
        clearance, collided = math.nan, False
        if check_world:
            check = self.world.check(np.asarray(xi)[StateIndex.POS])
            clearance, collided = check.clearance_m, check.collided
        c = self.controller.counters
        return StepRecord(t_s=t_s, xi=np.array(xi, float), ref_pos_m=self._ref_h[0].copy(),
                          pilot_nu=np.array(nu_ref, float), tau_nm=res.tau_nm.copy(), mi_stage1=mi1,
                          lam=self._lam_used, d_res_m=b.d_res_m, d_max_m=b.d_max_m, d_sat_m=b.d_sat_m,
                          prep_s=res.prep_s, feedback_s=res.feedback_s, qp_status=res.status.value,
                          qp_iter=res.qp_iter, failures=c.solver_failures, overruns=c.overruns,
                          clearance_m=clearance, collided=collided, lam_held=self._lam_held,
                          safety_mode=self.safety.mode.value, tube_rows=res.tube_rows,
                          tube_active=res.tube_active, tube_slack_m=res.tube_slack_m)

    def advance(self) -> None:
        """Shift the iterate; the next :meth:`prepare` is for step k + 1."""
        self.controller.shift()
        self._k += 1
        self._since_reset += 1
        self._ref_h = None
        self._lam_used = None

    @property
    def reference_horizon(self) -> np.ndarray | None:
        """ηʳ over the horizon of the prepared step, (N+1, 3) m."""
        return self._ref_h
