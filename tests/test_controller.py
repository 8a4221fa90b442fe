"""Tests of the mixed-initiative controller (service/controller.py): Problem 1, eq (2a) and Table II.

Cost of eq (2a) in the controller's normalized outputs: stage weights
((1-λ) Q_η, λ Q_ν, (1-λ) Q_e, (1-λ) R) and terminal ((1-λ) Q_ηN, λ Q_νN, (1-λ) Q_eN),
with positions divided by eta_scale_m (0.175 m), the human attitude by
attitude_scale_rad (25 deg), rotor speeds by Ω̄ = 0.09 kHz and torques by
τ̄ = 0.1285 N*m.  The Table II numbers are typed again here so the tests do not
trust the defaults.  Every numeric tolerance carries a comment with its reason.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from minmpc.model import NU, NX, QuadrotorModel, StateIndex, hover_state
from minmpc.ocp import OcpSettings, SolveStatus
from minmpc.service.controller import MiSettings, MiWeights, MixedInitiativeController, mi_cost

MODEL = QuadrotorModel()
P = MODEL.params
N = 50
OMEGA_MAX = 0.09  # kHz
TAU_MAX = 0.1285  # N*m

# Table II (scaled variables)
Q_ETA = np.array([100.0, 100.0, 200.0])
Q_NU = np.array([800.0] * 6)
Q_E = np.array([10.0, 3.0, 3.0, 3.0, 3.0, 3.0, 10.0])
R = np.array([70.0] * 4)
ETA_SCALE = 0.175  # m, the tube radius r
ATT_SCALE = math.radians(25.0)  # rad, full stick tilt

# a few ulps: the controller multiplies by precomputed 1/s^2 and then by λ, the
# test divides; the orders of the floating-point operations differ
ULPS = 4e-16


@pytest.fixture(scope="module")
def ctrl() -> MixedInitiativeController:
    # deadline_s = inf: the wall clock must not turn an OK step into an OVERRUN on a loaded machine
    return MixedInitiativeController(MODEL, MiSettings(ocp=OcpSettings(deadline_s=math.inf))).build()


def expected_weights(lam: float, oml: float | None = None):
    oml = 1.0 - lam if oml is None else oml
    nu_scale = np.array([ATT_SCALE**2, ATT_SCALE**2, 1.0, 1.0, 1.0, 1.0])
    stage = np.concatenate([oml * Q_ETA / ETA_SCALE**2, lam * Q_NU / nu_scale, oml * Q_E, oml * R])
    term = np.concatenate([oml * Q_ETA / ETA_SCALE**2, lam * Q_NU / nu_scale, oml * Q_E])
    return stage, term


# ----------------------------------------------------------------------------- weights


@pytest.mark.parametrize("lam", [1e-6, 0.1, 0.5, 0.9, 1 - 1e-9])
def test_weights_are_table_ii_blended_by_lambda(ctrl, lam):
    stage, term = ctrl.weights(lam)
    assert stage.shape == (20,) and term.shape == (16,)
    es, et = expected_weights(lam)
    np.testing.assert_allclose(stage, es, rtol=ULPS, atol=0)
    np.testing.assert_allclose(term, et, rtol=ULPS, atol=0)


def test_weights_exact_numbers_at_lambda_half(ctrl):
    stage, term = ctrl.weights(0.5)
    # 0.5 * 100 / 0.175^2 = 1632.65..., 0.5 * 800 / (25 deg)^2 = 2100.996..., 0.5 * 800 for the rotors
    pos = np.array([1632.6530612244899, 1632.6530612244899, 3265.3061224489797])
    att = 400.0 / ATT_SCALE**2
    assert att == pytest.approx(2100.99606, abs=1e-5)
    np.testing.assert_allclose(stage[0:3], pos, rtol=ULPS, atol=0)
    np.testing.assert_allclose(stage[3:5], [att, att], rtol=ULPS, atol=0)
    np.testing.assert_array_equal(stage[5:9], [400.0] * 4)
    np.testing.assert_array_equal(stage[9:16], [5.0, 1.5, 1.5, 1.5, 1.5, 1.5, 5.0])
    np.testing.assert_array_equal(stage[16:20], [35.0] * 4)
    np.testing.assert_array_equal(term, stage[:16])  # M is L without the input term (Table II terminal = stage)


def test_weights_one_minus_lambda_override(ctrl):
    lam, oml = 1.0 - 1e-12, 1e-12  # the blender passes 1 - λ without cancellation
    stage, term = ctrl.weights(lam, one_minus_lam=oml)
    es, et = expected_weights(lam, oml)
    np.testing.assert_allclose(stage, es, rtol=ULPS, atol=0)
    np.testing.assert_allclose(term, et, rtol=ULPS, atol=0)
    assert stage[0] == pytest.approx(1e-12 * 100 / ETA_SCALE**2, rel=ULPS)


def test_weights_follow_custom_scales_and_weights():
    w = MiWeights(q_eta=(1.0, 2.0, 3.0), r=(5.0, 6.0, 7.0, 8.0))
    s = MiSettings(weights=w, eta_scale_m=0.5, attitude_scale_rad=0.2, h_scale=(2.0,) * 7)
    c = MixedInitiativeController(MODEL, s)  # weights() does not need build()
    stage, term = c.weights(0.25)
    np.testing.assert_allclose(stage[0:3], 0.75 * np.array([1.0, 2.0, 3.0]) / 0.25, rtol=ULPS)
    np.testing.assert_allclose(stage[3:5], 0.25 * 800.0 / 0.04, rtol=ULPS)
    np.testing.assert_allclose(stage[9:16], 0.75 * Q_E / 4.0, rtol=ULPS)
    np.testing.assert_allclose(stage[16:20], 0.75 * np.array([5.0, 6.0, 7.0, 8.0]), rtol=ULPS)
    np.testing.assert_allclose(term[0:3], 0.75 * Q_ETA / 0.25, rtol=ULPS)  # terminal q_eta kept its default


# ----------------------------------------------------------------------------- cost structure and references


def test_mi_cost_selects_eta_nu_h_and_inputs():
    c = mi_cost()
    assert c.cx.shape == (20, NX) and c.cu.shape == (20, NU) and c.cx_terminal.shape == (16, NX)
    xi = np.arange(NX, dtype=float) + 1.0
    u = np.array([-1.0, -2.0, -3.0, -4.0])
    y = c.cx @ xi + c.cu @ u
    # η = (x, y, z); ν = (φ, θ, Ω1..Ω4); h = (ψ, v_b, ω) (eq 14); then u
    np.testing.assert_array_equal(y, [1, 2, 3, 4, 5, 13, 14, 15, 16, 6, 7, 8, 9, 10, 11, 12, -1, -2, -3, -4])
    np.testing.assert_array_equal(c.cx_terminal @ xi, y[:16])
    assert c.names[:3] == ("x", "y", "z") and c.names[-1] == "tau4" and len(c.names_terminal) == 16


def test_references_layout(ctrl):
    t = np.arange(N + 1)
    eta = np.stack([0.1 * t, -0.2 * t, 1.0 + 0.01 * t], axis=1)
    nu = np.array([0.1, -0.2, 0.06, 0.07, 0.08, 0.09])
    yref, yN = ctrl.references(eta, nu)
    assert yref.shape == (N, 20) and yN.shape == (16,)
    np.testing.assert_array_equal(yref[:, 0:3], eta[:N])
    np.testing.assert_array_equal(yN[0:3], eta[N])
    # ZOH of the pilot input over the horizon (Assumption 1), Ω scaled by Ω̄
    np.testing.assert_allclose(yref[:, 3:9], np.tile([0.1, -0.2, 0.06 / 0.09, 0.07 / 0.09, 0.08 / 0.09, 1.0],
                                                     (N, 1)), rtol=1e-15, atol=0)
    np.testing.assert_allclose(yN[3:9], yref[0, 3:9], rtol=0, atol=0)
    np.testing.assert_array_equal(yref[:, 9:16], 0.0)  # eʳ = 0 (eq 15)
    np.testing.assert_array_equal(yN[9:16], 0.0)
    # input reference: the hover torque (documented deviation from uᵀRu; see the module docstring)
    np.testing.assert_allclose(yref[:, 16:20], P.tau_hover_nm / TAU_MAX, rtol=1e-15, atol=0)


def test_references_zero_input_reference():
    c = MixedInitiativeController(MODEL, MiSettings(input_reference="zero"))
    yref, _ = c.references(np.zeros((N + 1, 3)), np.zeros(6))
    np.testing.assert_array_equal(yref[:, 16:20], 0.0)  # literal uᵀ R u of eq (2a)


def test_references_shape_errors(ctrl):
    with pytest.raises(ValueError, match="eta_ref_m must have shape"):
        ctrl.references(np.zeros((N, 3)), np.zeros(6))
    with pytest.raises(ValueError, match="nu_ref must have shape"):
        ctrl.references(np.zeros((N + 1, 3)), np.zeros(4))


# ----------------------------------------------------------------------------- hover


@pytest.mark.parametrize("lam", [0.1, 0.5, 0.9])
def test_hover_is_a_fixed_point(ctrl, lam):
    """Hover at the reference with the pilot asking for hover: zero residuals, the QP returns the guess."""
    pos = np.array([0.3, -0.2, 1.0])
    xi = hover_state(P, pos_m=pos)
    nu = np.array([0.0, 0.0, *([P.omega_hover_khz] * 4)])
    ctrl.initialize(xi)
    ctrl.prepare()
    r = ctrl.feedback(xi, lam, np.tile(pos, (N + 1, 1)), nu)
    assert r.status is SolveStatus.OK
    # τ_hov = C_D Ω_hov² + d Ω_hov with Ω_hov = sqrt(m g / 4 C_T) (Table I)
    omega_hov = math.sqrt(1.04 * 9.81 / (4 * 595.0))
    tau_hov = 10.0 * omega_hov**2 + 0.5 * omega_hov
    assert P.tau_hover_nm == pytest.approx(tau_hov, rel=1e-15)
    # the hover trajectory is an exact KKT point with zero cost; HPIPM returns it
    # to its 1e-6 scaled tolerance, i.e. 1.3e-7 N*m: 1e-6 N*m as asked
    print(f"\n[hover λ={lam}] max|τ - τ_hov| = {np.max(np.abs(r.tau_nm - tau_hov)):.2e} N*m")
    np.testing.assert_allclose(r.tau_nm, tau_hov, rtol=0, atol=1e-6)
    # and the whole predicted trajectory stays at hover (1e-6 scaled tolerance,
    # Ω in kHz scaled by 0.09 -> 1e-7 kHz; positions and the rest in SI units)
    np.testing.assert_allclose(r.x_pred, np.tile(xi, (N + 1, 1)), rtol=0, atol=1e-6)


def test_hover_with_zero_input_reference_pulls_torque_down():
    """The literal uᵀRu (input_reference="zero") fights gravity: the first torque is below τ_hov."""
    c = MixedInitiativeController(MODEL, MiSettings(ocp=OcpSettings(deadline_s=math.inf, horizon_steps=10),
                                                    input_reference="zero")).build()
    xi = hover_state(P)
    c.initialize(xi)
    r = c.feedback(xi, 0.5, np.zeros((11, 3)), np.array([0.0, 0.0, *([P.omega_hover_khz] * 4)]))
    assert r.status is SolveStatus.OK
    assert np.all(r.tau_nm < P.tau_hover_nm - 1e-4)  # clearly below: 1e-4 N*m is 100x the QP tolerance


def test_lambda_moves_the_solution_towards_the_pilot(ctrl):
    """λ -> 1 favours νʳ, λ -> 0 favours ηʳ: the predicted roll follows the pilot's φ more at λ = 0.9."""
    xi = hover_state(P)
    nu = np.array([0.2, 0.0, *([P.omega_hover_khz] * 4)])  # pilot rolls 0.2 rad, task says "stay put"
    rolls = {}
    for lam in (0.1, 0.9):
        ctrl.initialize(xi)
        for _ in range(10):  # converge the SQP at the fixed state (no shift)
            ctrl.prepare()
            r = ctrl.feedback(xi, lam, np.zeros((N + 1, 3)), nu)
            assert r.status is SolveStatus.OK
        rolls[lam] = float(np.mean(r.x_pred[:, StateIndex.ROLL]))
    assert rolls[0.9] > rolls[0.1] + 0.01  # 0.01 rad: far above numerical noise, a clear ordering


