"""Pilots: the human-input role (paper IV.A.3, eqs 12-13, Remark 1).

Whatever flies the sticks, the controller sees only νʳ = (φ_h, θ_h, Ω_h·1₄)
through :class:`PilotCommand`.  Three pilots implement the :class:`Pilot`
protocol:

* :class:`EmulatedPilot` — a second NMPC (eq 12) with the same constraints
  tracks the same reference; its predicted φ, θ and Ω (eq 13) become the stick
  inputs.  Eq 13 takes stage 1; :attr:`PilotProfile.lead_stage` says which
  stage a profile reads, and both shipped profiles read stage 3 (45 ms, about
  one rotor time constant, 44 ms with the ``jm`` rotor factor): a stage-1
  pilot asks only for the attitude the vehicle is about to have anyway, the
  MI controller holds that request over its horizon (Assumption 1) and brakes
  towards it, and the vehicle drifts off — measured, the experienced weights
  read at stage 1 collide at 4.2 s, at stage 3 they fly the helix within
  0.031 m (docs/pilots.md).  The thrust those Ω imply (eq 11a) maps back to
  ``Ω_ss·1₄`` through Remark 1, exactly as a real thrust stick would, and the
  attitude goes through the same stick limits (maximum tilt).
* profiles ``novice`` and ``experienced`` (:data:`PILOT_PROFILES`) differ only in
  the weights of eq 12, as in the paper: heavy tracking weights for the
  experienced pilot, small position and velocity weights and light damping
  (Q₃, Q₄) for the novice, whose inputs then oscillate and stray.  Two human
  traits can be added per profile (a reaction delay and a stick update
  period); the shipped profiles use neither.
* :class:`ReplayPilot` — plays a recorded stick file.

Stick normalization (the one the MAVLink input uses too): ``roll`` and
``pitch`` in [-1, 1], ``thrust`` in [0, 1].  ``roll = +1`` is full right stick
and commands ``φ_h = +max_tilt`` (right wing down: the vehicle accelerates to
its right, −y in the model's FLU body frame); ``pitch = +1`` is full forward
stick and commands ``θ_h = +max_tilt`` (nose down in the model's z-up ZYX
convention: the vehicle accelerates forward, +x); ``thrust = 1`` is
``F_max = 4 C_T Ω̄²``.
"""

from __future__ import annotations

import csv
import math
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Protocol

import numpy as np

from .layout import StickInput  # (defined without numerics for the wire layer; re-exported here)
from .model import NU, NX, QuadrotorModel, QuadrotorParams, StateIndex
from .ocp import INPUT_NAMES, STATE_NAMES, LsqCost, OcpSettings, RtiOcp, selection


class PilotError(ValueError):
    """A pilot could not be configured (bad profile, bad stick file)."""


@dataclass(frozen=True)
class PilotCommand:
    """The pilot's νʳ: ``roll_rad``, ``pitch_rad`` (model frame, ZYX), ``omega_khz`` Ω_ss (kHz)."""

    roll_rad: float
    pitch_rad: float
    omega_khz: float

    def nu_ref(self) -> np.ndarray:
        """νʳ = (φ_h, θ_h, Ω_ss ×4), shape (6,), rad and kHz."""
        return np.array([self.roll_rad, self.pitch_rad] + [self.omega_khz] * 4)

    def thrust_n_for(self, params: QuadrotorParams) -> float:
        """Total thrust 4 C_T Ω_ss² (N) that this command asks for."""
        return 4.0 * params.c_t * self.omega_khz ** 2


@dataclass(frozen=True)
class StickMapping:
    """Sticks <-> νʳ.  ``max_tilt_rad`` full-stick attitude; thrust full scale 4 C_T Ω̄²."""

    params: QuadrotorParams
    max_tilt_rad: float = math.radians(25.0)

    def __post_init__(self) -> None:
        if not (0.0 < self.max_tilt_rad < math.radians(60.0)):
            raise ValueError(f"StickMapping.max_tilt_rad must be in (0, 60 deg), got {self.max_tilt_rad!r}")

    @property
    def thrust_max_n(self) -> float:
        return 4.0 * self.params.c_t * self.params.omega_max_khz ** 2

    def to_command(self, sticks: StickInput) -> PilotCommand:
        """Remark 1: thrust -> Ω_ss; attitude sticks scaled by the maximum tilt (inputs clipped)."""
        vals = (sticks.roll, sticks.pitch, sticks.thrust)
        if not all(math.isfinite(v) for v in vals):
            raise ValueError(f"stick input must be finite, got {sticks!r}")
        roll = min(max(sticks.roll, -1.0), 1.0)
        pitch = min(max(sticks.pitch, -1.0), 1.0)
        thrust = min(max(sticks.thrust, 0.0), 1.0)
        omega = math.sqrt(thrust * self.thrust_max_n / (4.0 * self.params.c_t))  # omega_ss_from_thrust, scalar
        return PilotCommand(roll * self.max_tilt_rad, pitch * self.max_tilt_rad, omega)

    def to_sticks(self, roll_rad: float, pitch_rad: float, thrust_n: float) -> StickInput:
        """Attitude and total thrust -> sticks, saturated at the stick limits."""
        return StickInput(
            roll=min(max(roll_rad / self.max_tilt_rad, -1.0), 1.0),
            pitch=min(max(pitch_rad / self.max_tilt_rad, -1.0), 1.0),
            thrust=min(max(thrust_n / self.thrust_max_n, 0.0), 1.0),
        )


