"""Taking over a flight in progress without a torque spike.

When the controller (re)starts while the vehicle is already flying — a service
restarted during a real-time flight, arming again after a disarm, the
simulator link coming back — its first plan is built from scratch: one RTI
iteration from a guess at the current state.  That plan is optimal for the
cost, and the cost wants the rotors (time constant ~0.57 s) back where the
references are at once: measured in process after a 0.6 s failsafe, the first
commands step by up to 0.19 N·m (1.5 τ_max) from the torque the simulator
was holding, where normal flight steps by at most 0.0014 N·m (in-process
novice run) to 0.008 N·m (real time).

:class:`TorqueTakeover` is a slew limit applied *inside* the QP, as
tightened input bounds, so that the plan knows it: for the first stages of
every step while it is active,

    τ_prev − (i + 1)·s  ≤  τ_i  ≤  τ_prev + (i + 1)·s,    i = 0 .. N−1,

with τ_prev the torque applied over the last step (at the start: the one the
simulator reports in ``MINMPC_ROTOR_SPEED.tau_nm``) and s =
``slew_nm_per_step``.  The command therefore moves by at most s per Δt, and
the horizon sees the same envelope.  The limit is released once the stage-0
command has stayed clear of it for ``release_after_steps`` consecutive steps
(the unconstrained plan is within the limit again, so releasing changes
nothing), or after ``max_duration_s`` at the latest.  It never applies to a
start at t = 0 from hover (the paper's start, eq 2 unchanged).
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
    """``slew_nm_per_step``: largest torque change per Δt while taking over (N·m; default 0.01, just above
    the largest step of normal real-time flight, 0.008); ``release_after_steps``: steps off the limit before
    it is released; ``max_duration_s``: the limit is released after this long whatever happens (s)."""

    slew_nm_per_step: float = 0.01
    release_after_steps: int = 10
    max_duration_s: float = 5.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.slew_nm_per_step) and self.slew_nm_per_step > 0):
            raise ValueError(f"TakeoverSettings.slew_nm_per_step must be positive, got {self.slew_nm_per_step!r}")
        if isinstance(self.release_after_steps, bool) or not (
                isinstance(self.release_after_steps, int) and self.release_after_steps >= 1):
            raise ValueError("TakeoverSettings.release_after_steps must be an integer >= 1, "
                             f"got {self.release_after_steps!r}")
        if not (math.isfinite(self.max_duration_s) and self.max_duration_s > 0):
            raise ValueError(f"TakeoverSettings.max_duration_s must be positive, got {self.max_duration_s!r}")


class TakeoverEvent(enum.Enum):
    RELEASED = "released"      # the plan stayed inside the limit: normal control from the next step
    TIMED_OUT = "timed_out"    # still on the limit after max_duration_s: released anyway


class TorqueTakeover:
    """The slew limit of a takeover (module docstring).  One per controller; :meth:`start` on each takeover."""

    def __init__(self, horizon_steps: int, tau_max_nm: float, settings: TakeoverSettings = TakeoverSettings()) -> None:
        if horizon_steps < 1:
            raise ValueError(f"horizon_steps must be >= 1, got {horizon_steps!r}")
        self.settings = settings
        self.tau_max_nm = float(tau_max_nm)
        self._ramp = settings.slew_nm_per_step * np.arange(1, horizon_steps + 1)[:, None]  # (N, 1)
        self._prev: np.ndarray | None = None
        self._clear_steps = 0
        self._elapsed_s = 0.0
        self.takeovers = 0
        self.limited_steps = 0  # steps whose command sat on the limit, over all takeovers

    @property
    def active(self) -> bool:
        return self._prev is not None

    def start(self, tau_applied_nm: np.ndarray) -> None:
        """Begin a takeover from the torques (4,) N·m applied to the vehicle now."""
        tau = np.asarray(tau_applied_nm, float)
        if tau.shape != (4,) or not np.all(np.isfinite(tau)):
            raise ValueError(f"tau_applied_nm must be 4 finite torques, got {tau_applied_nm!r}")
        self._prev = np.clip(tau, -self.tau_max_nm, self.tau_max_nm)
        self._clear_steps = 0
        self._elapsed_s = 0.0
        self.takeovers += 1

    def box(self) -> tuple[np.ndarray, np.ndarray] | None:
        """This step's torque bounds (lo, hi), each (N, 4) N·m, or None when no takeover is active."""
        if self._prev is None:
            return None
        return self._prev[None, :] - self._ramp, self._prev[None, :] + self._ramp

    def clip(self, tau_nm: np.ndarray) -> np.ndarray:
        """The command held to the stage-0 limit (a fallback command of a failed QP may lie outside it)."""
        if self._prev is None:
            return np.asarray(tau_nm, float)
        s = self.settings.slew_nm_per_step
        return np.clip(np.asarray(tau_nm, float), self._prev - s, self._prev + s)

    def update(self, tau_cmd_nm: np.ndarray, dt_s: float) -> TakeoverEvent | None:
        """After the step: the command (4,) N·m that was sent.  Returns an event when the limit is released."""
        if self._prev is None:
            return None
        tau = np.asarray(tau_cmd_nm, float)
        s = self.settings
        # distance of each rotor's command from its own limit (either side)
        room = s.slew_nm_per_step - np.abs(tau - self._prev)
        on_limit = bool(np.any(room <= TOUCH_TOL_NM))
        self.limited_steps += on_limit
        self._clear_steps = 0 if on_limit else self._clear_steps + 1
        self._elapsed_s += dt_s
        self._prev = tau.copy()
        if self._clear_steps >= s.release_after_steps:
            self._prev = None
            return TakeoverEvent.RELEASED
        if self._elapsed_s >= s.max_duration_s - 1e-9:
            self._prev = None
            return TakeoverEvent.TIMED_OUT
        return None
