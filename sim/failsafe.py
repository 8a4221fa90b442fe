"""The simulated vehicle's own failsafe: what its autopilot flies while no valid rotor command arrives.

A real vehicle does not hold its last motor outputs when its offboard controller falls silent: PX4 and
ArduPilot switch to a mode of their own (Hold, Land) flown by their onboard attitude controller.  The
simulator stands for that vehicle, so in real time, once no valid command came for
``--command-timeout-s`` (:class:`minmpc.sim.simproc.SimSettings`), it flies one of
:class:`FailsafeMode`:

* ``hold`` (the default): level the vehicle and damp its velocity — a cascade of a velocity loop
  (inertial acceleration −k_v v, horizontal part capped), a geometric attitude loop on SO(3)
  (Lee, Leok, McClamroch 2010: e_R = ½ (R_dᵀR − RᵀR_d)^∨, M = −K_R e_R − K_ω ω + ω × Jω, with the
  desired body z axis along the wanted force and the current heading kept), the mixer of eqs 10–11
  solved for the rotor speeds' squares, and per rotor the torque that holds the wanted speed,
  C_D Ω_d² + d Ω_d, plus a proportional term on the speed error (eq 9's rotor row);
* ``hover-torque``: every rotor at the hover torque (the simulator before this module): the rotor
  speeds converge to hover, nothing levels the vehicle, which coasts and falls if tilted.

The failsafe computes once per control period and the torque is held over it, as a command would be.
The rotor-speed gain K_Ω follows the rotors (:class:`minmpc.layout.RotorFactor`): it is chosen so that
a rotor's speed error shrinks by the factor ``rotor_speed_pole`` per period under that hold (K_Ω ≈ 1.9
N·m/kHz with the ``jm`` factor, ≈ 40 with ``paper-literal``, whose rotors are 13x slower).  Measured
(tests/test_failsafe.py) from 15° of roll, 10° of pitch, 1.2 m/s and 0.6 rad/s: level and still within
3 s with either factor, 0.3-0.6 m from where the failsafe began; at hover torque the same vehicle is
tens of metres away.  Frames as the model's: inertial ENU (z up), body FLU, ZYX Euler angles.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

from minmpc.layout import StateIndex
from minmpc.model import QuadrotorParams
from minmpc.proto.frames import rotation_zyx

__all__ = ["FAILSAFE_MODES", "FailsafeMode", "FailsafeSettings", "HoldFailsafe"]


class FailsafeMode(enum.Enum):
    """What the simulated vehicle flies without valid commands (module docstring)."""

    HOLD = "hold"
    HOVER_TORQUE = "hover-torque"


FAILSAFE_MODES = tuple(m.value for m in FailsafeMode)
"""The spellings ``--failsafe`` accepts."""


@dataclass(frozen=True)
class FailsafeSettings:
    """Gains of the ``hold`` failsafe.

    ``attitude_bandwidth_radps`` the roll/pitch loop's natural frequency, ``yaw_bandwidth_fraction`` the
    yaw loop's as a fraction of it, ``damping`` both loops' damping ratio; ``velocity_bandwidth_fraction``
    the velocity loop's gain k_v (1/s) as a fraction of the attitude bandwidth;
    ``max_horizontal_accel_mps2`` caps the wanted horizontal acceleration (the tilt: atan(3 / 9.81) = 17°
    at the default); ``rotor_speed_pole`` the factor by which a rotor's speed error shrinks per control
    period (0 < pole < its open-loop decay; module docstring).
    """

    attitude_bandwidth_radps: float = 8.0
    yaw_bandwidth_fraction: float = 0.4
    damping: float = 0.8
    velocity_bandwidth_fraction: float = 0.25
    max_horizontal_accel_mps2: float = 3.0
    rotor_speed_pole: float = 0.4

    def __post_init__(self) -> None:
        for name in ("attitude_bandwidth_radps", "yaw_bandwidth_fraction", "damping", "velocity_bandwidth_fraction",
                     "max_horizontal_accel_mps2", "rotor_speed_pole"):
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"FailsafeSettings.{name} must be a finite positive number, got {v!r}")
        for name in ("yaw_bandwidth_fraction", "velocity_bandwidth_fraction", "rotor_speed_pole"):
            if getattr(self, name) >= 1.0:
                raise ValueError(f"FailsafeSettings.{name} must be below 1, got {getattr(self, name)!r}")


class HoldFailsafe:
    """The ``hold`` failsafe for a vehicle of ``params`` computing once per ``period_s`` (s):
    :meth:`torque_nm` maps the state to rotor torques."""

    def __init__(self, params: QuadrotorParams, period_s: float, settings: FailsafeSettings | None = None) -> None:
        if not (math.isfinite(period_s) and period_s > 0):
            raise ValueError(f"HoldFailsafe: period_s must be positive, got {period_s!r}")
        self.params = params
        self.settings = s = settings or FailsafeSettings()
        p = params
        # rotor speed error under a held torque with gain K: e' = decay e - (1 - decay) K / K0 e, where K0 is
        # the rotor's own linearized drag, decay its open-loop decay over one period; K puts e' at the pole
        k0 = 2.0 * p.c_d * p.omega_hover_khz + p.d_rotor
        decay = math.exp(-p.rotor_gain * k0 * period_s)
        if s.rotor_speed_pole >= decay:
            raise ValueError(f"FailsafeSettings.rotor_speed_pole must be below the rotors' own decay over one "
                             f"period, {decay:.3f}, got {s.rotor_speed_pole!r}")
        self.rotor_speed_gain_nm_per_khz = k0 * (decay - s.rotor_speed_pole) / (1.0 - decay)
        wn = np.array([1.0, 1.0, s.yaw_bandwidth_fraction]) * s.attitude_bandwidth_radps
        self._J = np.asarray(p.inertia_kgm2, float)
        self._k_r = self._J * wn * wn
        self._k_w = 2.0 * s.damping * wn * self._J
        self.velocity_gain_per_s = s.velocity_bandwidth_fraction * s.attitude_bandwidth_radps
        ctl = p.c_t * p.arm_m
        # eqs 10-11: (F_z, M_x, M_y, M_z) = MIX @ Ω⊙Ω  (rotor 1 on +x, 2 on +y, 3 on -x, 4 on -y)
        self._mix_inv = np.linalg.inv(np.array([
            [p.c_t, p.c_t, p.c_t, p.c_t],
            [0.0, ctl, 0.0, -ctl],
            [-ctl, 0.0, ctl, 0.0],
            [p.c_d, -p.c_d, p.c_d, -p.c_d],
        ]))

    def torque_nm(self, xi: np.ndarray) -> np.ndarray:
        """Rotor torques (4,) N·m, within ±τ_max, for the state ξ (16,) ENU/FLU."""
        p, s = self.params, self.settings
        roll, pitch, yaw = (float(a) for a in xi[StateIndex.EULER])
        R = rotation_zyx(roll, pitch, yaw)
        w_b = np.asarray(xi[StateIndex.RATE_BODY], float)
        v_i = R @ np.asarray(xi[StateIndex.VEL_BODY], float)
        # velocity loop: the wanted inertial acceleration, its horizontal part capped (the tilt)
        acc = -self.velocity_gain_per_s * v_i
        h = math.hypot(acc[0], acc[1])
        if h > s.max_horizontal_accel_mps2:
            acc[:2] *= s.max_horizontal_accel_mps2 / h
        force = p.mass_kg * (acc + np.array([0.0, 0.0, p.gravity_mps2]))
        b3 = force / np.linalg.norm(force)
        heading = np.array([math.cos(yaw), math.sin(yaw), 0.0])
        b2 = np.cross(b3, heading)
        b2 /= np.linalg.norm(b2)
        Rd = np.column_stack([np.cross(b2, b3), b2, b3])
        E = 0.5 * (Rd.T @ R - R.T @ Rd)
        e_r = np.array([E[2, 1], E[0, 2], E[1, 0]])
        moment = -self._k_r * e_r - self._k_w * w_b + np.cross(w_b, self._J * w_b)
        thrust = float(force @ R[:, 2])
        w2 = self._mix_inv @ np.array([thrust, *moment])
        w2 = np.clip(w2, p.omega_min_khz ** 2, p.omega_max_khz ** 2)
        omega_d = np.sqrt(w2)
        omega = np.asarray(xi[StateIndex.OMEGA], float)
        tau = p.c_d * w2 + p.d_rotor * omega_d + self.rotor_speed_gain_nm_per_khz * (omega_d - omega)
        return np.clip(tau, -p.tau_max_nm, p.tau_max_nm)
