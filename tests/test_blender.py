"""Tests of the PH blender (Section III.D, eqs 5-8) against a 50-digit mpmath reference."""

from __future__ import annotations

import math
import warnings

import mpmath as mp
import numpy as np
import pytest

import minmpc.service.blender as blender_mod
from minmpc.service.blender import (
    BlendResult,
    Blender,
    BlenderSettings,
    PhBlender,
    edge_taper,
    one_minus_ph_index,
    ph_index,
    residual_distance,
    richards_saturation,
)

# 50 digits: the reference forms 1 + ζ e with ζ e ~ 1e-12, which costs ~12
# digits, and 1 − λ ~ 1e-16 costs ~16; either way > 30 correct digits remain,
# so the reference is exact for comparisons at the 1e-16 level.
mp.mp.dps = 50

S = BlenderSettings()
R, MU1, MU2, TH2, ZETA = S.radius_m, S.mu1, S.mu2, S.theta2, S.zeta
EPS = np.finfo(np.float64).eps  # 2.22e-16, one ulp at 1

# Tolerances.
# * Compensated-double path: eq 7 ends in exp(−y) with y = log1p(ζe^a)/ζ ≈ e^a,
#   which turns the relative error of y (a few ulp from exp/log1p/÷ζ) into a
#   relative error y times larger; for Table II y ≤ e^{θ2 μ2 r} ≈ 18, so the
#   bound is ≈ 18 · 2-3 ulp ≈ 1e-14 (measured 3.5e-15, ~26 ulp).
# * Extended path (x86-64 long double, 11 extra bits): that amplification stays
#   below double resolution and only the final rounding is left: ≤ 2 ulp
#   (measured 0.5 ulp), i.e. "full double precision".
TOL_DOUBLE_PATH = 1e-14
TOL_EXTENDED_ULP = 2.0
# eq 8 on a given double d_sat: a handful of roundings (±, ×, sqrt, ÷): 4 ulp.
TOL_EQ8_REL = 4 * EPS
# eq 7 → eq 8 end to end: d_sat's error is propagated with the condition
# number s²/λ² of λ (≈ 44 at d_max = r, where y is small and d_sat is near
# 0.5 ulp) and with factor 2 into 1 − λ ≈ s²/2 (where y, hence d_sat's error, is
# largest); both stay under 1e-14.
TOL_CHAIN_REL = 1e-14


def _mpf(x: float) -> mp.mpf:
    return mp.mpf(float(x))  # exact conversion of the double


def ref_dsat(d: float, r=R, mu1=MU1, mu2=MU2, theta2=TH2, zeta=ZETA) -> mp.mpf:
    """Eq 7 as printed, at 50 digits, with the double parameters taken exactly."""
    r, mu1, mu2, theta2, zeta = map(_mpf, (r, mu1, mu2, theta2, zeta))
    return mu1 * r / (1 + zeta * mp.exp(-theta2 * (_mpf(d) - mu2 * r))) ** (1 / zeta)


def ref_lam(dsat: mp.mpf, r=R) -> mp.mpf:
    r = _mpf(r)
    return mp.sqrt(r * r - dsat * dsat) / r


def naive_dsat(d):
    """Eq 7 typed in literally: 1 + ζe rounds away most digits of ζe."""
    return MU1 * R / (1.0 + ZETA * np.exp(-TH2 * (d - MU2 * R))) ** (1.0 / ZETA)


def rel_err(values, refs) -> float:
    return float(max(abs((_mpf(v) - q) / q) for v, q in zip(values, refs)))


def ulp_err(values, refs) -> float:
    return float(max(abs(_mpf(v) - q) / _mpf(np.spacing(float(v))) for v, q in zip(values, refs)))


@pytest.fixture(scope="module")
def grid():
    """2001 uniform points on [0, r] plus the neighbours of both endpoints."""
    d = np.concatenate([
        np.linspace(0.0, R, 2001),
        [np.nextafter(0.0, 1.0), 1e-300, np.nextafter(R, 0.0)],
    ])
    d.sort()
    dsat_ref = [ref_dsat(x) for x in d]
    lam_ref = [ref_lam(q) for q in dsat_ref]
    return d, dsat_ref, lam_ref


# --------------------------------------------------------------------------- eq 7


