"""Tests of minmpc.proto.frames, the one place where the model's ENU / FLU meets MAVLink's NED / FRD.

Conventions under test (module docstring of proto/frames.py): inertial ENU
(x East, y North, z Up) vs NED; body FLU vs FRD; ZYX Euler angles with
R = Rz(yaw) Ry(pitch) Rx(roll) mapping body to inertial; quaternions
(w, x, y, z), Hamilton, body -> inertial, w >= 0.  The expected values below are
written out by hand or computed with helpers defined in this file, not with
the functions under test.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from minmpc.model import NX, QuadrotorParams, StateIndex, hover_state
from minmpc.proto import frames
from minmpc.proto.frames import (
    T_ENU_NED,
    T_FLU_FRD,
    T_FRD_FLU,
    T_NED_ENU,
    NedState,
    euler_enu_flu_to_ned_frd,
    euler_ned_frd_to_enu_flu,
    euler_zyx,
    ned_to_state,
    pos_enu_to_ned,
    pos_ned_to_enu,
    quat_from_rotation,
    rotation_from_quat,
    rotation_zyx,
    state_to_ned,
    state_to_ned_by_matrices,
    vec_flu_to_frd,
    vec_frd_to_flu,
)

# Round-off of a handful of 3x3 products, trig and asin/atan2 on O(1)
# numbers is ~1e-15; 1e-12 leaves three orders of magnitude.
TOL = 1e-12


# -- independent helpers -------------------------------------------------------


def _rx(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]], float)


def _ry(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]], float)


def _rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], float)


def _R(roll: float, pitch: float, yaw: float) -> np.ndarray:
    return _rz(yaw) @ _ry(pitch) @ _rx(roll)


def _enu_to_ned(v) -> np.ndarray:
    e, n, u = v
    return np.array([n, e, -u], float)


def _hamilton(p, q) -> np.ndarray:
    pw, px, py, pz = p
    qw, qx, qy, qz = q
    return np.array([
        pw * qw - px * qx - py * qy - pz * qz,
        pw * qx + px * qw + py * qz - pz * qy,
        pw * qy - px * qz + py * qw + pz * qx,
        pw * qz + px * qy - py * qx + pz * qw,
    ])


def _rotate(q, v) -> np.ndarray:
    """q ⊗ (0, v) ⊗ q*."""
    qc = np.array([q[0], -q[1], -q[2], -q[3]])
    return _hamilton(_hamilton(q, np.r_[0.0, v]), qc)[1:]


def _angle_diff(a: float, b: float) -> float:
    return abs(math.remainder(a - b, 2 * math.pi))


def _random_state(rng: np.random.Generator, max_pitch_deg: float = 80.0) -> np.ndarray:
    xi = np.empty(NX)
    xi[StateIndex.POS] = rng.uniform(-50, 50, 3)
    xi[StateIndex.ROLL] = rng.uniform(-math.pi, math.pi)
    xi[StateIndex.PITCH] = math.radians(rng.uniform(-max_pitch_deg, max_pitch_deg))
    xi[StateIndex.YAW] = rng.uniform(-math.pi, math.pi)
    xi[StateIndex.VEL_BODY] = rng.normal(0, 3, 3)
    xi[StateIndex.RATE_BODY] = rng.normal(0, 2, 3)
    xi[StateIndex.OMEGA] = rng.uniform(0.0, 0.09, 4)
    return xi


def _random_quat(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


# -- constant matrices ---------------------------------------------------------


def test_constant_transforms():
    assert np.array_equal(T_NED_ENU @ np.array([1.0, 0, 0]), [0, 1, 0])  # East -> NED y
    assert np.array_equal(T_NED_ENU @ np.array([0, 1.0, 0]), [1, 0, 0])  # North -> NED x
    assert np.array_equal(T_NED_ENU @ np.array([0, 0, 1.0]), [0, 0, -1])  # Up -> -Down
    assert np.array_equal(T_ENU_NED @ T_NED_ENU, np.eye(3))
    assert np.array_equal(T_FLU_FRD @ T_FRD_FLU, np.eye(3))
    # both are proper rotations (det +1), not reflections: right-handed frames on both sides
    assert np.linalg.det(T_NED_ENU) == pytest.approx(1.0)
    assert np.linalg.det(T_FRD_FLU) == pytest.approx(1.0)


# -- known cases ---------------------------------------------------------------


def test_identity_attitude_nose_east_is_yaw_ned_plus_half_pi():
    roll, pitch, yaw = euler_enu_flu_to_ned_frd(0.0, 0.0, 0.0)
    assert abs(roll) < TOL and abs(pitch) < TOL
    assert yaw == pytest.approx(math.pi / 2, abs=TOL)
    s = state_to_ned(hover_state(QuadrotorParams()))
    assert s.euler_ned_rad[2] == pytest.approx(math.pi / 2, abs=TOL)
    # the FRD nose (x_frd) points East = NED +y
    assert np.allclose(rotation_from_quat(s.q_ned_frd) @ [1, 0, 0], [0, 1, 0], atol=TOL)
    # MAVLink's yaw quaternion for +90 deg about Down
    assert np.allclose(s.q_ned_frd, [math.sqrt(0.5), 0, 0, math.sqrt(0.5)], atol=TOL)


def test_nose_north_is_yaw_ned_zero():
    roll, pitch, yaw = euler_enu_flu_to_ned_frd(0.0, 0.0, math.pi / 2)
    assert abs(roll) < TOL and abs(pitch) < TOL and abs(yaw) < TOL


@pytest.mark.parametrize("yaw_enu", [0.0, 0.7, -2.0, math.pi / 2])
@pytest.mark.parametrize("phi", [0.1, 0.4, -0.3])
def test_positive_roll_is_positive_ned_roll(phi, yaw_enu):
    roll, pitch, yaw = euler_enu_flu_to_ned_frd(phi, 0.0, yaw_enu)
    assert roll == pytest.approx(phi, abs=TOL)
    assert abs(pitch) < TOL
    assert _angle_diff(yaw, math.pi / 2 - yaw_enu) < TOL


@pytest.mark.parametrize("yaw_enu", [0.0, 0.7, -2.0, math.pi / 2])
@pytest.mark.parametrize("theta", [0.1, 0.4, -0.3])
def test_positive_pitch_is_negative_ned_pitch(theta, yaw_enu):
    roll, pitch, yaw = euler_enu_flu_to_ned_frd(0.0, theta, yaw_enu)
    assert abs(roll) < TOL
    assert pitch == pytest.approx(-theta, abs=TOL)
    assert _angle_diff(yaw, math.pi / 2 - yaw_enu) < TOL


def test_model_pitch_positive_is_nose_down():
    """θ > 0 tilts the FLU nose towards −z (down) in the z-up frame, and the FRD nose to +Down in NED."""
    theta = 0.3
    nose_enu = _R(0.0, theta, 0.0) @ [1, 0, 0]
    assert nose_enu[2] < 0
    s = state_to_ned(np.r_[np.zeros(3), 0.0, theta, 0.0, np.zeros(10)])
    assert (rotation_from_quat(s.q_ned_frd) @ [1, 0, 0])[2] > 0  # nose has a positive Down component


def test_positions_and_body_vectors():
    assert np.array_equal(pos_enu_to_ned([1.0, 2.0, 3.0]), [2.0, 1.0, -3.0])
    assert np.array_equal(pos_ned_to_enu([2.0, 1.0, -3.0]), [1.0, 2.0, 3.0])
    assert np.array_equal(vec_flu_to_frd([1.0, 2.0, 3.0]), [1.0, -2.0, -3.0])
    assert np.array_equal(vec_frd_to_flu([1.0, -2.0, -3.0]), [1.0, 2.0, 3.0])


def test_state_to_ned_known_state():
    xi = np.zeros(NX)
    xi[StateIndex.POS] = (1.0, 2.0, 3.0)
    xi[StateIndex.VEL_BODY] = (1.0, 2.0, 3.0)
    xi[StateIndex.RATE_BODY] = (0.1, 0.2, 0.3)
    xi[StateIndex.OMEGA] = (0.06, 0.061, 0.062, 0.063)
    s = state_to_ned(xi)
    assert s.pos_ned_m == (2.0, 1.0, -3.0)
    assert s.vel_frd_mps == (1.0, -2.0, -3.0)
    assert s.rate_frd_radps == (0.1, -0.2, -0.3)  # (p, q, r)_frd = (ωx, −ωy, −ωz)
    assert s.omega_khz == (0.06, 0.061, 0.062, 0.063)
    assert all(type(v) is float for v in s.pos_ned_m + s.q_ned_frd + s.vel_frd_mps + s.omega_khz)


def test_closed_forms_equal_the_matrix_composition():
    """state_to_ned's scalar closed forms against T_NED_ENU · R · T_FLU_FRD, 20,000 random states with
    angles beyond ±π (wrapping) and pitch up to 1e-5 rad short of ±π/2.  Same rotation by two
    routes of ~20 operations each on O(1) numbers: 1e-12 for the quaternion and the angles (mod 2π);
    positions, body vectors and rotor speeds are sign changes and swaps, so exactly equal."""
    rng = np.random.default_rng(11)
    worst_q = worst_e = 0.0
    for _ in range(20_000):
        xi = rng.normal(size=16)
        xi[3], xi[4], xi[5] = rng.uniform(-4, 4), rng.uniform(-1.0, 1.0) * (math.pi / 2 - 1e-5), rng.uniform(-7, 7)
        a, b = state_to_ned(xi), state_to_ned_by_matrices(xi)
        worst_q = max(worst_q, float(np.max(np.abs(np.subtract(a.q_ned_frd, b.q_ned_frd)))))
        de = np.remainder(np.subtract(a.euler_ned_rad, b.euler_ned_rad) + math.pi, 2 * math.pi) - math.pi
        worst_e = max(worst_e, float(np.max(np.abs(de))))
        assert (a.pos_ned_m, a.vel_frd_mps, a.rate_frd_radps, a.omega_khz) == \
            (b.pos_ned_m, b.vel_frd_mps, b.rate_frd_radps, b.omega_khz)
        assert all(-math.pi < v <= math.pi for v in a.euler_ned_rad) and a.q_ned_frd[0] >= 0
    print(f"closed forms vs matrices: quaternion {worst_q:.1e}, angles {worst_e:.1e}")
    assert worst_q < 1e-12 and worst_e < 1e-12


@pytest.mark.parametrize("theta", [math.pi / 2, -math.pi / 2 + 1e-7, 2.0, float("nan")])
def test_at_gimbal_lock_and_beyond_the_matrices_decide(theta):
    xi = np.r_[np.zeros(3), 0.3, theta, 0.2, np.zeros(10)]
    a, b = state_to_ned(xi), state_to_ned_by_matrices(xi)
    np.testing.assert_array_equal(np.array(a.q_ned_frd), np.array(b.q_ned_frd))
    np.testing.assert_array_equal(np.array(a.euler_ned_rad), np.array(b.euler_ned_rad))


def test_state_to_ned_rejects_wrong_shape():
    with pytest.raises(ValueError, match=r"shape \(16,\)"):
        state_to_ned(np.zeros(12))


# -- round trips ---------------------------------------------------------------


def test_state_round_trip_200_random_states():
    rng = np.random.default_rng(20210)
    for _ in range(200):
        xi = _random_state(rng)
        back = ned_to_state(state_to_ned(xi))
        assert back.shape == (NX,)
        for i in (StateIndex.ROLL, StateIndex.PITCH, StateIndex.YAW):
            assert _angle_diff(back[i], xi[i]) < TOL, (i, xi[i], back[i])
        rest = np.r_[0:3, 6:16]
        assert np.max(np.abs(back[rest] - xi[rest])) < TOL


def test_euler_conversion_is_closed_form_and_inverse():
    """R_ned_frd = Rz(π/2 − ψ) Ry(−θ) Rx(φ) for every attitude (T_NED_ENU = Rx(π) Rz(−π/2))."""
    rng = np.random.default_rng(5)
    assert np.allclose(T_NED_ENU, _rx(math.pi) @ _rz(-math.pi / 2), atol=1e-15)
    for _ in range(200):
        phi = rng.uniform(-math.pi, math.pi)
        theta = math.radians(rng.uniform(-80, 80))
        psi = rng.uniform(-math.pi, math.pi)
        r, p, y = euler_enu_flu_to_ned_frd(phi, theta, psi)
        assert _angle_diff(r, phi) < TOL and abs(p + theta) < TOL and _angle_diff(y, math.pi / 2 - psi) < TOL
        assert -math.pi < y <= math.pi
        phi2, theta2, psi2 = euler_ned_frd_to_enu_flu(r, p, y)
        assert _angle_diff(phi2, phi) < TOL and abs(theta2 - theta) < TOL and _angle_diff(psi2, psi) < TOL


def test_rotation_zyx_matches_elementary_rotations_and_euler_zyx_inverts_it():
    rng = np.random.default_rng(6)
    for _ in range(100):
        a = (rng.uniform(-math.pi, math.pi), math.radians(rng.uniform(-85, 85)), rng.uniform(-math.pi, math.pi))
        R = rotation_zyx(*a)
        assert np.max(np.abs(R - _R(*a))) < TOL
        b = euler_zyx(R)
        assert all(_angle_diff(x, y) < TOL for x, y in zip(a, b))


def test_quaternion_rotation_round_trips_and_convention():
    rng = np.random.default_rng(7)
    for _ in range(300):
        q = _random_quat(rng)
        R = rotation_from_quat(q)
        assert np.max(np.abs(R.T @ R - np.eye(3))) < TOL and np.linalg.det(R) == pytest.approx(1.0, abs=TOL)
        v = rng.normal(size=3)
        assert np.max(np.abs(R @ v - _rotate(q, v))) < TOL  # Hamilton, body -> inertial
        q2 = np.array(quat_from_rotation(R))
        assert q2[0] >= 0
        assert abs(np.linalg.norm(q2) - 1.0) < TOL
        assert np.max(np.abs(q2 - q)) < TOL
        assert np.max(np.abs(rotation_from_quat(-q) - R)) < TOL  # q and −q: same rotation
        assert np.max(np.abs(rotation_from_quat(3.5 * q) - R)) < TOL  # normalized first


def test_quat_from_rotation_sign_is_w_nonnegative():
    # R built from a quaternion with w < 0 still gives w >= 0
    q = np.array([-0.5, 0.5, -0.5, 0.5])
    assert quat_from_rotation(rotation_from_quat(q)) == pytest.approx(tuple(-q), abs=TOL)


@pytest.mark.parametrize("axis", [0, 1, 2])
@pytest.mark.parametrize("angle", [math.pi, math.pi - 1e-9, 3.0, 2.0])
def test_quat_from_rotation_all_branches(axis, angle):
    """Large rotations about each axis exercise Shepperd's non-trace branches."""
    R = (_rx, _ry, _rz)[axis](angle)
    q = np.array(quat_from_rotation(R))
    expected = np.zeros(4)
    expected[0] = math.cos(angle / 2)
    expected[1 + axis] = math.sin(angle / 2)
    assert q[0] >= 0 and abs(np.linalg.norm(q) - 1) < TOL
    if angle == math.pi:  # w = 0 (up to round-off): q and −q are both valid
        assert min(np.max(np.abs(q - expected)), np.max(np.abs(q + expected))) < TOL
    else:
        assert np.max(np.abs(q - expected)) < 1e-9  # angle π − 1e-9: w ≈ 5e-10, conditioning of the branch
    assert np.max(np.abs(rotation_from_quat(q) - R)) < TOL


