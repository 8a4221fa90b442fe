"""The streaming summary against a direct numpy reduction of the same steps.

The accumulator keeps no steps (a service flies for hours); every figure is
checked against an independent whole-array computation.  Tolerances: sums
accumulated step by step differ from numpy's pairwise sums by rounding only
(rel 1e-12 over a few thousand steps); timing quantiles come from an HDR
histogram at 3 significant digits, so they are within 0.1 % of numpy's
(nearest-rank vs interpolated percentiles differ by less than that here,
since the synthetic timings are dense).
"""

from __future__ import annotations

import dataclasses
import json
import math
import tracemalloc

import numpy as np
import pytest

from minmpc.proto.logschema import validate_summary
from minmpc.summary import BOUND_TOLERANCE_FRACTION, BOUNDARY_BINS, StepRecord, SummaryAccumulator, summarize

R = 0.175
DT = 0.015
OMEGA_MIN, OMEGA_MAX, TAU_MAX = 0.0, 0.09, 0.1285
BOUNDS = {"omega_min_khz": OMEGA_MIN, "omega_max_khz": OMEGA_MAX, "tau_max_nm": TAU_MAX}  # Table II


def _records(n: int, seed: int = 3) -> list[StepRecord]:
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        xi = np.zeros(16)
        xi[0:3] = rng.normal(0.0, 0.1, 3)
        xi[12:16] = 0.0655 + rng.normal(0.0, 1e-3, 4)
        out.append(StepRecord(
            t_s=k * DT, xi=xi, ref_pos_m=rng.normal(0.0, 0.02, 3), pilot_nu=rng.normal(0.0, 0.1, 6),
            tau_nm=rng.normal(0.09, 0.01, 4), mi_stage1=rng.normal(0.0, 0.1, 6), lam=float(rng.uniform(0, 1)),
            d_res_m=0.0, d_max_m=float(rng.uniform(0.0, 0.2)) if k else 0.0, d_sat_m=0.0,
            prep_s=float(rng.lognormal(np.log(3e-4), 0.2)), feedback_s=float(rng.lognormal(np.log(2e-3), 0.2)),
            qp_status="ok", qp_iter=int(rng.integers(3, 8)), failures=k // 1000, overruns=k // 2000,
            clearance_m=float(rng.uniform(0.5, 3.0)), collided=(k == 1234)))
    return out


def _reference(recs: list[StepRecord]) -> dict:
    """The same figures from whole arrays (the pre-streaming definition)."""
    pos = np.array([r.xi[0:3] for r in recs])
    dev = np.linalg.norm(pos - np.array([r.ref_pos_m for r in recs]), axis=1)
    att = np.array([r.pilot_nu[0:2] for r in recs])
    mi = np.array([r.mi_stage1[0:2] for r in recs])
    far = np.array([r.d_max_m for r in recs]) <= 0.5 * R
    far[0] = False
    rti = np.array([r.prep_s + r.feedback_s for r in recs]) * 1e3
    return {
        "max_deviation_m": dev.max(), "fraction_outside_tube": np.mean(dev > R),
        "lambda_mean": np.mean([r.lam for r in recs]), "lambda_min": np.min([r.lam for r in recs]),
        "rotor_speed_max_khz": np.max([r.xi[12:16] for r in recs]),
        "torque_abs_max_nm": np.abs([r.tau_nm for r in recs]).max(),
        "rms_deviation_m": np.sqrt(np.mean(dev ** 2)),
        "attitude_rms_rad": np.sqrt(np.mean(np.sum(att ** 2, axis=1))),
        "attitude_rate_rms_radps": np.sqrt(np.mean(np.sum((np.diff(att, axis=0) / DT) ** 2, axis=1))),
        "far_steps": int(far.sum()),
        "attitude_rms_diff_rad": np.sqrt(np.mean(np.sum((mi[far] - att[far]) ** 2, axis=1))),
        "qp_iter_mean": np.mean([r.qp_iter for r in recs]),
        "rti": {"median": np.median(rti), "p90": np.percentile(rti, 90), "p99": np.percentile(rti, 99),
                "max": rti.max()},
        "min_clearance_m": np.min([r.clearance_m for r in recs]),
    }