class Pilot(Protocol):
    """The human-input role.  Called once per controller step with the vehicle state."""

    name: str

    def reset(self, t_s: float, xi: np.ndarray) -> None: ...

    def command(self, t_s: float, xi: np.ndarray) -> PilotCommand: ...

    def prepare_next(self, t_next_s: float) -> None:
        """Between two steps: the next :meth:`command`'s work that does not need its state (optional
        speed-up; the next command is the same with or without it)."""
        ...


@dataclass(frozen=True)
class PilotProfile:
    """Weights of eq 12 (diagonals, scaled variables) and human timing traits.

    ``q_pos`` Q1 on p − pʳ; ``q_att`` Q2 on γ; ``q_vel`` Q3 on v_b; ``q_rate`` Q4
    on ω; ``q_omega`` Q5 on Ω − Ω_hov; ``r_tau`` R1 on τ − τ_hov; terminal
    weights are ``terminal_factor`` times the stage ones.  ``reaction_delay_s``:
    the pilot acts on the state this long ago; ``update_period_s``: sticks are
    moved only this often (zero-order hold in between).
    """

    name: str
    q_pos: tuple[float, float, float]
    q_att: tuple[float, float, float]
    q_vel: tuple[float, float, float]
    q_rate: tuple[float, float, float]
    q_omega: float
    r_tau: float
    terminal_factor: float = 1.0
    reaction_delay_s: float = 0.0
    update_period_s: float = 0.015
    lead_stage: int = 1

    def __post_init__(self) -> None:
        for fname in ("q_pos", "q_att", "q_vel", "q_rate"):
            v = getattr(self, fname)
            if len(v) != 3 or any(not (math.isfinite(x) and x > 0) for x in v):
                raise ValueError(f"PilotProfile.{fname} must be 3 positive numbers, got {v!r}")
        for fname in ("q_omega", "r_tau", "terminal_factor"):
            if not (math.isfinite(getattr(self, fname)) and getattr(self, fname) > 0):
                raise ValueError(f"PilotProfile.{fname} must be positive")
        if not (0.0 <= self.reaction_delay_s < 2.0):
            raise ValueError("PilotProfile.reaction_delay_s must be in [0, 2) s")
        if not (isinstance(self.lead_stage, int) and self.lead_stage >= 1):
            raise ValueError("PilotProfile.lead_stage must be an integer >= 1")
        if not (0.0 < self.update_period_s < 2.0):
            raise ValueError("PilotProfile.update_period_s must be in (0, 2) s")


PILOT_PROFILES: dict[str, PilotProfile] = {
    # "A heavily weighted sum of squares": tracks within 0.031 m alone, λ stays ≈ 1 (docs/pilots.md).
    "experienced": PilotProfile(
        name="experienced", q_pos=(300.0, 300.0, 400.0), q_att=(5.0, 5.0, 10.0), q_vel=(20.0, 20.0, 20.0),
        q_rate=(2.0, 2.0, 5.0), q_omega=5.0, r_tau=5.0, reaction_delay_s=0.0, update_period_s=0.015,
        lead_stage=3),
    # "Relatively small weights that allow for larger reference deviations": Q1 15x and Q3 100x
    # below the experienced pilot's, so the position error is corrected late and barely damped;
    # flown alone its inputs swing and it leaves the tube and hits the wall, with the MI
    # controller it stays inside and λ drops (docs/pilots.md has the figures).
    "novice": PilotProfile(
        name="novice", q_pos=(20.0, 20.0, 40.0), q_att=(20.0, 20.0, 10.0), q_vel=(0.2, 0.2, 2.0),
        q_rate=(5.0, 5.0, 5.0), q_omega=5.0, r_tau=5.0, reaction_delay_s=0.0, update_period_s=0.015,
        lead_stage=3),
}

PILOT_STAGE = ("x", "y", "z", "phi", "theta", "psi", "vx", "vy", "vz", "wx", "wy", "wz",
               "omega1", "omega2", "omega3", "omega4")