# ----------------------------------------------------------------------------- validation


@pytest.mark.parametrize("lam", [0.0, 1.0, -0.1, 1.1, math.nan, math.inf])
def test_lambda_outside_open_interval_is_refused(ctrl, lam):
    xi = hover_state(P)
    ctrl.initialize(xi)
    with pytest.raises(ValueError, match="strictly inside"):
        ctrl.feedback(xi, lam, np.zeros((N + 1, 3)), np.zeros(6))


@pytest.mark.parametrize("oml", [0.0, 1.0, -1e-3, math.nan])
def test_one_minus_lambda_outside_open_interval_is_refused(ctrl, oml):
    xi = hover_state(P)
    ctrl.initialize(xi)
    with pytest.raises(ValueError, match="strictly inside"):
        ctrl.feedback(xi, 0.5, np.zeros((N + 1, 3)), np.zeros(6), one_minus_lam=oml)


def test_non_finite_state_is_refused(ctrl):
    xi = hover_state(P)
    ctrl.initialize(xi)
    bad = xi.copy()
    bad[StateIndex.OMEGA.start] = math.nan
    with pytest.raises(ValueError, match="NaN or Inf"):
        ctrl.feedback(bad, 0.5, np.zeros((N + 1, 3)), np.zeros(6))


@pytest.mark.parametrize("field, value", [
    ("input_reference", "ones"),
    ("eta_scale_m", 0.0), ("eta_scale_m", -0.175), ("eta_scale_m", math.nan), ("eta_scale_m", math.inf),
    ("attitude_scale_rad", 0.0), ("attitude_scale_rad", math.nan),
    ("h_scale", (1.0,) * 6), ("h_scale", (1.0,) * 6 + (0.0,)), ("h_scale", (1.0,) * 6 + (math.nan,)),
])
def test_mi_settings_validation(field, value):
    with pytest.raises(ValueError, match=f"MiSettings.{field}"):
        MiSettings(**{field: value})


