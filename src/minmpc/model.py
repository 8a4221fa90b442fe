"""Quadrotor model of the paper, eqs (9)-(11) and Table I, as one CasADi definition.

The same symbolic right-hand side serves the controller (discretized with one
RK4 step per 15 ms interval), the pilot emulators and the simulator (integrated
with finer RK4 steps).  Frames follow eq (9) literally:

* inertial frame {I}: z up (gravity ``G = (0, 0, g)`` is subtracted in the body
  frame), so this is an ENU-like, *not* a NED frame;
* body frame {B}: x forward, y left, z up (FLU), plus configuration, rotor 1 on
  +x, rotor 2 on +y, rotor 3 on -x, rotor 4 on -y (the numbering eq (11) implies:
  ``M_x ~ Ω2² - Ω4²``, ``M_y ~ Ω3² - Ω1²``, rotors 1 and 3 spin so that
  ``M_z ~ +(Ω1² + Ω3²)``);
* orientation γ = (φ, θ, ψ): ZYX Euler angles, ``R = Rz(ψ) Ry(θ) Rx(φ)`` maps
  body to inertial; the paper's ``S`` (inertial to body) is ``Rᵀ``.

State ξ (16, SI units except rotor speeds in kHz)::

    pos_m (3) | euler_rad (3) | vel_body_mps (3) | rate_body_radps (3) | omega_khz (4)

Input u (4): rotor torques ``tau_nm``.

Eq (9)'s last row is printed with 1/m in front of the rotor torque balance;
J_m, "the rotor whose scalar inertia is J_m" (Table I), appears in no equation,
so the 1/m is read as a misprint of 1/J_m.  :class:`RotorFactor` selects the
factor (:attr:`QuadrotorParams.rotor_factor`): ``jm`` (default), the
units-consistent 1/(1000 J_m) = 12.5 kHz/s per N·m, or ``paper-literal``, the
printed 1/m = 0.96.  See docs/model.md for the unit derivation.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Protocol, TypeVar

import casadi as ca
import numpy as np

# the layout and the rotor factor are defined CasADi-free in minmpc.layout (the wire layer uses them)
from minmpc.layout import KHZ_TO_RAD_PER_S, NU, NX, ROTOR_FACTORS, RotorFactor, StateIndex  # noqa: F401

# One CasADi symbolic type, SX or MX, throughout a function: the stubs type the arithmetic within one type
# (SX * SX -> SX), not across a union's members (SX * MX has no overload)
_Sym = TypeVar("_Sym", ca.SX, ca.MX)


@dataclass(frozen=True)
class QuadrotorParams:
    """Physical parameters (Table I, MikroKopter) and actuator bounds (Table II).

    Units: ``mass_kg``; ``arm_m``; ``c_t`` N/kHz²; ``c_d`` N·m/kHz²;
    ``d_rotor`` N·m/kHz (Table I prints 0.5 mN·m·s; with Ω in kHz this is
    0.5 N·m/kHz); ``rotor_inertia_kgm2`` J_m; ``inertia_kgm2`` diagonal of J;
    ``rotor_factor`` which factor stands in front of the last row of eq (9)
    (:class:`RotorFactor`, default 1/(1000 J_m)).
    """

    mass_kg: float = 1.04
    arm_m: float = 0.23
    c_t: float = 595.0
    c_d: float = 10.0
    d_rotor: float = 0.5
    rotor_inertia_kgm2: float = 0.08e-3
    inertia_kgm2: tuple[float, float, float] = (0.01, 0.01, 0.07)
    gravity_mps2: float = 9.81
    rotor_factor: RotorFactor = RotorFactor.JM
    omega_min_khz: float = 0.0
    omega_max_khz: float = 0.09
    tau_max_nm: float = 0.1285

    def __post_init__(self) -> None:
        for name in ("mass_kg", "arm_m", "c_t", "c_d", "gravity_mps2", "omega_max_khz", "tau_max_nm",
                     "rotor_inertia_kgm2"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"QuadrotorParams.{name} must be a finite positive number, got {value!r}")
        if not (math.isfinite(self.d_rotor) and self.d_rotor >= 0):
            raise ValueError(f"QuadrotorParams.d_rotor must be finite and >= 0, got {self.d_rotor!r}")
        if len(self.inertia_kgm2) != 3 or any(not (math.isfinite(j) and j > 0) for j in self.inertia_kgm2):
            raise ValueError(f"QuadrotorParams.inertia_kgm2 must be 3 positive numbers, got {self.inertia_kgm2!r}")
        if not (0 <= self.omega_min_khz < self.omega_max_khz):
            raise ValueError("QuadrotorParams.omega_min_khz must satisfy 0 <= omega_min_khz < omega_max_khz")
        if not isinstance(self.rotor_factor, RotorFactor):
            raise ValueError(f"QuadrotorParams.rotor_factor must be a RotorFactor "
                             f"({', '.join(ROTOR_FACTORS)}), got {self.rotor_factor!r}")

    @property
    def rotor_gain(self) -> float:
        """k_Ω, the factor of eq (9)'s last row, kHz/s per N·m (:class:`RotorFactor`)."""
        if self.rotor_factor is RotorFactor.PAPER_LITERAL:
            return 1.0 / self.mass_kg
        return 1.0 / (KHZ_TO_RAD_PER_S * self.rotor_inertia_kgm2)

    @property
    def rotor_time_constant_s(self) -> float:
        """Time constant of one rotor linearized at hover, 1 / (k_Ω (2 C_D Ω_hov + d)), s."""
        return 1.0 / (self.rotor_gain * (2.0 * self.c_d * self.omega_hover_khz + self.d_rotor))

    @property
    def omega_hover_khz(self) -> float:
        """Ω_hov = sqrt(m g / (4 C_T)), kHz."""
        return math.sqrt(self.mass_kg * self.gravity_mps2 / (4.0 * self.c_t))

    @property
    def tau_hover_nm(self) -> float:
        """Rotor torque that holds Ω_hov: C_D Ω² + d Ω, N·m."""
        w = self.omega_hover_khz
        return self.c_d * w * w + self.d_rotor * w

    # Any: the fields' types differ, and __post_init__ checks the new values at run time
    def replace(self, **changes: Any) -> "QuadrotorParams":
        return dataclasses.replace(self, **changes)