def test_saturation_matches_mpmath_on_dense_grid(grid):
    d, dsat_ref, _ = grid
    dsat = richards_saturation(d, R, MU1, MU2, TH2, ZETA)
    assert isinstance(dsat, np.ndarray) and dsat.dtype == np.float64 and dsat.shape == d.shape
    assert rel_err(dsat, dsat_ref) <= TOL_DOUBLE_PATH
    if blender_mod._EXTENDED_DTYPE is not None:
        assert ulp_err(dsat, dsat_ref) <= TOL_EXTENDED_ULP


def test_double_fallback_path_matches_mpmath(grid):
    # Platforms without an extended long double take this path; test it here too.
    d, dsat_ref, _ = grid
    dsat = blender_mod._saturation_double(d, R, MU1, MU2, TH2, ZETA)
    assert rel_err(dsat, dsat_ref) <= TOL_DOUBLE_PATH


def test_naive_formula_is_far_off(grid):
    """Why the implementation is not the textbook expression: at ζ = 1e-13 it is wrong at 1e-3."""
    d, dsat_ref, _ = grid
    naive_err = rel_err(naive_dsat(d), dsat_ref)
    ours_err = rel_err(richards_saturation(d, R, MU1, MU2, TH2, ZETA), dsat_ref)
    assert naive_err > 1e-4
    assert naive_err > 1e8 * ours_err


def test_scalar_and_numpy_scalar_inputs_give_python_float():
    for x in (0.1, np.float64(0.1), np.float32(0.1), 0):
        v = richards_saturation(x, R, MU1, MU2, TH2, ZETA)
        assert type(v) is float
    vec = richards_saturation(np.array([0.0, 0.1, R]), R, MU1, MU2, TH2, ZETA)
    for x, v in zip([0.0, 0.1, R], vec):
        assert v == richards_saturation(x, R, MU1, MU2, TH2, ZETA)


def test_value_at_radius_is_close_to_mu1_r():
    # Fig. 2: d_sat(r) ≈ μ1 r. Exactly, (1 + ζx)^(-1/ζ) ∈ [e^{-x}, 1] with
    # x = e^{-θ2 (1 − μ2) r}, so 0 < 1 − d_sat(r)/(μ1 r) <= x (≈ 1.2e-3 here).
    x = math.exp(-TH2 * (1 - MU2) * R)
    dsat_r = richards_saturation(R, R, MU1, MU2, TH2, ZETA)
    assert abs(_mpf(dsat_r) / ref_dsat(R) - 1) <= TOL_DOUBLE_PATH
    assert 0.0 < 1.0 - dsat_r / (MU1 * R) <= x
    assert dsat_r == pytest.approx(0.17304471522286993, rel=1e-15)


def test_monotone_and_strictly_interior_on_grid():
    # The uniform grid only: the extra points next to 0 and r map to the same
    # doubles as the endpoints, so strict monotonicity cannot hold there.
    d = np.linspace(0.0, R, 2001)
    dsat = richards_saturation(d, R, MU1, MU2, TH2, ZETA)
    lam = ph_index(dsat, R)
    oml = one_minus_ph_index(dsat, R)
    assert np.all(np.diff(dsat) > 0)
    assert np.all(dsat > 0) and np.all(dsat < MU1 * R)
    # λ is decreasing; on the first grid points it is 1 − 1 ulp, so it can only
    # be non-increasing in double, while 1 − λ stays strictly increasing.
    assert np.all(np.diff(lam) <= 0) and lam[-1] < lam[0]
    assert np.all(np.diff(oml) > 0)
    # Raw eq 8 happens to stay below 1 for Table II (1 − λ(0) ≈ 1.3e-16 > ulp/2);
    # the blender clamp is what guarantees it in general.
    assert np.all(lam > 0) and np.all(lam < 1)
    assert np.all(oml > 0) and np.all(oml < 1)


