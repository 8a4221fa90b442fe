"""Run summaries: the paper's claims as numbers, computed from per-step records.

Every scenario run (in process now, SITL later) collects the same
:class:`StepRecord` per controller step and reduces them here, so both modes
report identical figures.  Definitions:

* ``max_deviation_m`` / ``fraction_outside_tube``: ‖p − pʳ(t)‖ at each step,
  and the fraction of steps where it exceeds r (eq 3);
* ``min_obstacle_clearance_m``: smallest obstacle clearance (vehicle radius
  already subtracted; 1e9 when the world has no obstacles);
* ``lambda_mean``: the PH index over the run (every step);
* ``lambda_min``: the smallest λ the blender chose, over the blended steps
  only: the first steps after a (re)start hold λ = λ_initial
  (``BlenderSettings.lambda_initial_hold_steps``, ``StepRecord.lam_held``), and
  that hold is no minimum of the blender's; it is reported on its own as
  ``lambda_initial_hold`` {``steps``, ``lambda``} (the number of held steps and
  the held λ, the smallest if it changed; null when none was held).
  ``lambda_min`` is null when every step was held;
* ``rti_ms``: prep + feedback wall time of the MI controller per step;
* ``follow``: "where the tube is far, the MI commands follow the pilot".  Over
  the steps with d_max ≤ ``follow_dmax_fraction`` · r we compare the MI
  controller's predicted stage-1 attitude with the pilot's (φ_h, θ_h):
  ``attitude_rms_diff_rad`` against the pilot's own ``pilot_attitude_rms_rad``
  and their ratio ``relative_attitude_diff`` (0 = identical, 1 = as large as
  the pilot's input itself).  Held steps are left out of ``follow``: they
  show the hold, not the blending.
  ``follow.by_boundary_distance`` is Fig 4 as numbers: the steps binned by
  their distance to the tube's boundary, r − ‖p − pʳ‖, as the deviation
  fraction ‖p − pʳ‖ / r in [0, .25), [.25, .5), [.5, .75), [.75, 1) and
  [1, ∞) (outside B; ``deviation_fraction_hi`` null), each with its
  ``steps``, ``magnitude_ratio`` = RMS‖MI stage-1 (φ, θ)‖ / RMS‖pilot
  (φ_h, θ_h)‖ (< 1: the MI commands attenuate the pilot's), and the Pearson
  ``correlation`` of the MI and pilot attitude components (φ and θ stacked as
  two samples per step; 1: the MI commands keep the pilot's pattern).  A
  figure that is undefined is null: the ratio with no steps or a zero pilot
  input, the correlation with fewer than 2 steps or zero variance;
* ``bounds``: Fig 6 as numbers, against the model's bounds the caller passes
  (``omega_min_khz``/``omega_max_khz`` Ω and Ω̄, ``tau_max_nm`` τ̄, from
  :class:`minmpc.model.QuadrotorParams`): ``rotor_speed_max_fraction`` max Ω / Ω̄,
  ``rotor_at_bound_fraction`` the share of steps with any rotor at Ω or Ω̄,
  ``torque_at_bound_fraction`` with any |τ| at τ̄, ``torque_abs_max_fraction``
  max |τ| / τ̄.  "At a bound" is within ``tolerance_fraction``
  (:data:`BOUND_TOLERANCE_FRACTION`) of the bound's range, or beyond it;
* ``safety``: the safety layer beyond the paper (:mod:`minmpc.safety`): its
  ``mode`` (of the latest step), ``tube_steps`` the steps with a tube
  half-space posed, ``tube_active_steps`` those whose solution meets one (the
  constraint shaped the plan), ``max_slack_m`` the most a plan exceeded the
  rows' radius r_c on a row stage (the softening used; 0 if never);
* ``pilot_metrics``: the pilot's own figures in this run: RMS deviation from
  the reference, RMS of its attitude inputs and of their rate of change.
* ``skill`` (pilot-skill metrics, the paper's future work; one flight of one
  pilot, comparable across flights with ``minmpc report RUN1 RUN2 ...``):

  - ``time_inside_tube_s`` / ``time_inside_tube_fraction``: steps with
    ‖p − pʳ‖ ≤ r, as seconds and as a fraction of the run;
  - ``lambda_mean``: the pilot's mean authority (the PH index λ);
  - ``takeover_count``, ``takeover_time_s``, ``takeover_longest_s``: a
    *takeover* is a maximal run of consecutive steps with λ < ``takeover_lambda``
    (0.5: the automatic controller weighs more than the pilot); how many, their
    total and their longest duration (s);
  - ``input_smoothness_radps``: RMS rate of change of the pilot's attitude
    inputs (φ_h, θ_h) between consecutive steps (rad/s; lower is smoother);
  - ``thrust_rate_rms_khzps``: the same for the pilot's rotor-speed input Ω_h (kHz/s);
  - ``tracking_rms_m`` / ``tracking_max_m``: RMS and largest distance to the reference.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

import numpy as np

from minmpc.layout import StateIndex
from minmpc.proto.logschema import NO_OBSTACLES_CLEARANCE_M

SUMMARY_SCHEMA_VERSION = 1

TAKEOVER_LAMBDA = 0.5
"""λ below this: the automatic controller has more weight than the pilot (a "takeover", ``skill``)."""

BOUNDARY_BINS = (0.0, 0.25, 0.5, 0.75, 1.0, math.inf)
"""Edges of ``follow.by_boundary_distance``'s bins in deviation ‖p − pʳ‖ / r (the last bin is outside B)."""