def test_streaming_summary_equals_the_whole_array_reduction():
    recs = _records(5000)
    s = summarize(recs, pilot="novice", scenario="synthetic", mode="inproc", blend=True, tube_radius_m=R,
                  wall_s=15.0, **BOUNDS)
    ref = _reference(recs)
    for key in ("max_deviation_m", "fraction_outside_tube", "lambda_mean", "lambda_min", "rotor_speed_max_khz",
                "torque_abs_max_nm"):
        assert s[key] == pytest.approx(ref[key], rel=1e-12), key
    for key in ("rms_deviation_m", "attitude_rms_rad", "attitude_rate_rms_radps"):
        assert s["pilot_metrics"][key] == pytest.approx(ref[key], rel=1e-12), key
    assert s["follow"]["steps"] == ref["far_steps"] > 1000
    assert s["follow"]["attitude_rms_diff_rad"] == pytest.approx(ref["attitude_rms_diff_rad"], rel=1e-12)
    assert s["qp_iter"]["mean"] == pytest.approx(ref["qp_iter_mean"], rel=1e-12)
    assert s["min_obstacle_clearance_m"] == pytest.approx(ref["min_clearance_m"], rel=1e-12)
    assert s["collided"] is True and s["solver_failures"] == 4 and s["overruns"] == 2
    assert s["steps"] == 5000 and s["duration_s"] == pytest.approx(5000 * DT, rel=1e-12)
    assert s["realtime_factor"] == pytest.approx(5000 * DT / 15.0, rel=1e-12)
    for q in ("median", "p90", "p99"):
        assert s["rti_ms"][q] == pytest.approx(ref["rti"][q], rel=1e-3), q
    assert s["rti_ms"]["max"] == pytest.approx(ref["rti"]["max"], rel=1e-12)  # the max is kept exactly


def test_accumulator_memory_does_not_grow_with_steps():
    """20,000 more steps (5 simulated minutes) must not grow the accumulator's memory.

    tracemalloc counts Python allocations only; the step records themselves are
    created and dropped inside the loop, so what stays is the accumulator's.
    """
    recs = _records(200)
    acc = SummaryAccumulator(tube_radius_m=R, **BOUNDS)
    for r in recs:
        acc.add(r)
    tracemalloc.start()
    try:
        base, _ = tracemalloc.get_traced_memory()
        for i in range(20_000):
            acc.add(recs[i % 200])
        grown, _ = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    print(f"accumulator growth over 20,000 steps: {grown - base} bytes")
    assert grown - base < 4096  # a kept list of steps would be > 1 MB


def test_accumulator_rejects_bad_timings_and_empty_runs():
    acc = SummaryAccumulator(tube_radius_m=R, **BOUNDS)
    with pytest.raises(ValueError, match="no steps recorded"):
        acc.result(pilot="p", scenario="s", mode="inproc", blend=True, wall_s=1.0)
    bad = _records(1)[0]
    with pytest.raises(ValueError, match=r"StepRecord.prep_s must be finite"):
        acc.add(StepRecord(**{**bad.__dict__, "prep_s": float("nan")}))
    assert acc.steps == 0  # nothing half-added
    acc.add(bad)
    assert acc.result(pilot="p", scenario="s", mode="inproc", blend=True, wall_s=1.0)["steps"] == 1