def test_overflow_regime_is_graceful_and_accurate():
    # ζ e^a overflows for a ≳ 709 in double: the softplus branch must take over
    # without warnings and still give y = log1p(ζ e^a)/ζ to full precision.
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for zeta in (1.0, 0.5, 1e-3, 1e-13):
            for a in (700.0, 709.5, 800.0, 5e3, 1e6, 1e300):
                y = blender_mod._richards_exponent(np.array(a), zeta)
                ref = mp.log1p(_mpf(zeta) * mp.exp(_mpf(a))) / _mpf(zeta)
                if ref > np.finfo(np.float64).max:
                    assert float(y) == math.inf, (zeta, a)  # exp(-inf) = 0: the right limit
                else:
                    assert abs(_mpf(float(y)) / ref - 1) <= 4 * EPS, (zeta, a)
        # Extreme growth rates drive d_sat to its limit 0 (underflow) quietly,
        # on both evaluation paths.
        assert richards_saturation(0.0, R, MU1, MU2, 1e6, 1.0) == 0.0
        assert richards_saturation(0.0, R, MU1, MU2, 1e300, 1e-13) == 0.0
        assert float(blender_mod._saturation_double(np.array(0.0), R, MU1, MU2, 1e6, 1.0)) == 0.0
        # Far beyond the lag phase e^a underflows and d_sat tends to μ1 r.
        assert richards_saturation(1e3, R, MU1, MU2, TH2, ZETA) == MU1 * R


def test_logistic_shape_matches_mpmath():
    # ζ = 1 (logistic) exercises a regime where ζ e^a is O(1), not tiny.
    d = np.linspace(0.0, R, 101)
    refs = [ref_dsat(x, zeta=1.0) for x in d]
    assert rel_err(richards_saturation(d, R, MU1, MU2, TH2, 1.0), refs) <= 4 * EPS
    assert rel_err(blender_mod._saturation_double(d, R, MU1, MU2, TH2, 1.0), refs) <= 8 * EPS


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, -1e-3])
def test_saturation_rejects_bad_distance(bad):
    with pytest.raises(ValueError, match="d_max_m must"):
        richards_saturation(bad, R, MU1, MU2, TH2, ZETA)
    with pytest.raises(ValueError, match="d_max_m must"):
        richards_saturation(np.array([0.1, bad]), R, MU1, MU2, TH2, ZETA)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"r": 0.0}, "r must"),
        ({"mu1": 1.0}, "mu1 must"),
        ({"mu2": 0.0}, "mu2 must"),
        ({"theta2": -1.0}, "theta2 must"),
        ({"zeta": 0.0}, "zeta must"),
        ({"zeta": 1.5}, "zeta must"),
        ({"zeta": math.nan}, "zeta must"),
    ],
)
def test_saturation_rejects_bad_parameters(kwargs, match):
    params = {"r": R, "mu1": MU1, "mu2": MU2, "theta2": TH2, "zeta": ZETA} | kwargs
    with pytest.raises(ValueError, match=match):
        richards_saturation(0.1, **params)


# --------------------------------------------------------------------------- eq 8


def test_ph_index_matches_mpmath_on_same_input(grid):
    d, _, _ = grid
    dsat = richards_saturation(d, R, MU1, MU2, TH2, ZETA)
    lam = ph_index(dsat, R)
    oml = one_minus_ph_index(dsat, R)
    lam_ref = [ref_lam(_mpf(x)) for x in dsat]
    assert rel_err(lam, lam_ref) <= TOL_EQ8_REL
    assert rel_err(oml, [1 - q for q in lam_ref]) <= TOL_EQ8_REL


def test_ph_index_end_to_end_matches_mpmath(grid):
    d, _, lam_ref = grid
    dsat = richards_saturation(d, R, MU1, MU2, TH2, ZETA)
    assert rel_err(ph_index(dsat, R), lam_ref) <= TOL_CHAIN_REL
    assert rel_err(one_minus_ph_index(dsat, R), [1 - q for q in lam_ref]) <= TOL_CHAIN_REL


def test_one_minus_lambda_by_subtraction_loses_all_digits(grid):
    # For small residuals 1 − λ ≈ 1e-16: subtracting from 1 leaves no correct digit.
    d, _, lam_ref = grid
    dsat = richards_saturation(d[:1], R, MU1, MU2, TH2, ZETA)
    by_subtraction = 1.0 - ph_index(dsat, R)
    assert rel_err(by_subtraction, [1 - lam_ref[0]]) > 0.1
    assert rel_err(one_minus_ph_index(dsat, R), [1 - lam_ref[0]]) <= TOL_CHAIN_REL