@pytest.mark.parametrize("field, value", [
    ("q_eta", (100.0, 100.0)), ("q_eta", (100.0, 0.0, 200.0)), ("q_nu", (800.0,) * 5),
    ("q_nu", (800.0,) * 5 + (math.nan,)), ("q_e", (1.0,) * 8), ("r", (70.0, 70.0, 70.0, -1.0)),
    ("r", (70.0, 70.0, 70.0, math.inf)), ("q_eta_terminal", ()), ("q_nu_terminal", (800.0,) * 7),
    ("q_e_terminal", (10.0,) * 6 + (0.0,)),
])
def test_mi_weights_validation(field, value):
    with pytest.raises(ValueError, match=f"MiWeights.{field}"):
        MiWeights(**{field: value})


def test_defaults_are_table_ii():
    w = MiWeights()
    assert w.q_eta == (100.0, 100.0, 200.0) == w.q_eta_terminal
    assert w.q_nu == (800.0,) * 6 == w.q_nu_terminal
    assert w.q_e == (10.0, 3.0, 3.0, 3.0, 3.0, 3.0, 10.0) == w.q_e_terminal
    assert w.r == (70.0,) * 4
    s = MiSettings()
    assert s.eta_scale_m is None and s.attitude_scale_rad == ATT_SCALE and s.input_reference == "hover"
    assert s.ocp == OcpSettings() and s.ocp.horizon_steps == 50