def test_skill_metrics_equal_a_direct_computation():
    recs = _records(3000, seed=11)
    s = summarize(recs, pilot="novice", scenario="synthetic", mode="inproc", blend=True, tube_radius_m=R,
                  wall_s=1.0, **BOUNDS)
    sk = s["skill"]
    lam = np.array([r.lam for r in recs])
    below = lam < 0.5
    # takeovers: maximal runs of True, found from the edges of the padded boolean series
    edges = np.flatnonzero(np.diff(np.r_[0, below.astype(int), 0]))
    starts, ends = edges[0::2], edges[1::2]
    assert sk["takeover_count"] == len(starts) > 100
    assert sk["takeover_time_s"] == pytest.approx(below.sum() * DT, rel=1e-12)
    assert sk["takeover_longest_s"] == pytest.approx((ends - starts).max() * DT, rel=1e-12)
    om = np.array([r.pilot_nu[2] for r in recs])
    assert sk["thrust_rate_rms_khzps"] == pytest.approx(np.sqrt(np.mean((np.diff(om) / DT) ** 2)), rel=1e-12)
    ref = _reference(recs)
    assert sk["input_smoothness_radps"] == pytest.approx(ref["attitude_rate_rms_radps"], rel=1e-12)
    assert sk["tracking_rms_m"] == pytest.approx(ref["rms_deviation_m"], rel=1e-12)
    assert sk["tracking_max_m"] == pytest.approx(ref["max_deviation_m"], rel=1e-12)
    assert sk["time_inside_tube_fraction"] == pytest.approx(1 - ref["fraction_outside_tube"], rel=1e-12)
    assert sk["time_inside_tube_s"] == pytest.approx((1 - ref["fraction_outside_tube"]) * 3000 * DT, rel=1e-12)
    validate_summary({**s, "outcome": "completed"})


def test_streaming_bins_and_bounds_equal_the_whole_array_reduction():
    recs = _records(5000, seed=5)
    s = summarize(recs, pilot="novice", scenario="synthetic", mode="inproc", blend=True, tube_radius_m=R,
                  wall_s=1.0, **BOUNDS)
    dev = np.array([np.linalg.norm(r.xi[0:3] - r.ref_pos_m) for r in recs]) / R
    mi = np.array([r.mi_stage1[0:2] for r in recs])
    pil = np.array([r.pilot_nu[0:2] for r in recs])
    bins = s["follow"]["by_boundary_distance"]
    assert [b["deviation_fraction_lo"] for b in bins] == list(BOUNDARY_BINS[:-1])
    assert [b["deviation_fraction_hi"] for b in bins] == [0.25, 0.5, 0.75, 1.0, None]
    for b, lo, hi in zip(bins, BOUNDARY_BINS[:-1], BOUNDARY_BINS[1:]):
        sel = (dev >= lo) & (dev < hi)
        assert b["steps"] == int(sel.sum()) > 100
        ratio = np.sqrt(np.mean(np.sum(mi[sel] ** 2, axis=1)) / np.mean(np.sum(pil[sel] ** 2, axis=1)))
        assert b["magnitude_ratio"] == pytest.approx(ratio, rel=1e-12)
        corr = np.corrcoef(mi[sel].ravel(), pil[sel].ravel())[0, 1]
        assert b["correlation"] == pytest.approx(corr, rel=1e-9, abs=1e-12)
    om = np.array([r.xi[12:16] for r in recs])
    tau = np.abs(np.array([r.tau_nm for r in recs]))
    tol = BOUND_TOLERANCE_FRACTION
    bd = s["bounds"]
    assert bd["rotor_speed_max_fraction"] == pytest.approx(om.max() / OMEGA_MAX, rel=1e-12)
    assert bd["torque_abs_max_fraction"] == pytest.approx(tau.max() / TAU_MAX, rel=1e-12)
    at_tau = (tau >= TAU_MAX * (1 - 2 * tol)).any(axis=1)
    assert bd["torque_at_bound_fraction"] == pytest.approx(at_tau.mean(), rel=1e-12)
    assert bd["rotor_at_bound_fraction"] == 0.0  # hover ± 1e-3 kHz: far from both bounds