def test_lambda_at_radius_is_sqrt_one_minus_mu1_squared():
    # With d_sat(r) ∈ [μ1 r (1 − x), μ1 r] (see test_value_at_radius_is_close_to_mu1_r),
    # eq 8 bounds λ(r) between sqrt(1 − μ1²) and sqrt(1 − μ1²(1 − x)²).
    x = math.exp(-TH2 * (1 - MU2) * R)
    lo, hi = math.sqrt(1 - MU1**2), math.sqrt(1 - (MU1 * (1 - x)) ** 2)
    lam_r = ph_index(richards_saturation(R, R, MU1, MU2, TH2, ZETA), R)
    assert lo <= lam_r <= hi
    assert hi - lo < 0.01  # the band is tight enough to pin the value
    assert abs(_mpf(lam_r) / ref_lam(ref_dsat(R)) - 1) <= TOL_CHAIN_REL
    assert lam_r == pytest.approx(0.14906801991430085, rel=1e-14)


def test_ph_index_endpoints_and_validation():
    assert ph_index(0.0, R) == 1.0 and one_minus_ph_index(0.0, R) == 0.0
    assert ph_index(R, R) == 0.0 and one_minus_ph_index(R, R) == 1.0
    assert ph_index(0.6 * R, R) == pytest.approx(0.8, rel=1e-15)
    assert one_minus_ph_index(0.6 * R, R) == pytest.approx(0.2, rel=1e-15)
    for bad in (math.nan, math.inf, -1e-9, R * (1 + 1e-12)):
        with pytest.raises(ValueError, match="d_sat_m must"):
            ph_index(bad, R)
        with pytest.raises(ValueError, match="d_sat_m must"):
            one_minus_ph_index(bad, R)
    with pytest.raises(ValueError, match="r must"):
        ph_index(0.1, 0.0)


# --------------------------------------------------------------------------- eq 5 / eq 6


def _trajectory(rows: int = 51) -> tuple[np.ndarray, np.ndarray]:
    t = np.linspace(0.0, 0.75, rows)
    ref = np.column_stack([np.cos(t), np.sin(t), 1.0 + 0.1 * t])
    return ref.copy(), ref


def test_residual_uses_rows_zero_to_nb_inclusive():
    nb = S.virtual_horizon
    pred, ref = _trajectory()
    pred[:nb + 1] += np.array([0.01, 0.0, 0.0])  # 1 cm everywhere inside the horizon
    pred[nb + 1] += np.array([3.0, 4.0, 0.0])     # 5 m just outside: must be ignored
    assert residual_distance(pred, ref, nb) == pytest.approx(0.01, rel=1e-12)
    pred[nb] += np.array([0.0, 0.0, 0.2])          # at row N_b it counts
    assert residual_distance(pred, ref, nb) == pytest.approx(math.hypot(0.01, 0.2), rel=1e-12)


def test_residual_virtual_horizon_zero_and_length_requirements():
    pred, ref = _trajectory(rows=3)
    pred[1] += 1.0
    assert residual_distance(pred, ref, 0) == 0.0
    assert residual_distance(pred, ref, 1) == pytest.approx(math.sqrt(3.0))
    # Lengths may differ; only N_b + 1 rows of each are needed.
    assert residual_distance(pred[:2], ref, 1) == pytest.approx(math.sqrt(3.0))
    with pytest.raises(ValueError, match=r"pred_pos_m has 2 rows .* N_b \+ 1 = 3"):
        residual_distance(pred[:2], ref, 2)
    with pytest.raises(ValueError, match=r"ref_pos_m has 3 rows .* N_b \+ 1 = 4"):
        residual_distance(np.zeros((5, 3)), ref, 3)
    with pytest.raises(ValueError, match=r"shape \(M, 3\)"):
        residual_distance(np.zeros((5, 2)), np.zeros((5, 2)), 1)
    with pytest.raises(ValueError, match=r"shape \(M, 3\)"):
        residual_distance(np.zeros(3), np.zeros(3), 0)
    for bad_nb in (-1, 1.0, True):
        with pytest.raises(ValueError, match="virtual_horizon must"):
            residual_distance(pred, ref, bad_nb)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_residual_rejects_non_finite(bad):
    pred, ref = _trajectory()
    pred_bad = pred.copy()
    pred_bad[30, 2] = bad  # even outside the virtual horizon: a diverged plan
    with pytest.raises(ValueError, match=r"pred_pos_m contains non-finite values \(first at row 30\)"):
        residual_distance(pred_bad, ref, S.virtual_horizon)
    ref_bad = ref.copy()
    ref_bad[0, 0] = bad
    with pytest.raises(ValueError, match="ref_pos_m contains non-finite"):
        residual_distance(pred, ref_bad, S.virtual_horizon)


# --------------------------------------------------------------------------- PhBlender