@pytest.mark.parametrize("q", [(0.0, 0.0, 0.0, 0.0), (1e-9, 0.0, 0.0, 0.0), (math.nan, 0.0, 0.0, 1.0),
                               (1.0, math.inf, 0.0, 0.0), (math.nan,) * 4])
def test_rotation_from_quat_rejects_zero_and_nonfinite(q):
    with pytest.raises(ValueError, match="finite and non-zero"):
        rotation_from_quat(q)


def test_ned_to_state_rejects_bad_quaternion():
    s = NedState((0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0),
                 (0.0, 0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="finite and non-zero"):
        ned_to_state(s)


# -- NedState ------------------------------------------------------------------


def test_ned_state_fields_are_consistent():
    rng = np.random.default_rng(8)
    for _ in range(200):
        xi = _random_state(rng)
        s = state_to_ned(xi)
        phi, theta, psi = xi[StateIndex.EULER]
        R_enu_flu = _R(phi, theta, psi)
        R_ned_frd = rotation_from_quat(s.q_ned_frd)
        # quaternion and Euler angles in the NedState describe the same attitude
        assert np.max(np.abs(R_ned_frd - _R(*s.euler_ned_rad))) < TOL
        # ... which is the model's attitude seen from NED / FRD
        assert np.max(np.abs(R_ned_frd - T_NED_ENU @ R_enu_flu @ T_FLU_FRD)) < TOL
        assert s.q_ned_frd[0] >= 0 and abs(np.linalg.norm(s.q_ned_frd) - 1) < TOL
        # inertial velocity: R_ned_frd v_frd == NED of (R_enu_flu v_flu)
        v_ned = np.array(s.vel_ned_mps)
        assert np.max(np.abs(v_ned - R_ned_frd @ np.array(s.vel_frd_mps))) < TOL
        assert np.max(np.abs(v_ned - _enu_to_ned(R_enu_flu @ xi[StateIndex.VEL_BODY]))) < TOL
        # body rates map like any body vector
        w_ned = R_ned_frd @ np.array(s.rate_frd_radps)
        assert np.max(np.abs(w_ned - _enu_to_ned(R_enu_flu @ xi[StateIndex.RATE_BODY]))) < TOL


# -- near gimbal lock ----------------------------------------------------------


@pytest.mark.parametrize("pitch_deg", [89.0, -89.0, 89.9, -89.9])
def test_gimbal_lock_adjacent_pitch(pitch_deg):
    rng = np.random.default_rng(int(pitch_deg * 10) % 1000)
    # Near |θ| = 90° roll and yaw are recovered from entries of size cos θ
    # (0.0175 at 89°, 0.0017 at 89.9°) and pitch from asin (slope 1/cos θ):
    # round-off is amplified by up to ~600, so 1e-12 becomes 1e-10 here.
    tol = 1e-10
    for _ in range(50):
        xi = _random_state(rng)
        xi[StateIndex.PITCH] = math.radians(pitch_deg)
        s = state_to_ned(xi)
        assert s.euler_ned_rad[1] == pytest.approx(-math.radians(pitch_deg), abs=tol)
        back = ned_to_state(s)
        for i in (StateIndex.ROLL, StateIndex.PITCH, StateIndex.YAW):
            assert _angle_diff(back[i], xi[i]) < tol, (pitch_deg, i, xi[i], back[i])
        assert np.max(np.abs(_R(*back[StateIndex.EULER]) - _R(*xi[StateIndex.EULER]))) < TOL


@pytest.mark.parametrize("offset", [0.0, 1e-15, 1e-12, 1e-10, 1e-9, 1e-7])
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_at_and_next_to_gimbal_lock_the_rotation_is_kept(sign, offset):
    """At |θ| = 90° roll and yaw are not unique; whatever comes back must still be the same rotation.

    Through a quaternion the accuracy of any ZYX extraction is limited near the
    lock: asin of 1 − ε (ε ~ 1e-16 round-off) has an error of sqrt(2ε) ≈ 1.5e-8
    and roll / yaw individually are ill-conditioned by 1/cos θ; 1e-7 bounds both.
    """
    rng = np.random.default_rng(11)
    for _ in range(50):
        xi = np.zeros(NX)
        xi[StateIndex.EULER] = (rng.uniform(-3, 3), sign * (math.pi / 2 - offset), rng.uniform(-3, 3))
        s = state_to_ned(xi)
        R_ned = rotation_from_quat(s.q_ned_frd)
        assert np.max(np.abs(_R(*s.euler_ned_rad) - R_ned)) < 1e-7
        back = ned_to_state(s)
        assert abs(back[StateIndex.PITCH] - xi[StateIndex.PITCH]) < 1e-7
        assert np.max(np.abs(_R(*back[StateIndex.EULER]) - _R(*xi[StateIndex.EULER]))) < 1e-7


def test_module_exports():
    """``from proto.frames import *`` gives exactly the public names, and each is what the module defines."""
    ns: dict = {}
    exec("from minmpc.proto.frames import *", ns)
    assert sorted(k for k in ns if k != "__builtins__") == sorted(frames.__all__)
    assert all(ns[name] is getattr(frames, name) for name in frames.__all__)
    public = {k for k, v in vars(frames).items() if not k.startswith("_") and getattr(v, "__module__", None)
              == frames.__name__}
    assert public <= set(frames.__all__), public - set(frames.__all__)  # nothing defined here left out