def pilot_cost() -> LsqCost:
    """Eq 12: residual (p − pʳ, γ, v_b, ω, Ω − Ω_hov, τ − τ_hov); terminal without τ."""
    cx = np.vstack([selection(STATE_NAMES, PILOT_STAGE), np.zeros((NU, NX))])
    cu = np.vstack([np.zeros((len(PILOT_STAGE), NU)), np.eye(NU)])
    return LsqCost(cx=cx, cu=cu, cx_terminal=selection(STATE_NAMES, PILOT_STAGE),
                   names=PILOT_STAGE + INPUT_NAMES, names_terminal=PILOT_STAGE)


class EmulatedPilot:
    """A pilot emulated by the NMPC of eq 12 (one RTI step per stick update).

    ``reference`` maps an array of times (s) to positions (…, 3) m, z-up frame.
    """

    def __init__(self, model: QuadrotorModel, profile: PilotProfile, reference: Callable[[np.ndarray], np.ndarray],
                 sticks: StickMapping, ocp_settings: OcpSettings = OcpSettings(deadline_s=math.inf)) -> None:
        self.name = profile.name
        self.model = model
        self.profile = profile
        self.reference = reference
        self.sticks = sticks
        self.ocp = RtiOcp(model, pilot_cost(), ocp_settings)
        self._dt = ocp_settings.dt_s
        p = model.params
        pr = profile
        om_hov = p.omega_hover_khz / p.omega_max_khz
        u_hov = p.tau_hover_nm / p.tau_max_nm
        self._w_stage = np.array(pr.q_pos + pr.q_att + pr.q_vel + pr.q_rate + (pr.q_omega,) * 4 + (pr.r_tau,) * 4)
        self._w_term = pr.terminal_factor * self._w_stage[: len(PILOT_STAGE)]
        self._y_const = np.zeros(len(PILOT_STAGE) + NU)
        self._y_const[12:16] = om_hov
        self._y_const[16:] = u_hov
        self._delay_steps = int(round(pr.reaction_delay_s / self._dt))
        self._hold_steps = max(1, int(round(pr.update_period_s / self._dt)))
        self._history: deque[np.ndarray] = deque(maxlen=self._delay_steps + 1)
        self._k = 0
        self._last: PilotCommand | None = None
        # prepare_next's answer: (step, t_s, command, the iterate before it was computed)
        self._ahead: tuple[int, float, PilotCommand, np.ndarray] | None = None

    def build(self) -> "EmulatedPilot":
        self.ocp.build()
        return self

    def reset(self, t_s: float, xi: np.ndarray) -> None:
        self.ocp.initialize(xi)
        self._history.clear()
        self._k = 0
        self._last = None
        self._ahead = None

    def _solve(self, t_s: float, xi_seen: np.ndarray) -> PilotCommand:
        N = self.ocp.horizon_steps
        ts = t_s + self._dt * np.arange(N + 1)
        ref = self.reference(ts)
        yref = np.tile(self._y_const, (N, 1))
        yref[:, 0:3] = ref[:N]
        yterm = self._y_const[: len(PILOT_STAGE)].copy()
        yterm[0:3] = ref[N]
        if not self.ocp.prepared:
            self._prepare()
        res = self.ocp.feedback(xi_seen, yref, yterm, self._w_stage, self._w_term)
        self.ocp.shift()
        x1 = res.x_pred[min(self.profile.lead_stage, N)]
        # eq 13 then Remark 1: the pilot's Ω at stage 1 is turned into a total
        # thrust and back, so only what a thrust stick can express survives.
        thrust = self.model.params.c_t * float(np.sum(x1[StateIndex.OMEGA] ** 2))
        st = self.sticks.to_sticks(float(x1[StateIndex.ROLL]), float(x1[StateIndex.PITCH]), thrust)
        return self.sticks.to_command(st)

    def _prepare(self) -> None:
        self.ocp.prepare()
        self.ocp.prepare_weights(self._w_stage, self._w_term)

    def command(self, t_s: float, xi: np.ndarray) -> PilotCommand:
        self._history.append(np.asarray(xi, float).copy())
        ahead, self._ahead = self._ahead, None
        if ahead is not None:
            k, t_ahead, cmd, w_before = ahead
            if k == self._k and abs(t_ahead - t_s) <= 1e-6:  # telemetry times are whole ms
                self._last = cmd
                self._k += 1
                return cmd
            self.ocp.restore_iterate(w_before)  # computed for another instant: undone, solved below
        if self._last is None or self._k % self._hold_steps == 0:
            seen = self._history[0]  # oldest kept = reaction_delay ago (or the first state)
            self._last = self._solve(t_s, seen)
        self._k += 1
        return self._last

    def prepare_next(self, t_next_s: float) -> None:
        """Between steps: with a reaction delay the next command depends only on states already seen,
        so it is computed now, exactly as :meth:`command` would (and used if the next state is for
        ``t_next_s``); without one, the linearization and factorization are done now."""
        if self._ahead is not None or not self._history:
            return
        if not (self._last is None or self._k % self._hold_steps == 0):
            return  # the next command holds the sticks: nothing to compute
        if self._delay_steps >= 1:
            h = self._history
            # history[0] after the next append: the next state pushes the oldest out once the deque is full
            seen = h[1] if len(h) == h.maxlen else h[0]
            w_before = self.ocp.iterate()
            self._ahead = (self._k, float(t_next_s), self._solve(float(t_next_s), seen), w_before)
        elif not self.ocp.prepared:
            self._prepare()