def _rec(k: int, *, pilot_att=(0.1, -0.05), mi_att=(0.05, -0.025), dev_fraction=0.1, lam=0.9, held=False,
         omega=0.0655, tau=0.09, d_max=0.0) -> StepRecord:
    xi = np.zeros(16)
    xi[0] = dev_fraction * R  # the reference is at the origin: deviation = dev_fraction * r
    xi[12:16] = omega
    return StepRecord(
        t_s=k * DT, xi=xi, ref_pos_m=np.zeros(3), pilot_nu=np.array([*pilot_att, 0.0655, 0.0655, 0.0655, 0.0655]),
        tau_nm=np.full(4, tau), mi_stage1=np.array([*mi_att, 0.0655, 0.0655, 0.0655, 0.0655]), lam=lam,
        d_res_m=d_max, d_max_m=d_max, d_sat_m=0.0, prep_s=1e-3, feedback_s=1e-3, qp_status="ok", qp_iter=1,
        failures=0, overruns=0, clearance_m=1.0, collided=False, lam_held=held)


def _summary(recs: list[StepRecord]) -> dict:
    s = summarize(recs, pilot="p", scenario="s", mode="inproc", blend=True, tube_radius_m=R, wall_s=1.0, **BOUNDS)
    s["outcome"] = "completed"
    validate_summary(s)
    json.dumps(s, allow_nan=False)  # strict JSON: no NaN anywhere
    return s


def test_boundary_bins_known_answers():
    rng = np.random.default_rng(7)
    recs = []
    for k in range(40):  # bin [0, .25): MI = 0.5 pilot -> ratio 0.5, correlation 1
        p = rng.normal(0.0, 0.1, 2)
        recs.append(_rec(len(recs), pilot_att=p, mi_att=0.5 * p, dev_fraction=0.1))
    for k in range(30):  # bin [.5, .75): MI = -2 pilot -> ratio 2, correlation -1
        p = rng.normal(0.0, 0.1, 2)
        recs.append(_rec(len(recs), pilot_att=p, mi_att=-2.0 * p, dev_fraction=0.6))
    for k in range(5):  # bin [.75, 1): the pilot holds neutral sticks -> no ratio, no correlation
        recs.append(_rec(len(recs), pilot_att=(0.0, 0.0), mi_att=(0.01 * k, 0.0), dev_fraction=0.8))
    recs.append(_rec(len(recs), pilot_att=(0.2, 0.0), mi_att=(0.05, 0.0), dev_fraction=1.5))  # outside, 1 step
    recs.append(_rec(len(recs), pilot_att=(0.2, 0.0), mi_att=(0.05, 0.0), dev_fraction=1.0))  # the edge: outside
    recs.append(_rec(len(recs), pilot_att=(9.0, 9.0), mi_att=(-9.0, 9.0), dev_fraction=0.1, held=True))  # left out
    b0, b1, b2, b3, b4 = _summary(recs)["follow"]["by_boundary_distance"]
    assert b0["steps"] == 40 and b0["magnitude_ratio"] == pytest.approx(0.5, rel=1e-12)
    assert b0["correlation"] == pytest.approx(1.0, abs=1e-12)
    assert b1 == {"deviation_fraction_lo": 0.25, "deviation_fraction_hi": 0.5, "steps": 0, "mi_attitude_rms_rad": None,
                  "pilot_attitude_rms_rad": None, "magnitude_ratio": None, "correlation": None}
    assert b2["steps"] == 30 and b2["magnitude_ratio"] == pytest.approx(2.0, rel=1e-12)
    assert b2["correlation"] == pytest.approx(-1.0, abs=1e-12)
    assert b3["steps"] == 5 and b3["pilot_attitude_rms_rad"] == 0.0
    assert b3["magnitude_ratio"] is None and b3["correlation"] is None  # zero pilot input: undefined, not NaN
    assert b4["steps"] == 2 and b4["deviation_fraction_hi"] is None
    assert b4["magnitude_ratio"] == pytest.approx(0.25, rel=1e-12)
    assert b4["correlation"] == pytest.approx(1.0, abs=1e-12)  # (0.2, 0), (0.05, 0) twice: proportional