BOUND_TOLERANCE_FRACTION = 1e-3
"""A rotor speed or torque is "at a bound" (``bounds``) within this fraction of the bound's range
(Ω̄ − Ω: 0.09 Hz; 2 τ̄: 2.6e-4 N·m), or beyond it.  A binding bound is met only to the interior-point
QP's tolerance, and the rotor speed is the plant's (1 ms sub-steps) where the controller's model takes
one 15 ms RK4 step.  Measured with three adversarial stick replays (full stick held, bang-bang
sticks, thrust cuts with full swings) on helix-replay, both rotor factors: a rotor whose planned
stage-1 speed sits on Ω̄ is found 2e-6 of the range beyond or below it a sample later, a torque on τ̄
within 5e-8 (HPIPM's tolerance).  The count of steps at a bound hardly depends on the tolerance from
1e-5 to 1e-3 (the same, or up to 2 steps of 250 more), and grows beyond with steps that merely approach
a bound (thrust cuts, jm: 16 rotor steps at 0.1 %, 21 at 0.5 %).  0.1 % is 500 times the offset
measured and still counts binding steps, not near misses."""


@dataclass(frozen=True)
class StepRecord:
    """What one controller step leaves behind (all arrays copied)."""

    t_s: float
    xi: np.ndarray            # (16,) state at t_s, model frame
    ref_pos_m: np.ndarray     # (3,)
    pilot_nu: np.ndarray      # (6,) φ_h, θ_h rad, Ω_h kHz ×4
    tau_nm: np.ndarray        # (4,) applied
    mi_stage1: np.ndarray     # (6,) predicted φ, θ, Ω ×4 at stage 1
    lam: float
    d_res_m: float
    d_max_m: float
    d_sat_m: float
    prep_s: float
    feedback_s: float
    qp_status: str
    qp_iter: int
    failures: int
    overruns: int
    clearance_m: float
    collided: bool
    lam_held: bool = False    # λ was the initial hold (λ_initial, no residual read), not the blender's
    safety_mode: str = "blend-only"  # minmpc.safety.SafetyMode of the controller
    tube_rows: int = 0        # stages with the tube's rows this step (RtiResult.tube_rows)
    tube_active: int = 0      # of those, met by the plan
    tube_slack_m: float = 0.0  # the most the plan exceeds r_c on a row stage (the softening used), m