@dataclass(frozen=True)
class StickSample:
    t_s: float
    sticks: StickInput


_STICK_RANGES = (("roll", -1.0, 1.0), ("pitch", -1.0, 1.0), ("thrust", 0.0, 1.0))


def _stick_row(path: Path, lineno: int, row: list[str]) -> StickSample:
    """One data line of a stick file, checked: 4 finite numbers, the sticks in their ranges."""
    if len(row) != 4:
        raise PilotError(f"{path}:{lineno}: expected 4 columns, got {len(row)}")
    try:
        t, *sticks = (float(c) for c in row)
    except ValueError:
        raise PilotError(f"{path}:{lineno}: non-numeric value in {row!r}") from None
    if not all(math.isfinite(v) for v in (t, *sticks)):
        raise PilotError(f"{path}:{lineno}: non-finite value in {row!r}")
    for (name, lo, hi), v in zip(_STICK_RANGES, sticks):
        if not lo <= v <= hi:
            raise PilotError(f"{path}:{lineno}: {name} must be in [{lo:g}, {hi:g}], got {v}")
    return StickSample(t, StickInput(*sticks))


def load_stick_file(path: Path) -> list[StickSample]:
    """Read a stick CSV: header ``t_s, roll, pitch, thrust``; times strictly increasing.

    Errors name the file, line and column.
    """
    path = Path(path)
    if not path.is_file():
        raise PilotError(f"stick file not found: {path}")
    samples: list[StickSample] = []
    with path.open(newline="") as f:
        reader = csv.reader(f)
        try:
            header = [h.strip() for h in next(reader)]
        except StopIteration:
            raise PilotError(f"{path}: empty stick file") from None
        if header != ["t_s", "roll", "pitch", "thrust"]:
            raise PilotError(f"{path}:1: header must be 't_s, roll, pitch, thrust', got {', '.join(header)!r}")
        for lineno, row in enumerate(reader, start=2):
            if not row or all(not c.strip() for c in row):
                continue
            sample = _stick_row(path, lineno, row)
            if samples and sample.t_s <= samples[-1].t_s:
                raise PilotError(f"{path}:{lineno}: t_s must increase strictly ({sample.t_s} after "
                                 f"{samples[-1].t_s})")
            samples.append(sample)
    if not samples:
        raise PilotError(f"{path}: no samples")
    return samples


def write_stick_file(path: Path, samples: list[StickSample]) -> None:
    """Write samples in the format :func:`load_stick_file` reads."""
    with Path(path).open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["t_s", "roll", "pitch", "thrust"])
        for s in samples:
            # float() first: NumPy 2 reprs np.float64 as 'np.float64(0.1)', which is not a number
            w.writerow([repr(float(v)) for v in (s.t_s, s.sticks.roll, s.sticks.pitch, s.sticks.thrust)])


class ReplayPilot:
    """Plays a recorded stick file with zero-order hold (the last sample at or before t)."""

    def __init__(self, samples: list[StickSample], sticks: StickMapping, name: str = "replay") -> None:
        if not samples:
            raise PilotError("ReplayPilot needs at least one sample")
        self.name = name
        self.sticks = sticks
        self._t = np.array([s.t_s for s in samples])
        self._cmds = [sticks.to_command(s.sticks) for s in samples]

    @classmethod
    def from_file(cls, path: Path, sticks: StickMapping) -> "ReplayPilot":
        return cls(load_stick_file(path), sticks)

    def reset(self, t_s: float, xi: np.ndarray) -> None:
        return None

    def command(self, t_s: float, xi: np.ndarray) -> PilotCommand:
        i = int(np.searchsorted(self._t, t_s, side="right")) - 1
        return self._cmds[max(i, 0)]

    def prepare_next(self, t_next_s: float) -> None:
        return None  # a table look-up: nothing to do ahead
