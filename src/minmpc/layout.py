"""The names every floor shares, with no numerics: the state and input layout, the sticks, the rotor factor.

This module imports nothing but the standard library, so that the wire layer (:mod:`minmpc.proto`),
the command lines' argument parsers and any tool that only reads or writes messages can know the
layout without loading CasADi or NumPy.  The model (:mod:`minmpc.model`) and the pilots
(:mod:`minmpc.pilot`) build on these definitions and re-export them under their old names.

State ξ (``NX`` = 16, SI units except rotor speeds in kHz; frames: ENU inertial, FLU body, see
:mod:`minmpc.model`)::

    pos_m (3) | euler_rad (3) | vel_body_mps (3) | rate_body_radps (3) | omega_khz (4)

Input u (``NU`` = 4): rotor torques ``tau_nm``.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

__all__ = ["KHZ_TO_RAD_PER_S", "NU", "NX", "ROTOR_FACTORS", "RotorFactor", "StateIndex", "StickInput",
           "TUBE_RADIUS_DEFAULT_M", "TUBE_RADIUS_MAX_M"]

NX = 16
NU = 4


class StateIndex:
    """Named slices into the 16-vector ξ.  Use these, never raw numbers."""

    POS = slice(0, 3)
    EULER = slice(3, 6)
    ROLL = 3
    PITCH = 4
    YAW = 5
    VEL_BODY = slice(6, 9)
    RATE_BODY = slice(9, 12)
    OMEGA = slice(12, 16)


KHZ_TO_RAD_PER_S = 1000.0
"""Rotor speeds are in kHz as Table I's units imply (C_T in N/kHz²): 1 kHz = 1000 s⁻¹ (rad/s)."""


class RotorFactor(enum.Enum):
    """The factor in front of eq (9)'s rotor row, Ω̇ = k_Ω (τ − C_D Ω⊙Ω − d Ω).

    * ``JM`` (``"jm"``, the default): k_Ω = 1 / (1000 J_m).  The rotor's torque
      balance J_m dΩ_rad/dt = τ − …, with Ω in kHz (Ω_rad = 1000 Ω), gives
      dΩ/dt [kHz/s] = (τ − …) [N·m] / (1000 J_m) [kg·m²·(rad/s)/kHz]:
      12.5 kHz/s per N·m for J_m = 0.08 g·m²; rotor time constant ≈ 44 ms at hover.
    * ``PAPER_LITERAL`` (``"paper-literal"``): k_Ω = 1/m as eq (9) is printed,
      0.96 kHz/s per N·m; time constant ≈ 0.57 s (13× slower).
    """

    JM = "jm"
    PAPER_LITERAL = "paper-literal"

    @classmethod
    def parse(cls, text: str) -> "RotorFactor":
        """``"jm"`` or ``"paper-literal"`` -> the member; ValueError naming the choices otherwise."""
        try:
            return cls(text)
        except ValueError:
            raise ValueError(f"rotor factor must be one of {', '.join(repr(m.value) for m in cls)}, "
                             f"got {text!r}") from None


ROTOR_FACTORS = tuple(m.value for m in RotorFactor)
"""The spellings :meth:`RotorFactor.parse` accepts (command lines, scenario files)."""


TUBE_RADIUS_DEFAULT_M = 0.175
"""r, the radius of the working-condition ball B around the reference (eq 3, Table II), m."""
TUBE_RADIUS_MAX_M = 2.0
"""The largest r accepted anywhere (0 < r ≤ this): a scenario's ``[blender].radius_m``, the blender's
``BlenderSettings.radius_m`` and the service's MI_R share this one range, so that a scenario that runs in
process also runs as a service, m."""


@dataclass(frozen=True)
class StickInput:
    """Normalized sticks: roll, pitch in [-1, 1] (+ = right / forward), thrust in [0, 1]."""

    roll: float
    pitch: float
    thrust: float