TIMING_SIGNIFICANT_DIGITS = 3
"""Timing quantiles come from an HDR histogram of nanoseconds at 3 significant
digits: a quantile is within 0.1 % of the exact order statistic (2 µs at a
2 ms step), at a fixed memory cost whatever the length of the run.  The max is
kept exactly."""

_TIMING_MAX_NS = 60_000_000_000  # 60 s: far beyond any step; larger values are clamped, not dropped


class TimingStats:
    """Median / p90 / p99 / max of a stream of durations in seconds, in fixed memory."""

    def __init__(self) -> None:
        from hdrh.histogram import HdrHistogram

        self._h = HdrHistogram(1, _TIMING_MAX_NS, TIMING_SIGNIFICANT_DIGITS)
        self._max_s = 0.0
        self.count = 0

    def add(self, value_s: float) -> None:
        if not math.isfinite(value_s) or value_s < 0:
            raise ValueError(f"timing value must be finite and >= 0 s, got {value_s!r}")
        self._h.record_value(min(max(int(round(value_s * 1e9)), 1), _TIMING_MAX_NS))
        self._max_s = max(self._max_s, value_s)
        self.count += 1

    def stats_ms(self) -> dict[str, float]:
        if self.count == 0:
            return {"median": 0.0, "p90": 0.0, "p99": 0.0, "max": 0.0}
        q = self._h.get_value_at_percentile
        return {"median": q(50.0) * 1e-6, "p90": q(90.0) * 1e-6, "p99": q(99.0) * 1e-6,
                "max": self._max_s * 1e3}


class _BinStats:
    """Running figures of one ``follow.by_boundary_distance`` bin: sums of squares for the magnitude
    ratio, Welford's co-moments for the correlation (stable where a raw Σxy − ΣxΣy/n would cancel)."""

    __slots__ = ("steps", "mi_sq", "pilot_sq", "n", "mean_x", "mean_y", "m2_x", "m2_y", "c_xy")

    def __init__(self) -> None:
        self.steps = 0
        self.mi_sq = self.pilot_sq = 0.0
        self.n = 0
        self.mean_x = self.mean_y = self.m2_x = self.m2_y = self.c_xy = 0.0

    def add(self, mi: tuple[float, float], pilot: tuple[float, float]) -> None:
        self.steps += 1
        for x, y in zip(mi, pilot):  # φ and θ: two samples per step
            self.mi_sq += x * x
            self.pilot_sq += y * y
            self.n += 1
            dx = x - self.mean_x
            self.mean_x += dx / self.n
            dy = y - self.mean_y
            self.mean_y += dy / self.n
            self.m2_x += dx * (x - self.mean_x)
            self.m2_y += dy * (y - self.mean_y)
            self.c_xy += dx * (y - self.mean_y)

    def result(self, lo: float, hi: float) -> dict:
        ratio = corr = mi_rms = pilot_rms = None
        if self.steps:
            mi_rms = math.sqrt(self.mi_sq / self.steps)
            pilot_rms = math.sqrt(self.pilot_sq / self.steps)
            if pilot_rms > 0:
                ratio = mi_rms / pilot_rms
        if self.steps >= 2 and self.m2_x > 0 and self.m2_y > 0:
            # (rounding may put |r| a hair above 1 for exactly proportional inputs)
            corr = min(max(self.c_xy / math.sqrt(self.m2_x * self.m2_y), -1.0), 1.0)
        return {"deviation_fraction_lo": lo, "deviation_fraction_hi": None if math.isinf(hi) else hi,
                "steps": self.steps, "mi_attitude_rms_rad": mi_rms, "pilot_attitude_rms_rad": pilot_rms,
                "magnitude_ratio": ratio, "correlation": corr}


def _positive_finite(name: str, value: float) -> float:
    v = float(value)
    if not (math.isfinite(v) and v > 0):
        raise ValueError(f"SummaryAccumulator {name} must be finite and > 0, got {value!r}")
    return v