def omega_ss_from_thrust(thrust_n: float | np.ndarray, params: QuadrotorParams) -> np.ndarray:
    """Remark 1: Ω_ss = sqrt(F_z,h / (4 C_T)) kHz for a total thrust in N (clipped at 0)."""
    return np.sqrt(np.maximum(np.asarray(thrust_n, dtype=float), 0.0) / (4.0 * params.c_t))


def thrust_from_omega(omega_khz: np.ndarray, params: QuadrotorParams) -> np.ndarray:
    """Eq (11a): F_z = C_T ΣΩ², N.  ``omega_khz`` has shape (..., 4)."""
    w = np.asarray(omega_khz, dtype=float)
    return params.c_t * np.sum(w * w, axis=-1)


def hover_state(params: QuadrotorParams, pos_m: np.ndarray | None = None, yaw_rad: float = 0.0) -> np.ndarray:
    """ξ at rest at ``pos_m`` with all rotors at Ω_hov; shape (16,)."""
    xi = np.zeros(NX)
    if pos_m is not None:
        xi[StateIndex.POS] = pos_m
    xi[StateIndex.YAW] = yaw_rad
    xi[StateIndex.OMEGA] = params.omega_hover_khz
    return xi


def rotation_body_to_inertial(euler: _Sym) -> _Sym:
    """R = Rz(ψ) Ry(θ) Rx(φ) (ZYX), body -> inertial; the paper's S is Rᵀ."""
    phi, theta, psi = euler[0], euler[1], euler[2]
    cph, sph = ca.cos(phi), ca.sin(phi)
    cth, sth = ca.cos(theta), ca.sin(theta)
    cps, sps = ca.cos(psi), ca.sin(psi)
    return ca.vertcat(
        ca.horzcat(cps * cth, cps * sth * sph - sps * cph, cps * sth * cph + sps * sph),
        ca.horzcat(sps * cth, sps * sth * sph + cps * cph, sps * sth * cph - cps * sph),
        ca.horzcat(-sth, cth * sph, cth * cph),
    )


def euler_rate_matrix(euler: _Sym) -> _Sym:
    """E(γ) with γ̇ = E ω for ZYX angles and body rates ω."""
    phi, theta = euler[0], euler[1]
    cph, sph = ca.cos(phi), ca.sin(phi)
    cth, tth = ca.cos(theta), ca.tan(theta)
    return ca.vertcat(
        ca.horzcat(1, sph * tth, cph * tth),
        ca.horzcat(0, cph, -sph),
        ca.horzcat(0, sph / cth, cph / cth),
    )


def rotor_wrench(omega_khz: ca.SX, params: QuadrotorParams) -> tuple[ca.SX, ca.SX]:
    """Eqs (10)-(11): body force F_b = (0, 0, F_z) N and moment M_b N·m."""
    w2 = omega_khz * omega_khz
    fz = params.c_t * (w2[0] + w2[1] + w2[2] + w2[3])
    mx = params.c_t * params.arm_m * (w2[1] - w2[3])
    my = params.c_t * params.arm_m * (w2[2] - w2[0])
    mz = params.c_d * (w2[0] + w2[2] - w2[1] - w2[3])
    return ca.vertcat(0, 0, fz), ca.vertcat(mx, my, mz)