def test_blender_initial_and_protocol():
    b = PhBlender()
    assert isinstance(b, Blender)
    init = b.initial()
    assert init == BlendResult(lam=0.5, one_minus_lam=0.5, d_res_m=0.0, d_max_m=0.0, d_sat_m=0.0)
    assert b.last == init and b.steps == 0
    assert PhBlender(BlenderSettings(lambda_initial=0.25)).initial().one_minus_lam == 0.75


def test_blender_step_applies_eqs_5_to_8():
    b = PhBlender()
    pred, ref = _trajectory()
    pred[4] += np.array([0.0, 0.06, 0.08])  # residual 0.1 m at stage 4
    res = b.step(pred, ref)
    assert res.d_res_m == pytest.approx(0.1, rel=1e-12)
    assert res.d_max_m == res.d_res_m
    dsat_ref = ref_dsat(res.d_max_m)
    lam_ref = ref_lam(dsat_ref)
    assert abs(_mpf(res.d_sat_m) / dsat_ref - 1) <= TOL_DOUBLE_PATH
    assert abs(_mpf(res.lam) / lam_ref - 1) <= TOL_CHAIN_REL
    assert abs(_mpf(res.one_minus_lam) / (1 - lam_ref) - 1) <= TOL_CHAIN_REL
    assert res.lam == pytest.approx(0.3919608225740258, rel=1e-9)
    assert b.last is res and b.steps == 1


def test_blender_caps_at_radius_eq6():
    b = PhBlender()
    pred, ref = _trajectory()
    pred[2] += np.array([2.0, 0.0, 0.0])
    far = b.step(pred, ref)
    assert far.d_res_m == pytest.approx(2.0) and far.d_max_m == R
    pred2, _ = _trajectory()
    pred2[2] += np.array([R, 0.0, 0.0])
    at_r = b.step(pred2, ref)
    # Anything beyond r is indistinguishable from r itself.
    assert at_r.lam == far.lam and at_r.d_sat_m == far.d_sat_m
    assert far.lam == pytest.approx(0.14906801991430085, rel=1e-14)


def test_blender_clamps_to_open_interval():
    b = PhBlender()
    pred, ref = _trajectory()
    res = b.step(pred, ref)  # zero residual: raw λ = 1 − 1 ulp, clamped to ceil
    assert res.d_res_m == 0.0
    assert res.lam == S.lambda_ceil and 0.0 < res.lam < 1.0
    assert res.one_minus_lam == 1.0 - S.lambda_ceil and res.lam + res.one_minus_lam == 1.0
    # A tight floor is reached at d_max = r: λ(r) ≈ 0.149 < 0.2.
    low = PhBlender(BlenderSettings(lambda_floor=0.2, lambda_ceil=0.8))
    pred[1] += 1.0
    res = low.step(pred, ref)
    assert res.lam == 0.2 and res.one_minus_lam == 0.8


def test_blender_reset():
    b = PhBlender()
    pred, ref = _trajectory()
    pred[3] += 0.05
    first = b.step(pred, ref)
    assert b.last.lam != 0.5
    b.reset()
    assert b.last == b.initial() and b.steps == 0
    assert b.step(pred, ref) == first  # no hidden state beyond the bookkeeping


def test_blender_rejects_non_finite_prediction():
    b = PhBlender()
    pred, ref = _trajectory()
    pred[0, 1] = math.nan
    with pytest.raises(ValueError, match="pred_pos_m contains non-finite"):
        b.step(pred, ref)
    assert b.steps == 0 and b.last == b.initial()


# --------------------------------------------------------------------------- settings


