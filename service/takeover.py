"""Taking over a flight in progress without a torque spike.

When the controller (re)starts while the vehicle is already flying — a service
restarted during a real-time flight, arming again after a disarm, the
simulator link coming back — its first plan is built from scratch: one RTI
iteration from a guess at the current state.  That plan is optimal for the
cost, and the cost wants the rotors back where the references are at once:
measured in process after a 0.6 s failsafe, the first command steps by
0.015 N·m from the torque the simulator was holding with the 44 ms ``jm``
rotor (10× a normal flight step of 0.0015 N·m), and by 0.07–0.2 N·m (up to
1.6 τ_max) with the 0.57 s ``paper-literal`` one.

:class:`TorqueTakeover` is a slew limit applied *inside* the QP, as
tightened input bounds, so that the plan knows it: at the k-th step of a
takeover, for every stage i of the horizon,

    τ_prev − (i + 1)·s_k  ≤  τ_i  ≤  τ_prev + (i + 1)·s_k,    s_k = s_0 · 2^(k / doubling_steps),

with τ_prev the torque applied over the last step (at the start: the one the
simulator reports in ``MINMPC_ROTOR_SPEED.tau_nm``) and s_0 =
``slew_nm_per_step``.  The first command moves by at most s_0 from the held
torque, and the limit widens geometrically until it cannot bind (s_k ≥ 2 τ_max:
24 steps = 0.35 s with the defaults) or the command has stayed clear of it for
``release_after_steps`` steps.

Why it widens, and the price: a limit that stays tight keeps a controller that
wants to recover (the vehicle drifted during the outage) on its bound, and the
rate-limited loop can oscillate — a constant 0.01 N·m limit that stayed active
for seconds under CPU load ended in a wall.  Even the widening limit costs
tracking when the outage was long enough for the vehicle to fall or slide
(in-process handovers, helix-novice, fixed roll stick 0.15/0.3, takeover after
4 or 9.5 s of flight; the harness of tests/test_takeover.py; measured with the
``paper-literal`` rotor):

=================  ========================  ===========================
outage (failsafe)  largest step: limit/none  worst deviation: limit/none
=================  ========================  ===========================
0.5 s              0.015–0.065 / 0.04–0.20   0.08–0.17 / 0.08–0.15 m
0.8 s              0.03–0.25 / 0.14–0.23     0.14–0.55 / 0.13–0.45 m
=================  ========================  ===========================

so ``slew_nm_per_step`` (``minmpc service --takeover-slew-nm``) is the
operator's choice between a smooth takeover and full authority at once (0
disables the limit).  It never applies to a start at t = 0 from hover (the
paper's start, eq 2 unchanged).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

TOUCH_TOL_NM = 1e-6
"""Stage-0 torque this close to the limit counts as "on the limit" (the QP's 1e-6 scaled tolerance ≈ 1.3e-7 N·m)."""


@dataclass(frozen=True)
class TakeoverSettings:
    """``slew_nm_per_step``: the first step's largest torque change (N·m; default 0.01, just above the
    largest step of normal real-time flight, 0.008); ``doubling_steps``: the limit doubles every this many
    steps (default 5, 75 ms); ``release_after_steps``: steps clear of the limit before it is released."""

    slew_nm_per_step: float = 0.01
    doubling_steps: int = 5
    release_after_steps: int = 10

    def __post_init__(self) -> None:
        if not (math.isfinite(self.slew_nm_per_step) and self.slew_nm_per_step > 0):
            raise ValueError(f"TakeoverSettings.slew_nm_per_step must be positive, got {self.slew_nm_per_step!r}")
        for name in ("doubling_steps", "release_after_steps"):
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, int) and v >= 1):
                raise ValueError(f"TakeoverSettings.{name} must be an integer >= 1, got {v!r}")

    def slew_at(self, k: int) -> float:
        """s_k: the largest torque change allowed at the k-th step of a takeover (N·m)."""
        return self.slew_nm_per_step * 2.0 ** (k / self.doubling_steps)


class TakeoverEvent(enum.Enum):
    RELEASED = "released"   # the command stayed clear of the limit: normal control from the next step
    WIDENED = "widened"     # the limit grew past 2 τ_max, where it cannot bind


class TorqueTakeover:
    """The slew limit of a takeover (module docstring).  One per controller; :meth:`start` on each takeover."""

    def __init__(self, horizon_steps: int, tau_max_nm: float, settings: TakeoverSettings = TakeoverSettings()) -> None:
        if horizon_steps < 1:
            raise ValueError(f"horizon_steps must be >= 1, got {horizon_steps!r}")
        self.settings = settings
        self.tau_max_nm = float(tau_max_nm)
        self._stages = np.arange(1, horizon_steps + 1, dtype=float)[:, None]  # (N, 1): i + 1
        self._prev: np.ndarray | None = None
        self._k = 0
        self._clear_steps = 0
        self.takeovers = 0
        self.limited_steps = 0  # steps whose command sat on the limit, over all takeovers

    @property
    def active(self) -> bool:
        return self._prev is not None

    @property
    def slew_nm(self) -> float:
        """This step's s_k (N·m)."""
        return self.settings.slew_at(self._k)

    def start(self, tau_applied_nm: np.ndarray) -> None:
        """Begin a takeover from the torques (4,) N·m applied to the vehicle now."""
        tau = np.asarray(tau_applied_nm, float)
        if tau.shape != (4,) or not np.all(np.isfinite(tau)):
            raise ValueError(f"tau_applied_nm must be 4 finite torques, got {tau_applied_nm!r}")
        self._prev = np.clip(tau, -self.tau_max_nm, self.tau_max_nm)
        self._k = 0
        self._clear_steps = 0
        self.takeovers += 1

    def box(self) -> tuple[np.ndarray, np.ndarray] | None:
        """This step's torque bounds (lo, hi), each (N, 4) N·m, or None when no takeover is active."""
        if self._prev is None:
            return None
        ramp = self.slew_nm * self._stages
        return self._prev[None, :] - ramp, self._prev[None, :] + ramp

    def clip(self, tau_nm: np.ndarray) -> np.ndarray:
        """The command held to the stage-0 limit (a fallback command of a failed QP may lie outside it)."""
        if self._prev is None:
            return np.asarray(tau_nm, float)
        s = self.slew_nm
        return np.clip(np.asarray(tau_nm, float), self._prev - s, self._prev + s)

    def update(self, tau_cmd_nm: np.ndarray) -> TakeoverEvent | None:
        """After the step: the command (4,) N·m that was sent.  Returns an event when the limit is released."""
        if self._prev is None:
            return None
        tau = np.asarray(tau_cmd_nm, float)
        on_limit = bool(np.any(self.slew_nm - np.abs(tau - self._prev) <= TOUCH_TOL_NM))
        self.limited_steps += on_limit
        self._clear_steps = 0 if on_limit else self._clear_steps + 1
        self._prev = tau.copy()
        self._k += 1
        if self._clear_steps >= self.settings.release_after_steps:
            self._prev = None
            return TakeoverEvent.RELEASED
        if self.slew_nm >= 2.0 * self.tau_max_nm:
            self._prev = None
            return TakeoverEvent.WIDENED
        return None