class SummaryAccumulator:
    """The summary of a run, reduced step by step in constant memory.

    A service flying for hours must not keep its steps: every figure of the
    summary is a running count, sum, extreme or (for timings) an HDR histogram,
    so memory stays flat however long the run.  ``add`` one :class:`StepRecord`
    per controller step in time order, then ``result``.  ``tube_radius_m`` may be
    changed between steps (the service's MI_R set live): each step is judged
    against the radius of its time, and the summary reports the latest.

    ``omega_min_khz``, ``omega_max_khz`` (Ω, Ω̄, kHz) and ``tau_max_nm`` (τ̄, N·m)
    are the bounds of the model that flew (its
    :class:`~minmpc.model.QuadrotorParams`), for the ``bounds`` section; they
    are arguments so that this module needs no model.
    """

    def __init__(self, *, tube_radius_m: float, omega_min_khz: float, omega_max_khz: float, tau_max_nm: float,
                 follow_dmax_fraction: float = 0.5) -> None:
        self.tube_radius_m = float(tube_radius_m)
        self.follow_dmax_fraction = float(follow_dmax_fraction)
        self.omega_max_khz = _positive_finite("omega_max_khz", omega_max_khz)
        self.tau_max_nm = _positive_finite("tau_max_nm", tau_max_nm)
        self.omega_min_khz = float(omega_min_khz)
        if not (math.isfinite(self.omega_min_khz) and 0.0 <= self.omega_min_khz < self.omega_max_khz):
            raise ValueError(f"SummaryAccumulator omega_min_khz must lie in [0, omega_max_khz="
                             f"{self.omega_max_khz!r}), got {omega_min_khz!r}")
        tol = BOUND_TOLERANCE_FRACTION
        # a step is "at a bound" at or beyond these (``bounds``; BOUND_TOLERANCE_FRACTION says why)
        self._omega_hi_at = self.omega_max_khz - tol * (self.omega_max_khz - self.omega_min_khz)
        self._omega_lo_at = self.omega_min_khz + tol * (self.omega_max_khz - self.omega_min_khz)
        self._tau_at = self.tau_max_nm - tol * 2.0 * self.tau_max_nm
        self._rotor_at_bound = 0
        self._torque_at_bound = 0
        self._bins = [_BinStats() for _ in BOUNDARY_BINS[:-1]]
        self._held = 0
        self._held_lam_min = math.inf
        self.steps = 0
        self._t0 = self._t1 = self._t_last = 0.0
        self._prev_pilot_att: np.ndarray | None = None
        self._prev_pilot_omega: float | None = None
        self._thrust_rate_sq = 0.0  # Σ (ΔΩ_h)² between consecutive steps, kHz²; divided by dt² at the end
        self._takeover_count = 0
        self._takeover_steps = 0
        self._takeover_run = 0
        self._takeover_longest = 0
        self._dev_max = 0.0
        self._dev_sq = 0.0
        self._outside = 0
        self._clear_min = math.inf
        self._collided = False
        self._lam_sum = 0.0
        self._lam_min = math.inf
        self._omega_max = -math.inf
        self._omega_min = math.inf
        self._tau_abs_max = 0.0
        self._iter_sum = 0
        self._iter_max = 0
        self._pilot_sq = 0.0
        self._rate_sq = 0.0  # Σ ‖Δ(φ_h, θ_h)‖² between consecutive steps; divided by dt² at the end
        self._far_steps = 0
        self._far_diff_sq = 0.0
        self._far_pilot_sq = 0.0
        self._failures = 0
        self._overruns = 0
        self._rti = TimingStats()
        self._prep = TimingStats()
        self._fb = TimingStats()
        self._safety_mode = "blend-only"
        self._tube_steps = 0
        self._tube_active_steps = 0
        self._tube_slack_max = 0.0

    def add(self, r: StepRecord) -> None:
        for name in ("prep_s", "feedback_s"):  # checked first: a rejected step leaves no partial sums
            v = getattr(r, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"StepRecord.{name} must be finite and >= 0 s, got {v!r}")
        k = self.steps
        if k == 0:
            self._t0 = r.t_s
        elif k == 1:
            self._t1 = r.t_s
        self._t_last = r.t_s
        dev = float(np.linalg.norm(r.xi[0:3] - r.ref_pos_m))
        self._dev_max = max(self._dev_max, dev)
        self._dev_sq += dev * dev
        self._outside += dev > self.tube_radius_m
        self._clear_min = min(self._clear_min, float(r.clearance_m))
        self._collided = self._collided or bool(r.collided)
        held = bool(r.lam_held)
        self._lam_sum += float(r.lam)
        if held:  # the initial hold is no minimum of the blender's (module docstring)
            self._held += 1
            self._held_lam_min = min(self._held_lam_min, float(r.lam))
        else:
            self._lam_min = min(self._lam_min, float(r.lam))
        omega = r.xi[12:16]
        om_hi, om_lo = float(omega.max()), float(omega.min())
        self._omega_max = max(self._omega_max, om_hi)
        self._omega_min = min(self._omega_min, om_lo)
        self._rotor_at_bound += om_hi >= self._omega_hi_at or om_lo <= self._omega_lo_at
        tau_abs = float(np.abs(r.tau_nm).max())
        self._tau_abs_max = max(self._tau_abs_max, tau_abs)
        self._torque_at_bound += tau_abs >= self._tau_at
        self._iter_sum += int(r.qp_iter)
        self._iter_max = max(self._iter_max, int(r.qp_iter))
        att = np.asarray(r.pilot_nu[0:2], float)
        self._pilot_sq += float(att @ att)
        if self._prev_pilot_att is not None:
            d = att - self._prev_pilot_att
            self._rate_sq += float(d @ d)
        self._prev_pilot_att = att
        om_h = float(r.pilot_nu[2])
        if self._prev_pilot_omega is not None:
            self._thrust_rate_sq += (om_h - self._prev_pilot_omega) ** 2
        self._prev_pilot_omega = om_h
        if r.lam < TAKEOVER_LAMBDA:
            self._takeover_count += self._takeover_run == 0
            self._takeover_run += 1
            self._takeover_steps += 1
            self._takeover_longest = max(self._takeover_longest, self._takeover_run)
        else:
            self._takeover_run = 0
        # the first step has no previous solution and held steps no residual: their d fields are 0 by convention
        if k > 0 and not held and r.d_max_m <= self.follow_dmax_fraction * self.tube_radius_m:
            diff = np.asarray(r.mi_stage1[0:2], float) - att
            self._far_steps += 1
            self._far_diff_sq += float(diff @ diff)
            self._far_pilot_sq += float(att @ att)
        if not held:
            frac = dev / self.tube_radius_m
            i = bisect.bisect_right(BOUNDARY_BINS, frac) - 1  # frac >= 0, so 0 <= i < len(bins)
            self._bins[min(i, len(self._bins) - 1)].add((float(r.mi_stage1[0]), float(r.mi_stage1[1])),
                                                        (float(att[0]), float(att[1])))
        self._failures = int(r.failures)
        self._overruns = int(r.overruns)
        self._rti.add(r.prep_s + r.feedback_s)
        self._prep.add(r.prep_s)
        self._fb.add(r.feedback_s)
        self._safety_mode = r.safety_mode
        self._tube_steps += r.tube_rows > 0
        self._tube_active_steps += r.tube_active > 0
        self._tube_slack_max = max(self._tube_slack_max, float(r.tube_slack_m))
        self.steps += 1

    def result(self, *, pilot: str, scenario: str, mode: str, blend: bool, wall_s: float) -> dict:
        """The summary dict of ``proto/schemas/summary.schema.json``."""
        n = self.steps
        if n == 0:
            raise ValueError("summarize(): no steps recorded")
        dt = self._t1 - self._t0 if n > 1 else 0.015
        duration = self._t_last - self._t0 + dt
        follow: dict = {"dmax_fraction": self.follow_dmax_fraction, "steps": float(self._far_steps)}
        if self._far_steps:
            diff = math.sqrt(self._far_diff_sq / self._far_steps)
            prms = math.sqrt(self._far_pilot_sq / self._far_steps)
            follow.update(attitude_rms_diff_rad=diff, pilot_attitude_rms_rad=prms,
                          relative_attitude_diff=diff / prms if prms > 0 else 0.0)
        follow["by_boundary_distance"] = [b.result(lo, hi) for b, lo, hi in
                                          zip(self._bins, BOUNDARY_BINS[:-1], BOUNDARY_BINS[1:])]
        bounds = {
            "omega_min_khz": self.omega_min_khz,
            "omega_max_khz": self.omega_max_khz,
            "tau_max_nm": self.tau_max_nm,
            "tolerance_fraction": BOUND_TOLERANCE_FRACTION,
            "rotor_speed_max_fraction": self._omega_max / self.omega_max_khz,
            "rotor_at_bound_fraction": self._rotor_at_bound / n,
            "torque_at_bound_fraction": self._torque_at_bound / n,
            "torque_abs_max_fraction": self._tau_abs_max / self.tau_max_nm,
        }
        rate_rms = math.sqrt(self._rate_sq / (n - 1)) / dt if n > 1 else 0.0
        thrust_rate_rms = math.sqrt(self._thrust_rate_sq / (n - 1)) / dt if n > 1 else 0.0
        inside = n - self._outside
        skill = {
            "time_inside_tube_s": inside * dt,
            "time_inside_tube_fraction": inside / n,
            "lambda_mean": self._lam_sum / n,
            "takeover_lambda": TAKEOVER_LAMBDA,
            "takeover_count": self._takeover_count,
            "takeover_time_s": self._takeover_steps * dt,
            "takeover_longest_s": self._takeover_longest * dt,
            "input_smoothness_radps": rate_rms,
            "thrust_rate_rms_khzps": thrust_rate_rms,
            "tracking_rms_m": math.sqrt(self._dev_sq / n),
            "tracking_max_m": self._dev_max,
        }
        return {
            "schema_version": SUMMARY_SCHEMA_VERSION,
            "pilot": pilot,
            "scenario": scenario,
            "mode": mode,
            "blend": blend,
            "duration_s": float(duration),
            "steps": n,
            "max_deviation_m": self._dev_max,
            "fraction_outside_tube": self._outside / n,
            "min_obstacle_clearance_m": float(min(self._clear_min, NO_OBSTACLES_CLEARANCE_M)),
            "collided": self._collided,
            "lambda_mean": self._lam_sum / n,
            "lambda_min": self._lam_min if self._held < n else None,
            "lambda_initial_hold": {"steps": self._held,
                                    "lambda": self._held_lam_min if self._held else None},
            "rotor_speed_max_khz": self._omega_max,
            "rotor_speed_min_khz": self._omega_min,
            "torque_abs_max_nm": self._tau_abs_max,
            "rti_ms": self._rti.stats_ms(),
            "prep_ms": self._prep.stats_ms(),
            "feedback_ms": self._fb.stats_ms(),
            "qp_iter": {"mean": self._iter_sum / n, "max": self._iter_max},
            "solver_failures": self._failures,
            "overruns": self._overruns,
            "tube_radius_m": self.tube_radius_m,
            "realtime_factor": float(duration / wall_s) if wall_s > 0 else 0.0,
            "pilot_metrics": {
                "rms_deviation_m": math.sqrt(self._dev_sq / n),
                "attitude_rms_rad": math.sqrt(self._pilot_sq / n),
                "attitude_rate_rms_radps": rate_rms,
            },
            "follow": follow,
            "bounds": bounds,
            "safety": {"mode": self._safety_mode, "tube_steps": self._tube_steps,
                       "tube_active_steps": self._tube_active_steps, "max_slack_m": self._tube_slack_max},
            "skill": skill,
        }


