"""Tests of the quadrotor model, eqs (9)-(11) and Table I of Carlos, Franchi, Oriolo (RA-L 2021).

Conventions under test (see src/minmpc/model.py): inertial frame z up, body frame FLU
(x forward, y left, z up), plus configuration (rotor 1 on +x, 2 on +y, 3 on -x,
4 on -y), ZYX Euler angles with R = Rz(psi) Ry(theta) Rx(phi) body -> inertial,
rotor speeds in kHz, inputs are rotor torques in N*m.

Every numeric tolerance carries a comment explaining why it is the right size.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest

from minmpc.model import (
    NU,
    NX,
    QuadrotorModel,
    QuadrotorParams,
    RotorFactor,
    StateIndex,
    hover_state,
    omega_ss_from_thrust,
    thrust_from_omega,
)

# Table I (MikroKopter), typed in again (helpers/eq9.py) so that the tests do not trust the
# defaults of QuadrotorParams.
from helpers.eq9 import (ARM, C_D, C_T, D_ROT, G, J_DIAG, J_M, M, OMEGA_MAX, TAU_MAX, R_np, f_numpy)

I_POS, I_EUL, I_VEL, I_RATE, I_OM = (
    StateIndex.POS,
    StateIndex.EULER,
    StateIndex.VEL_BODY,
    StateIndex.RATE_BODY,
    StateIndex.OMEGA,
)


# --------------------------------------------------------------------------- helpers


@pytest.fixture(scope="module")
def params() -> QuadrotorParams:
    return QuadrotorParams()


@pytest.fixture(scope="module")
def model(params: QuadrotorParams) -> QuadrotorModel:
    return QuadrotorModel(params)


@pytest.fixture(scope="module")
def f(model: QuadrotorModel) -> ca.Function:
    return model.rhs()


def ev(fun: ca.Function, xi: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Evaluate a CasADi (xi, u) -> vector Function numerically, as a flat ndarray."""
    return np.asarray(fun(xi, u), dtype=float).ravel()


def omega_hov_formula() -> float:
    """sqrt(m g / (4 C_T)) straight from Table I, kHz."""
    return math.sqrt(M * G / (4.0 * C_T))


def tau_steady(omega: np.ndarray) -> np.ndarray:
    """Torque that keeps each rotor at constant speed: C_D Omega^2 + d Omega (eq 9, last row = 0)."""
    omega = np.asarray(omega, dtype=float)
    return C_D * omega**2 + D_ROT * omega