def test_controller_exposes_the_ocp(ctrl):
    assert ctrl.horizon_steps == N
    assert ctrl.counters is ctrl.ocp.counters
    xi = hover_state(P, pos_m=np.array([1.0, 2.0, 3.0]))
    ctrl.initialize(xi)
    np.testing.assert_array_equal(ctrl.predicted_positions(), np.tile([1.0, 2.0, 3.0], (N + 1, 1)))
    assert ctrl.with_settings(eta_scale_m=0.3).eta_scale_m == 0.3 and ctrl.settings.eta_scale_m is None
    assert ctrl.eta_scale_m == 0.175  # Table II's r


def test_feedback_phase_is_timed_from_the_state_in_including_references_and_weights(ctrl, monkeypatch):
    """feedback_s runs from the call (state and input in) to the result: building the references and the
    weights belongs to the feedback phase.  A 20 ms delay injected into references() must show in
    feedback_s; sleep never returns early, so ``>=`` cannot fail by noise."""
    import time

    pos = np.array([0.3, -0.2, 1.0])
    xi = hover_state(P, pos_m=pos)
    nu = np.array([0.0, 0.0, *([P.omega_hover_khz] * 4)])
    ctrl.initialize(xi)
    ctrl.prepare()
    inner = ctrl.references
    monkeypatch.setattr(ctrl, "references", lambda *a: (time.sleep(0.02), inner(*a))[1])
    r = ctrl.feedback(xi, 0.5, np.tile(pos, (N + 1, 1)), nu)
    assert r.feedback_s >= 0.02
    ctrl.prepare()
    t0 = time.perf_counter()
    time.sleep(0.01)  # a caller that started the phase earlier passes its start
    r = ctrl.feedback(xi, 0.5, np.tile(pos, (N + 1, 1)), nu, t_start_s=t0)
    assert r.feedback_s >= 0.03


