"""The one place where frames change: model ENU / FLU  <->  MAVLink NED / FRD.

The model (eq 9) uses a z-up inertial frame and an x-forward, y-left, z-up
body frame.  minmpc fixes the inertial frame as **ENU** (x East, y North,
z Up) and the body frame as **FLU**.  MAVLink's LOCAL_NED / BODY_FRD are

* inertial: ``p_ned = (p_enu.y, p_enu.x, −p_enu.z)``  (``T_NED_ENU`` below);
* body:     ``v_frd = (v_flu.x, −v_flu.y, −v_flu.z)``  (``T_FRD_FLU``);
* attitude: ``R_ned_frd = T_NED_ENU · R_enu_flu · T_FLU_FRD``.

For ZYX Euler angles this means roll_ned = φ (right wing down is positive in
both), pitch_ned = −θ (the model's θ > 0 is nose down), yaw_ned = π/2 − ψ
(wrapped to (−π, π]); body rates (p, q, r)_frd = (ω_x, −ω_y, −ω_z).

Quaternions are (w, x, y, z), Hamilton, rotating body vectors into the
inertial frame (MAVLink's ODOMETRY.q / ATTITUDE_QUATERNION convention).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from minmpc.layout import NX, StateIndex

T_NED_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
T_FRD_FLU = np.diag([1.0, -1.0, -1.0])
T_ENU_NED = T_NED_ENU.T
T_FLU_FRD = T_FRD_FLU.T


def _wrap(a: float) -> float:
    """Angle wrapped to (−π, π]."""
    w = math.remainder(a, 2.0 * math.pi)
    return math.pi if w == -math.pi else w


def rotation_zyx(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll), body -> inertial, (3, 3)."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])


def euler_zyx(R: np.ndarray) -> tuple[float, float, float]:
    """(roll, pitch, yaw) of a rotation matrix, ZYX, pitch in [−π/2, π/2]."""
    pitch = -math.asin(max(-1.0, min(1.0, float(R[2, 0]))))
    if math.hypot(float(R[0, 0]), float(R[1, 0])) < 1e-8:
        # gimbal lock (cos pitch ~ 0): only roll -/+ yaw is defined; put it all in roll, yaw = 0
        sp = 1.0 if R[2, 0] < 0 else -1.0
        return math.atan2(sp * float(R[0, 1]), float(R[1, 1])), pitch, 0.0
    roll = math.atan2(float(R[2, 1]), float(R[2, 2]))
    yaw = math.atan2(float(R[1, 0]), float(R[0, 0]))
    return roll, pitch, yaw


def quat_from_rotation(R: np.ndarray) -> tuple[float, float, float, float]:
    """(w, x, y, z), w >= 0, of a proper rotation matrix (Shepperd's method)."""
    t = float(np.trace(R))
    if t > 0:
        s = math.sqrt(t + 1.0) * 2
        w, x, y, z = 0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2
        w, x, y, z = (R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s
    elif R[1, 1] > R[2, 2]:
        s = math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2
        w, x, y, z = (R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s
    else:
        s = math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2
        w, x, y, z = (R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s
    q = np.array([w, x, y, z], float)
    q /= np.linalg.norm(q)
    if q[0] < 0:
        q = -q
    return float(q[0]), float(q[1]), float(q[2]), float(q[3])


def rotation_from_quat(q: tuple[float, float, float, float] | np.ndarray) -> np.ndarray:
    """Rotation matrix of a (w, x, y, z) quaternion (normalized first; must be non-zero and finite)."""
    w, x, y, z = (float(v) for v in q)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not (math.isfinite(n) and n > 1e-6):
        raise ValueError(f"quaternion must be finite and non-zero, got {tuple(q)!r}")
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def pos_enu_to_ned(p_enu_m: ArrayLike) -> np.ndarray:
    return T_NED_ENU @ np.asarray(p_enu_m, float)


def pos_ned_to_enu(p_ned_m: ArrayLike) -> np.ndarray:
    return T_ENU_NED @ np.asarray(p_ned_m, float)


def vec_flu_to_frd(v_flu: ArrayLike) -> np.ndarray:
    return T_FRD_FLU @ np.asarray(v_flu, float)


def vec_frd_to_flu(v_frd: ArrayLike) -> np.ndarray:
    return T_FLU_FRD @ np.asarray(v_frd, float)


def euler_enu_flu_to_ned_frd(roll_rad: float, pitch_rad: float, yaw_rad: float) -> tuple[float, float, float]:
    """Model ZYX angles (φ, θ, ψ) -> MAVLink (roll, pitch, yaw) of the FRD body in NED."""
    R = T_NED_ENU @ rotation_zyx(roll_rad, pitch_rad, yaw_rad) @ T_FLU_FRD
    return euler_zyx(R)


def euler_ned_frd_to_enu_flu(roll_rad: float, pitch_rad: float, yaw_rad: float) -> tuple[float, float, float]:
    """MAVLink (roll, pitch, yaw) -> model ZYX angles (φ, θ, ψ)."""
    R = T_ENU_NED @ rotation_zyx(roll_rad, pitch_rad, yaw_rad) @ T_FRD_FLU
    return euler_zyx(R)


@dataclass(frozen=True)
class NedState:
    """The model state expressed as MAVLink sends it (ODOMETRY LOCAL_NED / BODY_FRD).

    ``pos_ned_m``; ``q_ned_frd`` (w, x, y, z) body FRD -> NED; ``roll/pitch/yaw_ned_rad``
    the same attitude as ZYX angles; ``vel_frd_mps`` body velocity; ``rate_frd_radps``;
    ``omega_khz`` rotor speeds (frame-free).
    """

    pos_ned_m: tuple[float, float, float]
    q_ned_frd: tuple[float, float, float, float]
    euler_ned_rad: tuple[float, float, float]
    vel_frd_mps: tuple[float, float, float]
    rate_frd_radps: tuple[float, float, float]
    omega_khz: tuple[float, float, float, float]

    @property
    def vel_ned_mps(self) -> tuple[float, float, float]:
        """The body velocity rotated into NED by ``q_ned_frd`` (scalar arithmetic: every step needs it)."""
        w, x, y, z = (float(v) for v in self.q_ned_frd)
        n = math.sqrt(w * w + x * x + y * y + z * z)
        if not (math.isfinite(n) and n > 1e-6):
            raise ValueError(f"quaternion must be finite and non-zero, got {self.q_ned_frd!r}")
        w, x, y, z = w / n, x / n, y / n, z / n
        a, b, c = (float(v) for v in self.vel_frd_mps)
        # the rows of rotation_from_quat times (a, b, c)
        return ((1 - 2 * (y * y + z * z)) * a + 2 * (x * y - w * z) * b + 2 * (x * z + w * y) * c,
                2 * (x * y + w * z) * a + (1 - 2 * (x * x + z * z)) * b + 2 * (y * z - w * x) * c,
                2 * (x * z - w * y) * a + 2 * (y * z + w * x) * b + (1 - 2 * (x * x + y * y)) * c)


def _t3(v: np.ndarray) -> tuple[float, float, float]:
    return float(v[0]), float(v[1]), float(v[2])


def state_to_ned(xi: np.ndarray) -> NedState:
    """ξ (16,) in ENU/FLU -> :class:`NedState`.

    The closed forms of the module docstring, in scalar arithmetic (2 µs; the service converts
    the state every step): roll_ned = φ, pitch_ned = −θ, yaw_ned = π/2 − ψ (wrapped), the
    quaternion from those angles.  Within 1e-6 of gimbal lock (cos θ) the matrix composition
    T_NED_ENU · R · T_FLU_FRD decides (:func:`state_to_ned_by_matrices`, which the tests hold
    this against).
    """
    xi = np.asarray(xi, float)
    if xi.shape != (NX,):
        raise ValueError(f"state must have shape ({NX},), got {xi.shape}")
    x, y, z, phi, theta, psi, vx, vy, vz, wx, wy, wz, o1, o2, o3, o4 = xi.tolist()
    if not (math.cos(theta) >= 1e-6):  # (also NaN) the angles are not the closed forms' any more
        return state_to_ned_by_matrices(xi)
    roll, pitch, yaw = _wrap(phi), -theta, _wrap(0.5 * math.pi - psi)
    cr, sr = math.cos(0.5 * roll), math.sin(0.5 * roll)
    cp, sp = math.cos(0.5 * pitch), math.sin(0.5 * pitch)
    cy, sy = math.cos(0.5 * yaw), math.sin(0.5 * yaw)
    q = (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
         cr * cp * sy - sr * sp * cy)  # q_z(yaw) q_y(pitch) q_x(roll), |q| = 1
    if q[0] < 0:
        q = (-q[0], -q[1], -q[2], -q[3])
    return NedState(pos_ned_m=(y, x, -z), q_ned_frd=q, euler_ned_rad=(roll, pitch, yaw),
                    vel_frd_mps=(vx, -vy, -vz), rate_frd_radps=(wx, -wy, -wz), omega_khz=(o1, o2, o3, o4))


def state_to_ned_by_matrices(xi: np.ndarray) -> NedState:
    """:func:`state_to_ned` by composing the rotation matrices (any attitude, gimbal lock included)."""
    xi = np.asarray(xi, float)
    if xi.shape != (NX,):
        raise ValueError(f"state must have shape ({NX},), got {xi.shape}")
    phi, theta, psi = xi[StateIndex.EULER]
    R = T_NED_ENU @ rotation_zyx(phi, theta, psi) @ T_FLU_FRD
    om = xi[StateIndex.OMEGA]
    return NedState(
        pos_ned_m=_t3(pos_enu_to_ned(xi[StateIndex.POS])),
        q_ned_frd=quat_from_rotation(R),
        euler_ned_rad=euler_zyx(R),
        vel_frd_mps=_t3(vec_flu_to_frd(xi[StateIndex.VEL_BODY])),
        rate_frd_radps=_t3(vec_flu_to_frd(xi[StateIndex.RATE_BODY])),
        omega_khz=(float(om[0]), float(om[1]), float(om[2]), float(om[3])),
    )


def ned_to_state(s: NedState) -> np.ndarray:
    """:class:`NedState` -> ξ (16,) in ENU/FLU (the quaternion is what counts for attitude)."""
    R = T_ENU_NED @ rotation_from_quat(s.q_ned_frd) @ T_FRD_FLU
    xi = np.zeros(NX)
    xi[StateIndex.POS] = pos_ned_to_enu(s.pos_ned_m)
    xi[StateIndex.EULER] = euler_zyx(R)
    xi[StateIndex.VEL_BODY] = vec_frd_to_flu(s.vel_frd_mps)
    xi[StateIndex.RATE_BODY] = vec_frd_to_flu(s.rate_frd_radps)
    xi[StateIndex.OMEGA] = s.omega_khz
    return xi


__all__ = [
    "NedState", "T_ENU_NED", "T_FLU_FRD", "T_FRD_FLU", "T_NED_ENU", "euler_enu_flu_to_ned_frd",
    "euler_ned_frd_to_enu_flu", "euler_zyx", "ned_to_state", "pos_enu_to_ned", "pos_ned_to_enu",
    "quat_from_rotation", "rotation_from_quat", "rotation_zyx", "state_from_telemetry", "state_to_ned",
    "state_to_ned_by_matrices", "vec_flu_to_frd", "vec_frd_to_flu",
]


def state_from_telemetry(pos_ned_m: np.ndarray, vel_ned_mps: np.ndarray, euler_ned_rad: np.ndarray,
                         rate_frd_radps: np.ndarray, omega_khz: np.ndarray) -> np.ndarray:
    """ξ (16,) ENU/FLU from what a ground station receives (LOCAL_POSITION_NED, ATTITUDE, rotor speeds).

    The body velocity is the NED velocity rotated into the body: v_frd = R_ned_frdᵀ v_ned.
    """
    R = rotation_zyx(*(float(a) for a in euler_ned_rad))
    v_frd = R.T @ np.asarray(vel_ned_mps, float)
    R_enu_flu = T_ENU_NED @ R @ T_FRD_FLU
    xi = np.zeros(NX)
    xi[StateIndex.POS] = pos_ned_to_enu(pos_ned_m)
    xi[StateIndex.EULER] = euler_zyx(R_enu_flu)
    xi[StateIndex.VEL_BODY] = vec_frd_to_flu(v_frd)
    xi[StateIndex.RATE_BODY] = vec_frd_to_flu(rate_frd_radps)
    xi[StateIndex.OMEGA] = np.asarray(omega_khz, float)
    return xi