def test_settings_defaults_are_table_ii():
    assert (S.radius_m, S.virtual_horizon, S.mu1, S.mu2, S.theta2, S.zeta) == (
        0.175, 10, 0.99, 0.3, 55.0, 1e-13)
    assert S.lambda_initial == 0.5 and 0 < S.lambda_floor < S.lambda_ceil < 1
    assert S.lambda_initial_hold_steps == 3  # measured on helix-novice (the field's docstring)


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("radius_m", 0.0),
        ("radius_m", -0.1),
        ("radius_m", math.inf),
        ("virtual_horizon", -1),
        ("virtual_horizon", 2.0),
        ("virtual_horizon", True),
        ("mu1", 0.0),
        ("mu1", 1.0),
        ("mu1", math.nan),
        ("mu2", 0.0),
        ("mu2", -0.3),
        ("theta2", 0.0),
        ("theta2", math.inf),
        ("zeta", 0.0),
        ("zeta", 1.0000001),
        ("lambda_initial", 0.0),
        ("lambda_initial", 1.0),
        ("lambda_initial_hold_steps", 0),
        ("lambda_initial_hold_steps", -3),
        ("lambda_initial_hold_steps", 2.0),
        ("lambda_initial_hold_steps", True),
        ("lambda_floor", 0.0),
        ("lambda_ceil", 1.0),
        ("lambda_ceil", 1e-13),  # below the default floor
    ],
)
def test_settings_validation_names_the_field(field, value):
    with pytest.raises(ValueError, match=f"BlenderSettings.{field} must"):
        BlenderSettings(**{field: value})


def test_settings_initial_must_lie_within_clamp():
    with pytest.raises(ValueError, match=r"BlenderSettings.lambda_initial must lie in \[lambda_floor"):
        BlenderSettings(lambda_floor=0.6, lambda_ceil=0.9)


def test_settings_accepts_numpy_int_and_edge_values():
    s = BlenderSettings(virtual_horizon=np.int64(0), zeta=1.0, lambda_initial_hold_steps=np.int32(1))
    assert type(s.virtual_horizon) is int and s.virtual_horizon == 0
    assert type(s.lambda_initial_hold_steps) is int and s.lambda_initial_hold_steps == 1


def test_settings_hold_steps_message():
    with pytest.raises(ValueError, match=r"BlenderSettings.lambda_initial_hold_steps must be an integer >= 1, "
                                         r"got 0"):
        BlenderSettings(lambda_initial_hold_steps=0)


def test_validate_horizon():
    S.validate_horizon(50)
    S.validate_horizon(10)
    with pytest.raises(ValueError, match="BlenderSettings.virtual_horizon .* must not exceed"):
        S.validate_horizon(9)
    for bad in (0, 2.5, True):
        with pytest.raises(ValueError, match="prediction horizon N"):
            S.validate_horizon(bad)


# --------------------------------------------------------------------------- the safety layer's λ taper


def test_edge_taper_is_one_inside_zero_at_the_edge_smooth_and_monotone():
    """edge_taper (safety modes tube/taper): 1 up to start·r, 0 at r, a C¹ smoothstep between."""
    start = 0.6
    assert edge_taper(0.0, R, start) == 1.0
    assert edge_taper(start * R, R, start) == 1.0
    assert edge_taper(R, R, start) == 0.0
    assert edge_taper(2 * R, R, start) == 0.0  # (eq 6 caps d_max at r; beyond stays 0)
    assert edge_taper(0.8 * R, R, start) == pytest.approx(0.5, abs=1e-12)  # the midpoint of a smoothstep
    d = np.linspace(0.0, R, 2001)
    f = np.array([edge_taper(x, R, start) for x in d])
    assert np.all(np.diff(f) <= 0.0)
    # slope continuous at both joints: the one-sided difference quotients vanish there (smoothstep's
    # slope is 6 s (1 - s) / ((1 - start) r): at h = 1e-7 m from a joint it is ~1e-5 per m)
    h = 1e-7
    for joint in (start * R, R):
        assert abs(edge_taper(joint - h, R, start) - edge_taper(joint, R, start)) / h < 1e-4
        assert abs(edge_taper(min(joint + h, R), R, start) - edge_taper(joint, R, start)) / h < 1e-4
    # the tapered λ at the edge: eq 8's 0.149 there (Table II) becomes 0
    lam_edge = float(ph_index(richards_saturation(R, R, MU1, MU2, TH2, ZETA), R))
    assert lam_edge == S.lambda_at_edge and 0.14 < lam_edge < 0.15
    assert lam_edge * edge_taper(R, R, start) == 0.0


@pytest.mark.parametrize("args, match", [
    ((-0.01, R, 0.6), "edge_taper: d_max_m must be finite and >= 0"),
    ((math.nan, R, 0.6), "edge_taper: d_max_m"),
    ((0.1, 0.0, 0.6), "edge_taper: radius_m must be > 0"),
    ((0.1, R, 1.0), r"edge_taper: start_fraction must lie in \[0, 1\)"),
])
def test_edge_taper_refuses_bad_arguments(args, match):
    with pytest.raises(ValueError, match=match):
        edge_taper(*args)