def summarize(records: list[StepRecord], *, pilot: str, scenario: str, mode: str, blend: bool,
              tube_radius_m: float, wall_s: float, omega_min_khz: float, omega_max_khz: float,
              tau_max_nm: float, follow_dmax_fraction: float = 0.5) -> dict:
    """Reduce a list of steps to the summary dict (a :class:`SummaryAccumulator` fed in one go)."""
    acc = SummaryAccumulator(tube_radius_m=tube_radius_m, omega_min_khz=omega_min_khz, omega_max_khz=omega_max_khz,
                             tau_max_nm=tau_max_nm, follow_dmax_fraction=follow_dmax_fraction)
    for r in records:
        acc.add(r)
    return acc.result(pilot=pilot, scenario=scenario, mode=mode, blend=blend, wall_s=wall_s)


# The step's fields, one definition each for the step log (step_message), the Zenoh telemetry
# (minmpc.service.recorder.telemetry_topics) and the ground station's streams (minmpc.service.daemon).

def state_fields(xi: np.ndarray) -> dict:
    """ξ (16,) by name (ENU/FLU, SI but Ω in kHz): views into ``xi``, not copies."""
    S = StateIndex
    return {"pos_m": xi[S.POS], "euler_rad": xi[S.EULER], "vel_body_mps": xi[S.VEL_BODY],
            "rate_body_radps": xi[S.RATE_BODY], "omega_khz": xi[S.OMEGA]}