def test_the_position_scale_is_the_tube_radius_whatever_r_is():
    """A unit position error is the tube boundary (paper IV.A.1's normalization): the position weights go as
    1/r², with r the blender's (the scenario's [blender].radius_m, or MI_R live through MiStep.set_blender);
    an explicit eta_scale_m stays fixed whatever r is."""
    from minmpc.service.blender import BlenderSettings, PhBlender
    from minmpc.service.mistep import MiStep
    from minmpc.sim.scenario import builtin_scenario, load_scenario

    def w_eta(c):
        return c.weights(0.5)[0][:3]

    base = MixedInitiativeController(MODEL, MiSettings(ocp=OcpSettings(deadline_s=math.inf)))
    wide = MixedInitiativeController(MODEL, MiSettings(ocp=OcpSettings(deadline_s=math.inf)), tube_radius_m=0.35)
    np.testing.assert_allclose(w_eta(wide), w_eta(base) / 4.0, rtol=1e-15)  # (0.175 / 0.35)²
    sc = load_scenario(builtin_scenario("helix-novice"))
    step = MiStep(wide, PhBlender(BlenderSettings(radius_m=0.175)), sc.reference, sc.world)
    assert wide.eta_scale_m == 0.175  # the blender's r, not the constructor's
    step.set_blender(BlenderSettings(radius_m=0.5))
    assert wide.eta_scale_m == 0.5
    np.testing.assert_allclose(w_eta(wide), w_eta(base) * (0.175 / 0.5) ** 2, rtol=1e-15)
    fixed = MixedInitiativeController(MODEL, MiSettings(eta_scale_m=0.2))
    fixed.set_tube_radius(0.9)
    assert fixed.eta_scale_m == 0.2
    with pytest.raises(ValueError, match="tube radius must be a positive number of metres"):
        fixed.set_tube_radius(0.0)
