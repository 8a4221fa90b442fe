"""The mixed-initiative NMPC (Problem 1, eq 2) on top of the shared RTI machinery.

Cost (eq 2a) with the convex combination driven by λ_k:

* task variables η = p (3): weight (1 − λ) Q_η, reference ηʳ over the horizon;
* human-input variables ν = (φ, θ, Ω₁..Ω₄) (6): weight λ Q_ν, reference νʳ held
  constant over the horizon (Assumption 1), or one per stage (``[safety] pilot_lookahead``,
  :mod:`minmpc.service.lookahead`);
* additional outputs h = (ψ, v_b, ω) (7, eq 14): weight (1 − λ) Q_e, eʳ = 0 (eq 15);
* inputs: weight (1 − λ) R on ``ũ − ũ_hov`` (see docs/controller.md: the paper
  writes ``uᵀ R u``; penalizing torques around the hover torque instead keeps
  the R term from fighting gravity; ``input_reference="zero"`` restores the
  literal form);
* terminal cost M: the same without the input term.

Weights apply to scaled variables (Ω / Ω̄, τ / τ̄; see :class:`minmpc.model.Scaling`).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass

import numpy as np

from minmpc.layout import TUBE_RADIUS_DEFAULT_M
from minmpc.model import NU, NX, QuadrotorModel, Scaling, StateIndex
from minmpc.ocp import INPUT_NAMES, STATE_NAMES, LsqCost, OcpSettings, RtiOcp, RtiResult, selection

ETA_NAMES = ("x", "y", "z")
NU_NAMES = ("phi", "theta", "omega1", "omega2", "omega3", "omega4")
H_NAMES = ("psi", "vx", "vy", "vz", "wx", "wy", "wz")
N_ETA, N_NU, N_H = len(ETA_NAMES), len(NU_NAMES), len(H_NAMES)
SLICE_ETA = slice(0, N_ETA)
SLICE_NU = slice(N_ETA, N_ETA + N_NU)
SLICE_H = slice(N_ETA + N_NU, N_ETA + N_NU + N_H)
SLICE_U = slice(N_ETA + N_NU + N_H, N_ETA + N_NU + N_H + NU)


@dataclass(frozen=True)
class MiWeights:
    """Table II weights (diagonals, scaled variables)."""

    q_eta: tuple[float, ...] = (100.0, 100.0, 200.0)
    q_nu: tuple[float, ...] = (800.0,) * 6
    q_e: tuple[float, ...] = (10.0, 3.0, 3.0, 3.0, 3.0, 3.0, 10.0)
    r: tuple[float, ...] = (70.0,) * 4
    q_eta_terminal: tuple[float, ...] = (100.0, 100.0, 200.0)
    q_nu_terminal: tuple[float, ...] = (800.0,) * 6
    q_e_terminal: tuple[float, ...] = (10.0, 3.0, 3.0, 3.0, 3.0, 3.0, 10.0)

    def __post_init__(self) -> None:
        sizes = {"q_eta": N_ETA, "q_nu": N_NU, "q_e": N_H, "r": NU, "q_eta_terminal": N_ETA,
                 "q_nu_terminal": N_NU, "q_e_terminal": N_H}
        for name, n in sizes.items():
            v = getattr(self, name)
            if len(v) != n or any(not (math.isfinite(x) and x > 0) for x in v):
                raise ValueError(f"MiWeights.{name} must be {n} positive finite numbers, got {v!r}")


@dataclass(frozen=True)
class MiSettings:
    """Mixed-initiative controller settings: OCP, weights, input reference, output normalization.

    The cost is evaluated on normalized outputs (paper IV.A.1: weights should
    express priorities, not signal scales): positions errors are divided by
    ``eta_scale_m`` (m; default None = the tube radius r the controller flies
    with, so that a unit error is the tube boundary whatever r is: Table II's
    0.175 m unless a scenario or MI_R says otherwise,
    :meth:`MixedInitiativeController.set_tube_radius`),
    the human attitude errors by ``attitude_scale_rad`` (default 25°, the full
    stick tilt), rotor speeds by Ω̄ and torques by τ̄ (the decision-variable
    scaling), h = (ψ, v_b, ω) by ``h_scale`` (rad, m/s, rad/s).
    """

    ocp: OcpSettings = OcpSettings()
    weights: MiWeights = MiWeights()
    input_reference: str = "hover"
    eta_scale_m: float | None = None
    attitude_scale_rad: float = math.radians(25.0)
    h_scale: tuple[float, ...] = (1.0,) * 7

    def __post_init__(self) -> None:
        if self.input_reference not in ("hover", "zero"):
            raise ValueError(f"MiSettings.input_reference must be 'hover' or 'zero', got {self.input_reference!r}")
        for name in ("eta_scale_m", "attitude_scale_rad"):
            v = getattr(self, name)
            if v is None and name == "eta_scale_m":
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0):
                raise ValueError(f"MiSettings.{name} must be positive, got {v!r}")
        if len(self.h_scale) != N_H or any(not (math.isfinite(v) and v > 0) for v in self.h_scale):
            raise ValueError(f"MiSettings.h_scale must be {N_H} positive numbers, got {self.h_scale!r}")


def mi_cost() -> LsqCost:
    """Selection matrices of eq (2a): stage (η, ν, h, u), terminal (η, ν, h)."""
    stage_x = ETA_NAMES + NU_NAMES + H_NAMES
    cx_st = np.vstack([selection(STATE_NAMES, stage_x), np.zeros((NU, NX))])
    cu_st = np.vstack([np.zeros((len(stage_x), NU)), np.eye(NU)])
    cx_n = selection(STATE_NAMES, stage_x)
    return LsqCost(cx=cx_st, cu=cu_st, cx_terminal=cx_n, names=stage_x + INPUT_NAMES, names_terminal=stage_x)


class MixedInitiativeController:
    """Problem 1 solved by RTI.  Rates: one :meth:`prepare` + :meth:`feedback` per Δt.

    The controller sees the pilot only as νʳ = (φ_h, θ_h, Ω_h[4]) (rad, kHz).
    """

    def __init__(self, model: QuadrotorModel, settings: MiSettings = MiSettings(),
                 tube_radius_m: float = TUBE_RADIUS_DEFAULT_M) -> None:
        self.model = model
        self.settings = settings
        self.ocp = RtiOcp(model, mi_cost(), settings.ocp)
        self.scaling = Scaling.for_params(model.params)
        self.set_tube_radius(tube_radius_m)
        p = model.params
        u_ref = p.tau_hover_nm / p.tau_max_nm if settings.input_reference == "hover" else 0.0
        self._u_ref = np.full(NU, u_ref)

    @property
    def eta_scale_m(self) -> float:
        """The position errors' scale of the cost, m (``MiSettings.eta_scale_m``, else the tube radius)."""
        return self._eta_scale_m

    def set_tube_radius(self, radius_m: float) -> None:
        """The tube radius r the controller flies with (m, > 0): the position errors' scale of the cost when
        ``MiSettings.eta_scale_m`` is None (from the next :meth:`weights` on; a live MI_R reaches it through
        :meth:`minmpc.service.mistep.MiStep.set_blender`)."""
        if isinstance(radius_m, bool) or not (isinstance(radius_m, (int, float)) and math.isfinite(radius_m)
                                              and radius_m > 0):
            raise ValueError(f"tube radius must be a positive number of metres, got {radius_m!r}")
        s, w = self.settings, self.settings.weights
        self._eta_scale_m = float(radius_m if s.eta_scale_m is None else s.eta_scale_m)
        inv2 = lambda a: 1.0 / np.asarray(a, float) ** 2  # noqa: E731
        se = inv2([self._eta_scale_m] * 3)
        sn = inv2([s.attitude_scale_rad] * 2 + [1.0] * 4)
        sh = inv2(s.h_scale)
        self._w_blend_stage = (np.array(w.q_eta) * se, np.array(w.q_nu) * sn, np.array(w.q_e) * sh, np.array(w.r))
        self._w_blend_term = (np.array(w.q_eta_terminal) * se, np.array(w.q_nu_terminal) * sn,
                              np.array(w.q_e_terminal) * sh)

    def build(self) -> "MixedInitiativeController":
        self.ocp.build()
        return self

    @property
    def horizon_steps(self) -> int:
        return self.settings.ocp.horizon_steps

    @property
    def counters(self):
        return self.ocp.counters

    def initialize(self, xi: np.ndarray, tau_nm: np.ndarray | None = None) -> None:
        """Guess at state ``xi`` (16,) with inputs ``tau_nm`` (4,) N·m (default hover torque) at every stage."""
        self.ocp.initialize(xi, tau_nm)

    def prepare(self) -> float:
        """Preparation phase, part 1: linearize at the shifted iterate.  Returns seconds spent."""
        return self.ocp.prepare()

    def prepare_weights(self, lam: float, one_minus_lam: float | None = None) -> float:
        """Preparation phase, part 2, once the blender has chosen λ: factorize for the weights of λ
        (:meth:`minmpc.ocp.RtiOcp.prepare_weights`).  Returns seconds spent."""
        return self.ocp.prepare_weights(*self.weights(lam, one_minus_lam))

    def shift(self) -> None:
        self.ocp.shift()

    def predicted_positions(self) -> np.ndarray:
        """Predicted p over the horizon of the current iterate, (N+1, 3) m."""
        return self.ocp.predicted_states()[:, StateIndex.POS]

    def weights(self, lam: float, one_minus_lam: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Diagonal stage (20,) and terminal (16,) weights of eq (2a) for λ.

        ``one_minus_lam`` lets the blender pass 1 − λ computed without
        cancellation (λ close to 1); by default it is ``1 - lam``.
        """
        oml = 1.0 - lam if one_minus_lam is None else one_minus_lam
        qe, qn, qh, r = self._w_blend_stage
        qeN, qnN, qhN = self._w_blend_term
        stage = np.concatenate([oml * qe, lam * qn, oml * qh, oml * r])
        term = np.concatenate([oml * qeN, lam * qnN, oml * qhN])
        return stage, term

    def references(self, eta_ref_m: np.ndarray, nu_ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Scaled references: ``eta_ref_m`` (N+1, 3) m; ``nu_ref`` = (φ, θ rad, Ω kHz ×4), (6,) held over
        the horizon (Assumption 1) or (N+1, 6) one per stage (:mod:`minmpc.service.lookahead`)."""
        N = self.horizon_steps
        eta_ref_m = np.asarray(eta_ref_m, float)
        if eta_ref_m.shape != (N + 1, 3):
            raise ValueError(f"eta_ref_m must have shape {(N + 1, 3)}, got {eta_ref_m.shape}")
        nu = np.asarray(nu_ref, float)
        if nu.shape not in ((N_NU,), (N + 1, N_NU)):
            raise ValueError(f"nu_ref must have shape (6,) or {(N + 1, N_NU)}, got {nu.shape}")
        nu_scaled = np.array(nu, float)  # (a copy)
        nu_scaled[..., 2:] = nu[..., 2:] / self.model.params.omega_max_khz
        nu_stages = np.broadcast_to(nu_scaled, (N + 1, N_NU))
        yref = np.zeros((N, N_ETA + N_NU + N_H + NU))
        yref[:, SLICE_ETA] = eta_ref_m[:N]
        yref[:, SLICE_NU] = nu_stages[:N]
        yref[:, SLICE_U] = self._u_ref
        yterm = np.zeros(N_ETA + N_NU + N_H)
        yterm[SLICE_ETA] = eta_ref_m[N]
        yterm[SLICE_NU] = nu_stages[N]
        return yref, yterm

    def feedback(self, xi: np.ndarray, lam: float, eta_ref_m: np.ndarray, nu_ref: np.ndarray,
                 prep_s: float = 0.0, one_minus_lam: float | None = None,
                 tau_box_nm: tuple[np.ndarray, np.ndarray] | None = None,
                 t_start_s: float | None = None, latency_compensated_s: float = 0.0) -> RtiResult:
        """Feedback phase with the newest state ``xi`` (16,), λ ∈ (0, 1) and references.

        ``eta_ref_m`` (N+1, 3) reference positions at t_k .. t_k+N (m, z-up);
        ``nu_ref`` the pilot's νʳ (rad, rad, kHz ×4), (6,) or (N+1, 6) (:meth:`references`); ``tau_box_nm`` tighter
        torque bounds on the first stages (:meth:`minmpc.ocp.RtiOcp.feedback`);
        ``feedback_s`` of the result is timed from ``t_start_s`` (default: this call).
        """
        if t_start_s is None:
            t_start_s = time.perf_counter()
        if not (0.0 < lam < 1.0):
            raise ValueError(f"lambda must lie strictly inside (0, 1), got {lam!r}")
        if one_minus_lam is not None and not (0.0 < one_minus_lam < 1.0):
            raise ValueError(f"one_minus_lam must lie strictly inside (0, 1), got {one_minus_lam!r}")
        yref, yterm = self.references(eta_ref_m, nu_ref)
        ws, wt = self.weights(lam, one_minus_lam)
        return self.ocp.feedback(xi, yref, yterm, ws, wt, prep_s=prep_s, tau_box_nm=tau_box_nm,
                                 t_start_s=t_start_s, latency_compensated_s=latency_compensated_s)

    def with_settings(self, **changes: object) -> MiSettings:
        return dataclasses.replace(self.settings, **changes)