def blend_fields(r: StepRecord) -> dict:
    """The PH blender's figures of a step: λ and eqs 5-7's distances, m."""
    return {"lambda": float(r.lam), "d_res_m": float(r.d_res_m), "d_max_m": float(r.d_max_m),
            "d_sat_m": float(r.d_sat_m)}


def _solver_counts(r: StepRecord) -> dict:
    """The QP's status and iterations and the failure counters of a step (the log's and the topic's alike)."""
    return {"qp_status": r.qp_status, "qp_iter": int(r.qp_iter), "failures": int(r.failures),
            "overruns": int(r.overruns)}


def solver_payload(r: StepRecord | None) -> dict:
    """The ``solver`` topic's figures of a step (and MINMPC_SOLVER's): µs, status, iterations, counters."""
    if r is None:
        return {"prep_us": 0, "feedback_us": 0, "total_us": 0, "qp_status": "ok", "qp_iter": 0,
                "failures": 0, "overruns": 0}
    return {"prep_us": int(r.prep_s * 1e6), "feedback_us": int(r.feedback_s * 1e6),
            "total_us": int((r.prep_s + r.feedback_s) * 1e6), **_solver_counts(r)}


def step_message(k: int, r: StepRecord) -> dict:
    """The per-step log message of ``proto/schemas/step.schema.json``."""
    xi = r.xi
    return {
        "schema_version": 1,
        "t_s": float(r.t_s),
        "step": int(k),
        **{name: v.tolist() for name, v in state_fields(xi).items()},
        "ref_pos_m": np.asarray(r.ref_pos_m).tolist(),
        "deviation_m": float(np.linalg.norm(xi[0:3] - r.ref_pos_m)),
        "pilot": {"roll_rad": float(r.pilot_nu[0]), "pitch_rad": float(r.pilot_nu[1]),
                  "omega_khz": np.asarray(r.pilot_nu[2:6]).tolist()},
        "tau_nm": np.asarray(r.tau_nm).tolist(),
        "mi": {"roll_rad": float(r.mi_stage1[0]), "pitch_rad": float(r.mi_stage1[1]),
               "omega_khz": np.asarray(r.mi_stage1[2:6]).tolist()},
        "blend": {**blend_fields(r), "lambda_held": bool(r.lam_held)},
        "solver": {"prep_ms": r.prep_s * 1e3, "feedback_ms": r.feedback_s * 1e3,
                   "total_ms": (r.prep_s + r.feedback_s) * 1e3, **_solver_counts(r)},
        "clearance_m": float(min(r.clearance_m, NO_OBSTACLES_CLEARANCE_M)),
        "collided": bool(r.collided),
        "safety": {"mode": r.safety_mode, "tube_rows": int(r.tube_rows), "tube_active": int(r.tube_active),
                   "slack_m": float(r.tube_slack_m)},
    }