def test_boundary_bin_with_one_step_has_no_correlation():
    b0 = _summary([_rec(0, dev_fraction=0.0)])["follow"]["by_boundary_distance"][0]
    assert b0["steps"] == 1 and b0["magnitude_ratio"] == pytest.approx(0.5, rel=1e-12)
    assert b0["correlation"] is None


def test_bounds_known_answers():
    tol = BOUND_TOLERANCE_FRACTION
    span = OMEGA_MAX - OMEGA_MIN
    recs = [
        _rec(0, omega=OMEGA_MAX),                                # exactly at Ω̄: counts
        _rec(1, omega=OMEGA_MAX - 0.9 * tol * span),             # inside the tolerance: counts
        _rec(2, omega=OMEGA_MAX - 1.1 * tol * span),             # just outside it: does not
        _rec(3, omega=OMEGA_MIN),                                # at the lower bound: counts
        _rec(4, tau=-TAU_MAX),                                   # exactly at -τ̄: counts
        _rec(5, tau=TAU_MAX * (1 - 2 * tol * 0.9)),              # within 0.5 % of the range 2 τ̄: counts
        _rec(6, tau=TAU_MAX * (1 - 2 * tol * 1.1)),              # does not
        _rec(7),                                                 # hover: neither
    ]
    b = _summary(recs)["bounds"]
    assert b["omega_min_khz"] == OMEGA_MIN and b["omega_max_khz"] == OMEGA_MAX and b["tau_max_nm"] == TAU_MAX
    assert b["tolerance_fraction"] == tol
    assert b["rotor_at_bound_fraction"] == 3 / 8
    assert b["torque_at_bound_fraction"] == 2 / 8
    assert b["rotor_speed_max_fraction"] == 1.0
    assert b["torque_abs_max_fraction"] == 1.0


def test_accumulator_validates_the_bounds():
    with pytest.raises(ValueError, match=r"SummaryAccumulator omega_max_khz must be finite and > 0, got 0.0"):
        SummaryAccumulator(tube_radius_m=R, omega_min_khz=0.0, omega_max_khz=0.0, tau_max_nm=TAU_MAX)
    with pytest.raises(ValueError, match=r"SummaryAccumulator tau_max_nm must be finite and > 0, got nan"):
        SummaryAccumulator(tube_radius_m=R, omega_min_khz=0.0, omega_max_khz=OMEGA_MAX, tau_max_nm=math.nan)
    with pytest.raises(ValueError, match=r"SummaryAccumulator omega_min_khz must lie in \[0, omega_max_khz=0.09\)"):
        SummaryAccumulator(tube_radius_m=R, omega_min_khz=0.09, omega_max_khz=OMEGA_MAX, tau_max_nm=TAU_MAX)


def test_held_steps_do_not_set_lambda_min():
    recs = [_rec(k, lam=0.5, held=True) for k in range(4)]
    recs += [_rec(4 + k, lam=0.8 + 0.01 * k, d_max=0.01) for k in range(6)]
    s = _summary(recs)
    assert s["lambda_min"] == pytest.approx(0.8, rel=1e-15)
    assert s["lambda_initial_hold"] == {"steps": 4, "lambda": 0.5}
    assert s["lambda_mean"] == pytest.approx(np.mean([r.lam for r in recs]), rel=1e-12)  # every step
    assert s["follow"]["steps"] == 6  # held steps have no residual: not "far from the tube"
    assert s["follow"]["by_boundary_distance"][0]["steps"] == 6
    # a blended step below the hold is the minimum, as it should be
    s = _summary([*recs, _rec(10, lam=0.3)])
    assert s["lambda_min"] == 0.3
    # nothing blended (a run shorter than the hold): no minimum to report, and still strict JSON
    s = _summary(recs[:3])
    assert s["lambda_min"] is None and s["lambda_initial_hold"] == {"steps": 3, "lambda": 0.5}
    # no hold (e.g. no blending): the minimum over every step
    s = _summary([dataclasses.replace(r, lam_held=False) for r in recs])
    assert s["lambda_min"] == 0.5 and s["lambda_initial_hold"] == {"steps": 0, "lambda": None}
