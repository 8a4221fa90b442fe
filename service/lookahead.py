"""The pilot's input over the NMPC's horizon: held (the paper's Assumption 1) or extrapolated.

Problem 1 weighs the MI plan's ν = (φ, θ, Ω₁..Ω₄) against the pilot's νʳ at every stage of its
horizon, and the paper holds νʳ constant there (Assumption 1).  The PH index (eq 5) then reads that
plan's positions N_b stages ahead: a stick moving toward the tube's edge is seen where it is, not
where it is going, and λ falls only once the stick got there.  ``extrapolate``
(:class:`minmpc.safety.PilotLookahead`) carries the input's recent rate on instead:

    ν̇_k = ν̇_{k−1} + α ((νʳ_k − νʳ_{k−1}) / h_k − ν̇_{k−1}),   α = h_k / (T_f + h_k)
    νʳ_{k,i} = clip(νʳ_k + ν̇_k · min(i Δt, T_e)),            i = 0 .. N

h_k is the time since the previous input (Δt, or more where a real-time service passed over states:
:meth:`PilotInputLookahead.horizon`'s ``elapsed_s``).  T_f = ``lookahead_rate_filter_s`` filters the
step-to-step rate (a stick's quantization and a bang-bang switch are steps, whose raw rate is one
sample long), T_e =
``lookahead_extrapolate_s`` limits how far the trend is believed, and the clip keeps every stage
inside what a pilot can command: |φ|, |θ| ≤ the full stick tilt (the cost's attitude scale,
``MiSettings.attitude_scale_rad``), Ω in [Ω_min, Ω_max], or the input itself where it is beyond.
Stage 0 is the input as it is.
Units as νʳ: rad, rad, kHz ×4.  One per controller; :meth:`PilotInputLookahead.reset` with it.
"""

from __future__ import annotations

import math

import numpy as np

from minmpc.safety import PilotLookahead, SafetySettings

__all__ = ["PilotInputLookahead"]

N_NU = 6
"""νʳ = (φ, θ rad, Ω₁..Ω₄ kHz)."""


class PilotInputLookahead:
    """νʳ over the horizon, (N+1, 6), one :meth:`horizon` call per control step (module docstring).

    ``settings`` the safety layer's (its ``pilot_lookahead`` and the two times); ``horizon_steps`` N,
    ``dt_s`` Δt (s); ``max_tilt_rad`` the attitude clip (rad, > 0); ``omega_range_khz`` (Ω_min, Ω_max).
    """

    def __init__(self, settings: SafetySettings, horizon_steps: int, dt_s: float, max_tilt_rad: float,
                 omega_range_khz: tuple[float, float]) -> None:
        if not (isinstance(max_tilt_rad, (int, float)) and math.isfinite(max_tilt_rad) and max_tilt_rad > 0):
            raise ValueError(f"PilotInputLookahead: max_tilt_rad must be a positive angle, got {max_tilt_rad!r}")
        lo, hi = omega_range_khz
        if not (0.0 <= lo < hi):
            raise ValueError(f"PilotInputLookahead: omega_range_khz must be (min, max), 0 <= min < max, "
                             f"got {omega_range_khz!r}")
        self.settings = settings
        self.horizon_steps = int(horizon_steps)
        self.dt_s = float(dt_s)
        self._lo = np.array([-max_tilt_rad, -max_tilt_rad, lo, lo, lo, lo])
        self._hi = np.array([max_tilt_rad, max_tilt_rad, hi, hi, hi, hi])
        ahead = np.minimum(np.arange(self.horizon_steps + 1) * self.dt_s, settings.lookahead_extrapolate_s)
        self._ahead_s = ahead[:, None]  # (N+1, 1): how far each stage carries the rate, s
        self._last: np.ndarray | None = None
        self.rate = np.zeros(N_NU)
        """The filtered rate ν̇ (rad/s, rad/s, kHz/s ×4) after the last :meth:`horizon`."""

    @property
    def extrapolates(self) -> bool:
        return self.settings.pilot_lookahead is PilotLookahead.EXTRAPOLATE

    def reset(self) -> None:
        """Forget the input's history (a controller restart): the next input starts at rate 0."""
        self._last = None
        self.rate[:] = 0.0

    def horizon(self, nu_ref: np.ndarray, elapsed_s: float | None = None) -> np.ndarray:
        """νʳ at stages 0..N for the latest input ``nu_ref`` (6,): (N+1, 6), rad and kHz.

        ``hold``: the input at every stage.  ``extrapolate``: the filtered rate carried on (module
        docstring); the filter steps once per call, so call it once per control step.  ``elapsed_s``
        the time since the previous call's input (s, > 0; default Δt, one control step): a real-time
        service that passed over states gives its samples' difference, or the rate would come out
        that many times too steep."""
        nu = np.asarray(nu_ref, float)
        if nu.shape != (N_NU,) or not np.all(np.isfinite(nu)):
            raise ValueError(f"PilotInputLookahead.horizon: nu_ref must be 6 finite numbers, got {nu_ref!r}")
        h = self.dt_s if elapsed_s is None else elapsed_s
        if isinstance(h, bool) or not (isinstance(h, (int, float)) and math.isfinite(h) and h > 0.0):
            raise ValueError(f"PilotInputLookahead.horizon: elapsed_s must be a positive number of seconds, "
                             f"got {elapsed_s!r}")
        if not self.extrapolates:
            return np.broadcast_to(nu, (self.horizon_steps + 1, N_NU))
        if self._last is not None:
            alpha = h / (self.settings.lookahead_rate_filter_s + h)
            self.rate += alpha * ((nu - self._last) / h - self.rate)
        self._last = nu.copy()
        # (an input outside the clip, a scenario whose full stick tilts further, stays what it is)
        return np.clip(nu + self._ahead_s * self.rate, np.minimum(self._lo, nu), np.maximum(self._hi, nu))