def quadrotor_rhs(xi: ca.SX, tau_nm: ca.SX, params: QuadrotorParams) -> ca.SX:
    """Eq (9): ξ̇ = f(ξ, u); ξ (16,), u = τ (4,) N·m, returns (16,)."""
    euler = xi[StateIndex.EULER]
    v_b = xi[StateIndex.VEL_BODY]
    w_b = xi[StateIndex.RATE_BODY]
    omega = xi[StateIndex.OMEGA]
    R = rotation_body_to_inertial(euler)
    J = ca.diag(ca.DM(params.inertia_kgm2))
    f_b, m_b = rotor_wrench(omega, params)
    gravity_i = ca.DM([0.0, 0.0, params.gravity_mps2])
    p_dot = R @ v_b
    euler_dot = euler_rate_matrix(euler) @ w_b
    v_dot = f_b / params.mass_kg - R.T @ gravity_i - ca.cross(w_b, v_b)
    w_dot = ca.solve(J, m_b - ca.cross(w_b, J @ w_b))
    omega_dot = params.rotor_gain * (tau_nm - params.c_d * omega * omega - params.d_rotor * omega)
    return ca.vertcat(p_dot, euler_dot, v_dot, w_dot, omega_dot)


def rk4_step(f: ca.Function, x: ca.SX, u: ca.SX, h: float) -> ca.SX:
    """One explicit RK4 step of length ``h`` s with ``u`` held constant."""
    k1 = f(x, u)
    k2 = f(x + h / 2 * k1, u)
    k3 = f(x + h / 2 * k2, u)
    k4 = f(x + h * k3, u)
    return x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


class Model(Protocol):
    """The dynamics role: continuous RHS and a discrete step, both CasADi Functions."""

    params: QuadrotorParams

    def rhs(self) -> ca.Function: ...

    def discrete(self, dt_s: float, substeps: int = 1) -> ca.Function: ...


@dataclass(frozen=True)
class QuadrotorModel:
    """Eq (9) as CasADi Functions; the one definition every role uses."""

    params: QuadrotorParams = QuadrotorParams()

    def rhs(self) -> ca.Function:
        """``f(xi[16], tau_nm[4]) -> xi_dot[16]``."""
        xi = ca.SX.sym("xi", NX)
        u = ca.SX.sym("tau_nm", NU)
        return ca.Function("f", [xi, u], [quadrotor_rhs(xi, u, self.params)], ["xi", "tau_nm"], ["xi_dot"])

    def discrete(self, dt_s: float, substeps: int = 1) -> ca.Function:
        """``F(xi, tau_nm) -> xi_next`` over ``dt_s`` with ``substeps`` RK4 steps (eq 16)."""
        if not (dt_s > 0 and math.isfinite(dt_s)):
            raise ValueError(f"dt_s must be positive, got {dt_s!r}")
        if substeps < 1:
            raise ValueError(f"substeps must be >= 1, got {substeps!r}")
        f = self.rhs()
        xi = ca.SX.sym("xi", NX)
        u = ca.SX.sym("tau_nm", NU)
        x = xi
        h = dt_s / substeps
        for _ in range(substeps):
            x = rk4_step(f, x, u, h)
        return ca.Function("F", [xi, u], [x], ["xi", "tau_nm"], ["xi_next"])


@dataclass(frozen=True)
class Scaling:
    """Normalization used by the OCPs (paper IV.A.1, "model scaling").

    Decision variables are ``x̃ = ξ / x_scale`` and ``ũ = τ / u_scale``: rotor
    speeds divided by Ω̄ (0.09 kHz) and torques by τ̄ (0.1285 N·m), so that both
    live in [0, 1] and [-1, 1] like the other states (m, rad, m/s, rad/s, all
    O(0.1-1) in this task).  Weights of Table II apply to scaled variables.
    """

    x_scale: tuple[float, ...]
    u_scale: tuple[float, ...]

    @classmethod
    def for_params(cls, params: QuadrotorParams) -> "Scaling":
        xs = [1.0] * NX
        for i in range(StateIndex.OMEGA.start, StateIndex.OMEGA.stop):
            xs[i] = params.omega_max_khz
        return cls(tuple(xs), (params.tau_max_nm,) * NU)

    @property
    def x(self) -> np.ndarray:
        return np.asarray(self.x_scale)

    @property
    def u(self) -> np.ndarray:
        return np.asarray(self.u_scale)
