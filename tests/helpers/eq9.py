"""Eq (9) of the paper in NumPy, written from the text (Table I's values), not from minmpc.model: the
independent second implementation that tests/test_model.py checks the CasADi model against and
tests/test_golden.py integrates the golden run's torques with.  Frames: {I} z up, ZYX Euler angles,
R = Rz(ψ) Ry(θ) Rx(φ) body -> inertial; ξ = (p, γ, v_body, ω_body, Ω) (16,), Ω in kHz, τ in N·m.
"""

from __future__ import annotations

import math

import numpy as np

M = 1.04  # kg
G = 9.81  # m/s^2
C_T = 595.0  # N/kHz^2
C_D = 10.0  # N*m/kHz^2
D_ROT = 0.5  # N*m/kHz  (0.5 mN*m*s with Omega in kHz)
ARM = 0.23  # m
J_M = 0.08e-3  # kg*m^2, Table I's 0.08 g*m^2
J_DIAG = np.array([0.01, 0.01, 0.07])  # kg*m^2
OMEGA_MAX = 0.09  # kHz (Table II)
TAU_MAX = 0.1285  # N*m (Table II)


def rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def R_np(euler: np.ndarray) -> np.ndarray:
    """Body -> inertial rotation for ZYX Euler angles, composed from elementary rotations."""
    phi, theta, psi = euler
    return rot_z(psi) @ rot_y(theta) @ rot_x(phi)


def E_np(euler: np.ndarray) -> np.ndarray:
    """gamma_dot = E omega for ZYX angles, obtained by inverting omega = W gamma_dot where the
    body rate is the sum of the three elementary rotation rates expressed in the body frame:
    omega = e1 phi_dot + Rx^T e2 theta_dot + Rx^T Ry^T e3 psi_dot."""
    phi, theta, _ = euler
    e1, e2, e3 = np.eye(3)
    W = np.column_stack([e1, rot_x(phi).T @ e2, rot_x(phi).T @ rot_y(theta).T @ e3])
    return np.linalg.inv(W)


def f_numpy(xi: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """Eq (9) of the paper, written from the text, not from minmpc.model."""
    gam, v, w, om = xi[3:6], xi[6:9], xi[9:12], xi[12:16]  # p does not enter f
    S = R_np(gam).T  # inertial -> body
    Jm = np.diag(J_DIAG)
    Fz = C_T * np.sum(om**2)  # (11a)
    Mb = np.array(
        [
            C_T * ARM * (om[1] ** 2 - om[3] ** 2),  # (11b)
            C_T * ARM * (om[2] ** 2 - om[0] ** 2),  # (11c)
            C_D * (om[0] ** 2 + om[2] ** 2 - om[1] ** 2 - om[3] ** 2),  # (11d)
        ]
    )
    Fb = np.array([0.0, 0.0, Fz])
    Gv = np.array([0.0, 0.0, G])
    return np.concatenate(
        [
            S.T @ v,
            E_np(gam) @ w,
            Fb / M - S @ Gv - np.cross(w, v),
            np.linalg.solve(Jm, Mb - np.cross(w, Jm @ w)),
            (tau - C_D * om * om - D_ROT * om) / (1000.0 * J_M),  # 1/J_m, Ω in kHz (docs/model.md)
        ]
    )


def rk4(xi: np.ndarray, tau: np.ndarray, dt_s: float, substeps: int) -> np.ndarray:
    """ξ after ``dt_s`` s of :func:`f_numpy` holding ``tau``, by ``substeps`` classical RK4 steps; (16,)."""
    h = dt_s / substeps
    x = np.array(xi, float)
    for _ in range(substeps):
        k1 = f_numpy(x, tau)
        k2 = f_numpy(x + h / 2 * k1, tau)
        k3 = f_numpy(x + h / 2 * k2, tau)
        k4 = f_numpy(x + h * k3, tau)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x
