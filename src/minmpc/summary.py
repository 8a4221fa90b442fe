"""Run summaries: the paper's claims as numbers, computed from per-step records.

Every scenario run (in process now, SITL later) collects the same
:class:`StepRecord` per controller step and reduces them here, so both modes
report identical figures.  Definitions:

* ``max_deviation_m`` / ``fraction_outside_tube``: ‖p − pʳ(t)‖ at each step,
  and the fraction of steps where it exceeds r (eq 3);
* ``min_obstacle_clearance_m``: smallest obstacle clearance (vehicle radius
  already subtracted; 1e9 when the world has no obstacles);
* ``lambda_mean`` / ``lambda_min``: the PH index over the run;
* ``rti_ms``: prep + feedback wall time of the MI controller per step;
* ``follow``: "where the tube is far, the MI commands follow the pilot".  Over
  the steps with d_max ≤ ``follow_dmax_fraction`` · r we compare the MI
  controller's predicted stage-1 attitude with the pilot's (φ_h, θ_h):
  ``attitude_rms_diff_rad`` against the pilot's own ``pilot_attitude_rms_rad``
  and their ratio ``relative_attitude_diff`` (0 = identical, 1 = as large as
  the pilot's input itself);
* ``pilot_metrics``: the pilot's own figures in this run: RMS deviation from
  the reference, RMS of its attitude inputs and of their rate of change.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from minmpc.proto.logschema import NO_OBSTACLES_CLEARANCE_M

SUMMARY_SCHEMA_VERSION = 1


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


def _stats_ms(values_s: np.ndarray) -> dict[str, float]:
    ms = np.asarray(values_s, float) * 1e3
    if ms.size == 0:
        return {"median": 0.0, "p90": 0.0, "p99": 0.0, "max": 0.0}
    return {"median": float(np.median(ms)), "p90": float(np.percentile(ms, 90)),
            "p99": float(np.percentile(ms, 99)), "max": float(np.max(ms))}


def summarize(records: list[StepRecord], *, pilot: str, scenario: str, mode: str, blend: bool,
              tube_radius_m: float, wall_s: float, follow_dmax_fraction: float = 0.5) -> dict:
    """Reduce a run to the summary dict of ``proto/schemas/summary.schema.json``."""
    if not records:
        raise ValueError("summarize(): no steps recorded")
    dt = records[1].t_s - records[0].t_s if len(records) > 1 else 0.015
    pos = np.array([r.xi[0:3] for r in records])
    ref = np.array([r.ref_pos_m for r in records])
    dev = np.linalg.norm(pos - ref, axis=1)
    omega = np.array([r.xi[12:16] for r in records])
    tau = np.array([r.tau_nm for r in records])
    lam = np.array([r.lam for r in records])
    prep = np.array([r.prep_s for r in records])
    fb = np.array([r.feedback_s for r in records])
    iters = np.array([r.qp_iter for r in records])
    pilot_att = np.array([r.pilot_nu[0:2] for r in records])
    mi_att = np.array([r.mi_stage1[0:2] for r in records])
    dmax = np.array([r.d_max_m for r in records])
    clear = np.array([r.clearance_m for r in records])
    duration = records[-1].t_s - records[0].t_s + dt

    far = dmax <= follow_dmax_fraction * tube_radius_m
    far[0] = False  # the first step has no previous solution: d fields are 0 by convention
    follow: dict[str, float] = {"dmax_fraction": follow_dmax_fraction, "steps": float(np.sum(far))}
    if np.any(far):
        diff = np.sqrt(np.mean(np.sum((mi_att[far] - pilot_att[far]) ** 2, axis=1)))
        prms = np.sqrt(np.mean(np.sum(pilot_att[far] ** 2, axis=1)))
        follow.update(attitude_rms_diff_rad=float(diff), pilot_attitude_rms_rad=float(prms),
                      relative_attitude_diff=float(diff / prms) if prms > 0 else 0.0)
    rate = np.diff(pilot_att, axis=0) / dt if len(records) > 1 else np.zeros((1, 2))
    pilot_metrics = {
        "rms_deviation_m": float(np.sqrt(np.mean(dev ** 2))),
        "attitude_rms_rad": float(np.sqrt(np.mean(np.sum(pilot_att ** 2, axis=1)))),
        "attitude_rate_rms_radps": float(np.sqrt(np.mean(np.sum(rate ** 2, axis=1)))),
    }
    return {
        "schema_version": SUMMARY_SCHEMA_VERSION,
        "pilot": pilot,
        "scenario": scenario,
        "mode": mode,
        "blend": blend,
        "duration_s": float(duration),
        "steps": len(records),
        "max_deviation_m": float(dev.max()),
        "fraction_outside_tube": float(np.mean(dev > tube_radius_m)),
        "min_obstacle_clearance_m": float(min(np.min(clear), NO_OBSTACLES_CLEARANCE_M)),
        "collided": bool(any(r.collided for r in records)),
        "lambda_mean": float(lam.mean()),
        "lambda_min": float(lam.min()),
        "rotor_speed_max_khz": float(omega.max()),
        "rotor_speed_min_khz": float(omega.min()),
        "torque_abs_max_nm": float(np.abs(tau).max()),
        "rti_ms": _stats_ms(prep + fb),
        "prep_ms": _stats_ms(prep),
        "feedback_ms": _stats_ms(fb),
        "qp_iter": {"mean": float(iters.mean()), "max": int(iters.max())},
        "solver_failures": int(records[-1].failures),
        "overruns": int(records[-1].overruns),
        "tube_radius_m": float(tube_radius_m),
        "realtime_factor": float(duration / wall_s) if wall_s > 0 else 0.0,
        "pilot_metrics": pilot_metrics,
        "follow": follow,
    }


def step_message(k: int, r: StepRecord) -> dict:
    """The per-step log message of ``proto/schemas/step.schema.json``."""
    xi = r.xi
    return {
        "schema_version": 1,
        "t_s": float(r.t_s),
        "step": int(k),
        "pos_m": xi[0:3].tolist(),
        "euler_rad": xi[3:6].tolist(),
        "vel_body_mps": xi[6:9].tolist(),
        "rate_body_radps": xi[9:12].tolist(),
        "omega_khz": xi[12:16].tolist(),
        "ref_pos_m": np.asarray(r.ref_pos_m).tolist(),
        "deviation_m": float(np.linalg.norm(xi[0:3] - r.ref_pos_m)),
        "pilot": {"roll_rad": float(r.pilot_nu[0]), "pitch_rad": float(r.pilot_nu[1]),
                  "omega_khz": np.asarray(r.pilot_nu[2:6]).tolist()},
        "tau_nm": np.asarray(r.tau_nm).tolist(),
        "mi": {"roll_rad": float(r.mi_stage1[0]), "pitch_rad": float(r.mi_stage1[1]),
               "omega_khz": np.asarray(r.mi_stage1[2:6]).tolist()},
        "blend": {"lambda": float(r.lam), "d_res_m": float(r.d_res_m), "d_max_m": float(r.d_max_m),
                  "d_sat_m": float(r.d_sat_m)},
        "solver": {"prep_ms": r.prep_s * 1e3, "feedback_ms": r.feedback_s * 1e3,
                   "total_ms": (r.prep_s + r.feedback_s) * 1e3, "qp_status": r.qp_status,
                   "qp_iter": int(r.qp_iter), "failures": int(r.failures), "overruns": int(r.overruns)},
        "clearance_m": float(min(r.clearance_m, NO_OBSTACLES_CLEARANCE_M)),
        "collided": bool(r.collided),
    }