def random_state(rng: np.random.Generator, angle: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """A random but physically plausible (xi, tau): |phi|,|theta| <= angle (< pi/2, away from the
    ZYX singularity), any yaw, velocities of a few m/s, rates ~1 rad/s, rotor speeds and torques
    inside the Table II box."""
    xi = np.empty(NX)
    xi[I_POS] = rng.uniform(-3.0, 3.0, 3)
    xi[StateIndex.ROLL] = rng.uniform(-angle, angle)
    xi[StateIndex.PITCH] = rng.uniform(-angle, angle)
    xi[StateIndex.YAW] = rng.uniform(-math.pi, math.pi)
    xi[I_VEL] = rng.uniform(-2.0, 2.0, 3)
    xi[I_RATE] = rng.uniform(-1.5, 1.5, 3)
    xi[I_OM] = rng.uniform(0.02, OMEGA_MAX, 4)
    tau = rng.uniform(-TAU_MAX, TAU_MAX, NU)
    return xi, tau


def inertial_accel_from_rhs(xi: np.ndarray, xi_dot: np.ndarray) -> np.ndarray:
    """p_ddot = d/dt (R v_b) = R (v_b_dot + omega x v_b), using Rdot = R [omega]x."""
    R = R_np(xi[I_EUL])
    return R @ (xi_dot[I_VEL] + np.cross(xi[I_RATE], xi[I_VEL]))


# ------------------------------------------------------------------ 1. hover equilibrium


def test_hover_speed_and_torque_match_table_I(params: QuadrotorParams) -> None:
    # sqrt(1.04*9.81/(4*595)) = sqrt(10.2024/2380) = 0.0654729... kHz; hand value to 6 digits as
    # an anchor independent of any code.
    w = omega_hov_formula()
    assert w == pytest.approx(0.0654729, abs=5e-7)  # 6 printed digits -> half a unit in the last place
    # Both are the same closed form evaluated in double precision: only rounding can differ (~1 ulp).
    assert params.omega_hover_khz == pytest.approx(w, rel=1e-15, abs=0.0)
    tau = C_D * w * w + D_ROT * w
    assert tau == pytest.approx(0.0756, abs=5e-5)  # 0.042867 + 0.032736 = 0.075604 N*m
    assert params.tau_hover_nm == pytest.approx(tau, rel=1e-14, abs=0.0)  # same formula, rounding only
    # Hover torque must be inside the actuator box of Table II, and hover speed below Omega_max.
    assert 0.0 < params.tau_hover_nm < TAU_MAX
    assert 0.0 < params.omega_hover_khz < OMEGA_MAX


@pytest.mark.parametrize(
    "pos, yaw",
    [(None, 0.0), (np.array([1.5, -2.0, 3.0]), 0.0), (np.array([-0.7, 4.2, 1.1]), 1.234), (None, -2.9)],
)
def test_hover_is_an_equilibrium(params: QuadrotorParams, f: ca.Function, pos, yaw: float) -> None:
    xi = hover_state(params, pos, yaw)
    assert xi.shape == (NX,)
    assert np.all(xi[I_OM] == params.omega_hover_khz)
    if pos is not None:
        np.testing.assert_array_equal(xi[I_POS], pos)
    assert xi[StateIndex.YAW] == yaw
    u = np.full(NU, omega_hov_formula() ** 2 * C_D + D_ROT * omega_hov_formula())
    xi_dot = ev(f, xi, u)
    # Every component is a difference of O(10) m/s^2 or O(0.1) N*m terms that cancel exactly in
    # exact arithmetic; double rounding leaves a few ulp of 10 (~2e-15), so 1e-12 is a safe bound
    # that still catches any modelling error (which would show up at >= 1e-4).
    np.testing.assert_allclose(xi_dot, 0.0, rtol=0, atol=1e-12)


# ------------------------------------------------------------------ 2. signs / frames


def _hover_with(params: QuadrotorParams, omega: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    xi = hover_state(params)
    xi[I_OM] = omega
    return xi, tau_steady(omega)


def test_roll_sign_positive_roll_accelerates_towards_minus_y(
    params: QuadrotorParams, model: QuadrotorModel, f: ca.Function
) -> None:
    w0 = params.omega_hover_khz
    # Omega2 > Omega4 with Omega2^2 + Omega4^2 = 2 w0^2: total thrust and the yaw moment (11d) stay
    # at their hover values, so the motion is a pure roll (a plain +-dw would also add C_D*2dw^2 of
    # yaw moment).
    q = 0.05 * w0**2  # kHz^2, ~2.5% speed differential
    omega = np.array([w0, math.sqrt(w0**2 + q), w0, math.sqrt(w0**2 - q)])
    xi, u = _hover_with(params, omega)
    xd = ev(f, xi, u)
    expected_wx_dot = C_T * ARM * (2 * q) / J_DIAG[0]  # eq (11b) / J_xx, ~6.8 rad/s^2
    assert xd[StateIndex.RATE_BODY.start] > 0
    # Single multiply-divide chain, rounding only: relative 1e-12 is generous.
    assert xd[9] == pytest.approx(expected_wx_dot, rel=1e-12)
    assert xd[10] == pytest.approx(0.0, abs=1e-12) and xd[11] == pytest.approx(0.0, abs=1e-12)
    # Integrate 0.2 s; the steady torques keep Omega constant so the roll moment is constant.
    x1 = ev(model.discrete(0.2, 40), xi, u)
    assert x1[StateIndex.ROLL] > 0
    # With omega = (wx, 0, 0), theta = 0: omega x J omega = 0 and phi_dot = wx, so phi(t) is the
    # quadratic 0.5 * wx_dot * t^2 (~0.14 rad), which RK4 integrates exactly: rounding only.
    assert x1[StateIndex.ROLL] == pytest.approx(0.5 * expected_wx_dot * 0.2**2, rel=1e-10)
    assert abs(x1[StateIndex.PITCH]) < 1e-9 and abs(x1[StateIndex.YAW]) < 1e-9  # pure roll motion
    acc = inertial_accel_from_rhs(x1, ev(f, x1, u))
    assert acc[1] < 0  # thrust tilted towards -y
    assert x1[1] < 0  # and the vehicle has already moved towards -y
    assert abs(acc[0]) < 1e-9 and abs(x1[0]) < 1e-9  # nothing along x


def test_pitch_sign_positive_pitch_accelerates_towards_plus_x(
    params: QuadrotorParams, model: QuadrotorModel, f: ca.Function
) -> None:
    # Note: in an FLU body frame a positive rotation about +y (left) tilts the nose DOWN, which is
    # exactly why theta > 0 tilts the thrust towards +x.
    w0 = params.omega_hover_khz
    q = 0.05 * w0**2  # Omega3 > Omega1, balanced in squares as for roll (no yaw moment)
    omega = np.array([math.sqrt(w0**2 - q), w0, math.sqrt(w0**2 + q), w0])
    xi, u = _hover_with(params, omega)
    xd = ev(f, xi, u)
    expected_wy_dot = C_T * ARM * (2 * q) / J_DIAG[1]  # eq (11c) / J_yy
    assert xd[9] == pytest.approx(0.0, abs=1e-12) and xd[11] == pytest.approx(0.0, abs=1e-12)
    assert xd[10] > 0
    assert xd[10] == pytest.approx(expected_wy_dot, rel=1e-12)  # rounding only
    x1 = ev(model.discrete(0.2, 40), xi, u)
    assert x1[StateIndex.PITCH] > 0
    assert x1[StateIndex.PITCH] == pytest.approx(0.5 * expected_wy_dot * 0.2**2, rel=1e-10)  # as for roll
    acc = inertial_accel_from_rhs(x1, ev(f, x1, u))
    assert acc[0] > 0 and x1[0] > 0
    assert abs(acc[1]) < 1e-9 and abs(x1[1]) < 1e-9


def test_yaw_sign_and_magnitude_eq_11d(params: QuadrotorParams, f: ca.Function) -> None:
    w0 = params.omega_hover_khz
    dw = 0.003
    omega = np.array([w0 + dw, w0 - dw, w0 + dw, w0 - dw])  # Omega1 = Omega3 > Omega2 = Omega4
    xi, u = _hover_with(params, omega)
    xd = ev(f, xi, u)
    w2 = omega**2
    expected = C_D * (w2[0] + w2[2] - w2[1] - w2[3]) / J_DIAG[2]
    assert expected > 0
    assert xd[11] > 0
    assert xd[11] == pytest.approx(expected, rel=1e-12)  # rounding only
    # Symmetric differential: no roll / pitch moment, total thrust unchanged to O(dw^2) ->
    # exactly: F = C_T (4 w0^2 + 4 dw^2), so vertical body accel = 4 C_T dw^2 / m.
    assert xd[9] == pytest.approx(0.0, abs=1e-12) and xd[10] == pytest.approx(0.0, abs=1e-12)
    assert xd[8] == pytest.approx(4 * C_T * dw**2 / M, rel=1e-6)  # cancellation of ~10 m/s^2 terms


@pytest.mark.parametrize("angle", [0.05, 0.2, 0.4])
@pytest.mark.parametrize("yaw", [0.0, math.pi / 2, -0.8])
def test_held_tilt_with_compensated_thrust_gives_analytic_horizontal_accel(
    params: QuadrotorParams, f: ca.Function, angle: float, yaw: float
) -> None:
    """Hold roll (or pitch) = angle with thrust m g / cos(angle): vertical accel cancels and the
    horizontal accel is g tan(angle) along the thrust tilt: body -y for roll, body +x for pitch,
    rotated by yaw into the inertial frame."""
    w = params.omega_hover_khz / math.sqrt(math.cos(angle))  # F = 4 C_T w^2 = m g / cos
    tau = tau_steady(np.full(4, w))
    c, s = math.cos(yaw), math.sin(yaw)
    for idx, dir_body in ((StateIndex.ROLL, np.array([0.0, -1.0])), (StateIndex.PITCH, np.array([1.0, 0.0]))):
        xi = hover_state(params, yaw_rad=yaw)
        xi[I_OM] = w
        xi[idx] = angle
        acc = inertial_accel_from_rhs(xi, ev(f, xi, tau))
        horiz = G * math.tan(angle) * np.array([c * dir_body[0] - s * dir_body[1], s * dir_body[0] + c * dir_body[1]])
        # Closed form vs a handful of trig products of O(10) m/s^2: rounding ~1e-14; 1e-11 is safe.
        np.testing.assert_allclose(acc, [horiz[0], horiz[1], 0.0], rtol=0, atol=1e-11)
    # Sanity of the z-up convention: rotors stopped -> free fall at -g along inertial z.
    xi = hover_state(params, yaw_rad=yaw)
    xi[I_OM] = 0.0
    acc = inertial_accel_from_rhs(xi, ev(f, xi, np.zeros(4)))
    np.testing.assert_allclose(acc, [0.0, 0.0, -G], rtol=0, atol=1e-14)


def test_rotation_matrix_roll_tilts_body_z_to_minus_y(params: QuadrotorParams, f: ca.Function) -> None:
    """p_dot = R v_b: a body velocity along +z with a positive roll points partly to -y."""
    phi = 0.3
    xi = hover_state(params)
    xi[StateIndex.ROLL] = phi
    xi[I_VEL] = [0.0, 0.0, 1.0]
    pd = ev(f, xi, tau_steady(xi[I_OM]))[I_POS]
    np.testing.assert_allclose(pd, [0.0, -math.sin(phi), math.cos(phi)], rtol=0, atol=1e-15)


def test_inertial_accel_identity_at_random_states(f: ca.Function) -> None:
    """With eq (9): R (v_b_dot + omega x v_b) = R (F_b/m) - G at ANY state (no aerodynamic drag).
    Checks the coupling of the -S G and -omega x v_b terms with p_dot = S^T v_b."""
    rng = np.random.default_rng(11)
    for _ in range(25):
        xi, tau = random_state(rng, angle=1.3)
        acc = inertial_accel_from_rhs(xi, ev(f, xi, tau))
        fz = C_T * np.sum(xi[I_OM] ** 2)
        expected = R_np(xi[I_EUL]) @ np.array([0.0, 0.0, fz / M]) - np.array([0.0, 0.0, G])
        # Terms are O(10) m/s^2 (gravity, omega x v ~ 3); rounding ~1e-14.  1e-12 catches any
        # missing/sign-flipped term, which would be >= 1e-2.
        np.testing.assert_allclose(acc, expected, rtol=0, atol=1e-12)


def test_inertial_accel_by_finite_differences_along_trajectory(model: QuadrotorModel, f: ca.Function) -> None:
    """p_ddot from a second central difference of p along an accurate RK4 trajectory equals
    R(gamma) (0, 0, F_z/m) - (0, 0, g) evaluated at the middle sample."""
    rng = np.random.default_rng(5)
    h = 5e-4
    step = model.discrete(h, 2)  # RK4 with 0.25 ms substeps: local error ~ (2.5e-4)^5 * |f^(5)| << 1e-12
    for _ in range(5):
        xi0, tau = random_state(rng, angle=0.6)
        x1 = ev(step, xi0, tau)
        x2 = ev(step, x1, tau)
        pdd_fd = (x2[I_POS] - 2 * x1[I_POS] + xi0[I_POS]) / h**2
        fz = C_T * np.sum(x1[I_OM] ** 2)
        expected = R_np(x1[I_EUL]) @ np.array([0.0, 0.0, fz / M]) - np.array([0.0, 0.0, G])
        # Second central difference: truncation h^2/12 |p''''| with |p''''| ~ |d^2/dt^2 (R e3 F/m)|
        # with the 1/J_m rotor (Ω̇ ~ 1 kHz/s, Ω̈ ~ 16 kHz/s² at these states) ~1e4 -> ~2e-4;
        # roundoff eps*|p|/h^2 ~ 1e-16*3/2.5e-7 ~ 1e-9.
        # 2e-3 m/s^2 (1e-4 of the O(10) signal) bounds both; a frame/sign error would be O(1).
        np.testing.assert_allclose(pdd_fd, expected, rtol=0, atol=2e-3)


def test_euler_rate_matrix_is_consistent_with_rotation(f: ca.Function) -> None:
    """Kinematic consistency of E (gamma_dot = E omega) and R: d/dt R(gamma(t)) = R [omega]x."""
    rng = np.random.default_rng(3)
    for _ in range(10):
        xi, tau = random_state(rng, angle=1.2)
        gd = ev(f, xi, tau)[I_EUL]
        eps = 1e-6
        Rd = (R_np(xi[I_EUL] + eps * gd) - R_np(xi[I_EUL] - eps * gd)) / (2 * eps)
        w = xi[I_RATE]
        wx = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
        # Central difference with step 1e-6 on entries of size 1 with |gamma_dot| <~ 5:
        # truncation ~1e-12*125/6, roundoff ~1e-16/1e-6 = 1e-10 -> 1e-8 is a safe bound.
        np.testing.assert_allclose(Rd, R_np(xi[I_EUL]) @ wx, rtol=0, atol=1e-8)


# ------------------------------------------------------------------ 3. Jacobians vs FD


def _fd_jacobian(fun: ca.Function, xi: np.ndarray, u: np.ndarray) -> np.ndarray:
    z = np.concatenate([xi, u])
    n = z.size
    cols = []
    for i in range(n):
        hi = 1e-6 * max(1.0, abs(z[i]))
        zp, zm = z.copy(), z.copy()
        zp[i] += hi
        zm[i] -= hi
        dp = ev(fun, zp[:NX], zp[NX:])
        dm = ev(fun, zm[:NX], zm[NX:])
        cols.append((dp - dm) / (zp[i] - zm[i]))
    return np.stack(cols, axis=1)


def _ad_jacobian(fun: ca.Function) -> ca.Function:
    xi = ca.SX.sym("xi", NX)
    u = ca.SX.sym("u", NU)
    out = fun(xi, u)
    return ca.Function("jac_f", [xi, u], [ca.jacobian(out, ca.vertcat(xi, u))])


@pytest.mark.parametrize("which", ["rhs", "discrete_15ms"])
def test_casadi_jacobian_matches_central_differences(model: QuadrotorModel, which: str) -> None:
    fun = model.rhs() if which == "rhs" else model.discrete(0.015, 1)
    jac = _ad_jacobian(fun)
    rng = np.random.default_rng(2021)
    worst = 0.0
    for _ in range(6):
        xi, tau = random_state(rng, angle=0.8)
        J_ad = np.asarray(jac(xi, tau), dtype=float)
        assert J_ad.shape == (NX, NX + NU)
        J_fd = _fd_jacobian(fun, xi, tau)
        worst = max(worst, float(np.max(np.abs(J_ad - J_fd))))
    print(f"\n[model] {which}: max |J_casadi - J_fd| = {worst:.3e}")  # the figure, with pytest -s
    # Central differences with h = 1e-6*max(1,|z|): truncation h^2/6 |f'''| is ~0 for the
    # quadratic rotor terms and ~1e-12*|f| for the trig terms; roundoff eps*|f|/h with |f| up to
    # ~1e2 (rate derivatives C_T l Omega^2 / J) gives ~2e-8.  So the FD reference is good to
    # ~1e-8 and 1e-6 keeps a 50x margin, while any wrong Jacobian entry differs by >> 1e-6.
    assert worst < 1e-6, f"max |J_casadi - J_fd| = {worst:.3e}"


# ------------------------------------------------------------------ 4. RK4 order


def test_rk4_is_fourth_order(model: QuadrotorModel, params: QuadrotorParams) -> None:
    xi0 = hover_state(params, np.array([0.3, -0.2, 1.0]), 0.4)
    xi0[I_EUL] = [0.2, -0.15, 0.4]
    xi0[I_VEL] = [0.5, -0.3, 0.2]
    xi0[I_RATE] = [0.8, -0.6, 0.3]
    xi0[I_OM] = params.omega_hover_khz * np.array([1.05, 0.97, 1.02, 0.93])
    tau = np.array([0.09, 0.06, 0.10, 0.05])  # off-equilibrium: rotors accelerate / decelerate
    T = 0.3
    # Test grids of 9.4, 4.7 and 2.3 ms: below the 44 ms rotor time constant, where RK4 is in its
    # asymptotic range.  Reference: 4096 RK4 substeps (h = 73 us), evaluated as 16 calls of a
    # 256-substep step to keep the symbolic graph small.  Its error is ~(128/4096)^4 ~ 1e-6 times
    # that of the finest test grid: negligible.
    ref_step = model.discrete(T / 16, 256)
    x_ref = xi0.copy()
    for _ in range(16):
        x_ref = ev(ref_step, x_ref, tau)
    errs = [float(np.max(np.abs(ev(model.discrete(T, n), xi0, tau) - x_ref))) for n in (32, 64, 128)]
    ratios = [errs[0] / errs[1], errs[1] / errs[2]]
    print(f"\n[model] RK4 errors {errs} ratios {ratios}")  # the figures, with pytest -s
    # Smallest error is ~2e-9, far above roundoff (~1e-14), so the ratios are clean: 2^4 = 16 for a
    # 4th-order method, up to higher-order terms (measured ~17.1 and ~16.6).  [12, 20] rejects
    # orders 3 (8) and 5 (32).
    for r in ratios:
        assert 12.0 <= r <= 20.0, f"RK4 error ratios {ratios} (errors {errs})"


def test_discrete_rejects_bad_arguments(model: QuadrotorModel) -> None:
    with pytest.raises(ValueError, match="dt_s"):
        model.discrete(0.0)
    with pytest.raises(ValueError, match="dt_s"):
        model.discrete(float("nan"))
    with pytest.raises(ValueError, match="substeps"):
        model.discrete(0.015, 0)


# ------------------------------------------------------------------ 5. rotor factor (eq 9's last row)

def test_rotor_factor_default_is_one_over_jm_in_khz(params: QuadrotorParams, f: ca.Function) -> None:
    """J_m dΩ_rad/dt = τ − …, with Ω_rad = 1000 Ω_kHz: dΩ/dt = (τ − …) / (1000 J_m) = 12.5 (τ − …)."""
    assert params.rotor_factor is RotorFactor.JM
    assert params.rotor_gain == pytest.approx(12.5, rel=1e-15)
    xi = hover_state(params)
    tau = np.array([0.1, 0.05, 0.0, -0.05])
    om_dot = ev(f, xi, tau)[I_OM]
    expected = (tau - C_D * xi[I_OM] ** 2 - D_ROT * xi[I_OM]) / (1000.0 * J_M)
    np.testing.assert_allclose(om_dot, expected, rtol=1e-13, atol=1e-15)  # rounding only


def test_paper_literal_rotor_factor_is_one_over_m(params: QuadrotorParams, f: ca.Function) -> None:
    lit = params.replace(rotor_factor=RotorFactor.PAPER_LITERAL)
    assert lit.rotor_gain == pytest.approx(1.0 / M, rel=1e-15)
    f2 = QuadrotorModel(lit).rhs()
    rng = np.random.default_rng(7)
    for _ in range(5):
        xi, tau = random_state(rng)
        a = ev(f, xi, tau)
        b = ev(f2, xi, tau)
        # Components 0..11 are the identical expression graph: bitwise equal.
        np.testing.assert_array_equal(a[:12], b[:12])
        # Ω̇ scales by (1/m) / (1/(1000 J_m)); rounding of two products only.
        np.testing.assert_allclose(b[I_OM], a[I_OM] * (1000.0 * J_M) / M, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("factor, tau_s", [(RotorFactor.JM, 0.0442), (RotorFactor.PAPER_LITERAL, 0.575)])
def test_single_rotor_step_response_has_the_linearized_time_constant(factor: RotorFactor, tau_s: float) -> None:
    """A small torque step from hover: one rotor's speed follows 1 − e^(−t/T) with
    T = 1 / (k_Ω (2 C_D Ω_hov + d)), the linearization of eq 9's last row at hover.

    The plant's own integrator (1 ms RK4) flies it; the step is 1 % of the hover torque, so
    the quadratic drag's curvature moves the response by < 1 % of itself, and the time
    at which 63.2 % of the final change is reached equals T to within 1 %."""
    p = QuadrotorParams(rotor_factor=factor)
    # the value the docs quote (44 ms, 0.57 s), from Table I: pins the property too
    assert p.rotor_time_constant_s == pytest.approx(tau_s, rel=2e-3)
    T = p.rotor_time_constant_s
    F = QuadrotorModel(p).discrete(1e-3, 1)
    dtau = 0.01 * p.tau_hover_nm
    u = np.full(4, p.tau_hover_nm)
    u[0] += dtau
    xi = hover_state(p)
    n = int(round(8 * T / 1e-3))
    om1 = np.empty(n + 1)
    om1[0] = xi[12]
    for k in range(n):
        xi = np.asarray(F(xi, u)).ravel()
        om1[k + 1] = xi[12]
    rise = om1 - om1[0]
    final = rise[-1] / (1 - math.exp(-8))  # 8 T: within 0.03 % of the asymptote
    # the linear model's final change, dτ / (2 C_D Ω_hov + d): the nonlinear one is within 1 %
    assert final == pytest.approx(dtau / (2 * C_D * p.omega_hover_khz + D_ROT), rel=1e-2)
    t63 = float(np.interp(1 - math.exp(-1), rise / final, np.arange(n + 1) * 1e-3))
    assert t63 == pytest.approx(T, rel=1e-2)
    # the other rotors did not move (their torque balance holds at hover)
    np.testing.assert_allclose(xi[13:16], p.omega_hover_khz, rtol=0, atol=1e-12)


def test_jm_rotor_is_13_times_faster_than_the_printed_one() -> None:
    jm = QuadrotorParams()
    lit = QuadrotorParams(rotor_factor=RotorFactor.PAPER_LITERAL)
    # (1/(1000 J_m)) / (1/m) = m / (1000 J_m) = 1.04 / 0.08 = 13
    assert lit.rotor_time_constant_s / jm.rotor_time_constant_s == pytest.approx(13.0, rel=1e-12)


def test_rotor_factor_parse_names_the_choices() -> None:
    assert RotorFactor.parse("jm") is RotorFactor.JM
    assert RotorFactor.parse("paper-literal") is RotorFactor.PAPER_LITERAL
    with pytest.raises(ValueError, match="rotor factor must be one of 'jm', 'paper-literal', got '1/m'"):
        RotorFactor.parse("1/m")


def test_params_refuse_a_rotor_factor_that_is_not_the_enum() -> None:
    with pytest.raises(ValueError, match="QuadrotorParams.rotor_factor must be a RotorFactor"):
        QuadrotorParams(rotor_factor="jm")  # type: ignore[arg-type]


# ------------------------------------------------------------------ 6. params validation


@pytest.mark.parametrize(
    "field, value",
    [
        ("mass_kg", -1.0),
        ("mass_kg", 0.0),
        ("mass_kg", float("nan")),
        ("arm_m", 0.0),
        ("c_t", -595.0),
        ("c_d", float("inf")),
        ("gravity_mps2", -9.81),
        ("omega_max_khz", 0.0),
        ("tau_max_nm", -0.1),
        ("rotor_inertia_kgm2", 0.0),
        ("d_rotor", -0.5),
        ("d_rotor", float("nan")),
        ("inertia_kgm2", (0.01, 0.01)),
        ("inertia_kgm2", (0.01, -0.01, 0.07)),
        ("inertia_kgm2", (0.01, 0.01, float("nan"))),
        ("omega_min_khz", -0.01),
    ],
)
def test_params_validation_names_the_field(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=field):
        QuadrotorParams(**{field: value})


@pytest.mark.parametrize("omin, omax", [(0.09, 0.09), (0.1, 0.09), (0.05, 0.04)])
def test_params_reject_omega_min_not_below_max(omin: float, omax: float) -> None:
    with pytest.raises(ValueError, match="omega_min_khz"):
        QuadrotorParams(omega_min_khz=omin, omega_max_khz=omax)


def test_params_defaults_are_table_I_and_II(params: QuadrotorParams) -> None:
    assert (params.mass_kg, params.arm_m, params.c_t, params.c_d, params.d_rotor) == (M, ARM, C_T, C_D, D_ROT)
    assert params.inertia_kgm2 == tuple(J_DIAG)
    assert params.rotor_inertia_kgm2 == pytest.approx(0.08e-3, rel=1e-15)
    assert (params.gravity_mps2, params.omega_min_khz, params.omega_max_khz, params.tau_max_nm) == (
        G,
        0.0,
        OMEGA_MAX,
        TAU_MAX,
    )
    # replace() re-runs validation.
    with pytest.raises(ValueError, match="mass_kg"):
        params.replace(mass_kg=-2.0)


# ------------------------------------------------------------------ 7. Remark 1


def test_remark_1_thrust_to_speed_and_back(params: QuadrotorParams) -> None:
    w = omega_ss_from_thrust(M * G, params)
    # sqrt(mg/(4 C_T)) in both places, rounding only.
    assert float(w) == pytest.approx(params.omega_hover_khz, rel=1e-15)
    assert float(w) == pytest.approx(omega_hov_formula(), rel=1e-15)
    assert thrust_from_omega(np.full(4, w), params) == pytest.approx(M * G, rel=1e-14)
    thrusts = np.array([0.0, 1.0, 5.0, M * G, 15.0, 4 * C_T * OMEGA_MAX**2])
    ws = omega_ss_from_thrust(thrusts, params)
    assert ws.shape == thrusts.shape
    assert ws[-1] == pytest.approx(OMEGA_MAX, rel=1e-15)
    back = thrust_from_omega(np.repeat(ws[:, None], 4, axis=1), params)
    np.testing.assert_allclose(back, thrusts, rtol=1e-14, atol=1e-15)  # sqrt then square: ~2 ulp
    # Negative joystick thrust clips to zero speed instead of producing NaN.
    assert float(omega_ss_from_thrust(-3.0, params)) == 0.0
    # Eq (11a) with unequal speeds.
    om = np.array([0.01, 0.02, 0.03, 0.04])
    assert thrust_from_omega(om, params) == pytest.approx(C_T * 0.003, rel=1e-14)


# ------------------------------------------------------------------ 8. independent NumPy eq (9) (helpers/eq9.py)


def test_casadi_rhs_matches_independent_numpy_eq9(f: ca.Function) -> None:
    rng = np.random.default_rng(1234)
    worst = 0.0
    for _ in range(20):
        xi, tau = random_state(rng, angle=1.2)
        a = ev(f, xi, tau)
        b = f_numpy(xi, tau)
        worst = max(worst, float(np.max(np.abs(a - b))))
        # Entries are at most ~1e2 (rate derivatives); the two implementations only differ in
        # operation order (and a 3x3 inverse for E), i.e. a few ulp of 1e2 ~ 1e-14 -> 1e-12.
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)
    assert worst < 1e-12
