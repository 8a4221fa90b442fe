"""Latency compensation: the feedback phase solves from the state the command will meet.

The RTI scheme (paper, Sec. IV-C) solves from the measured state ξ_k and applies
the first input at once.  In a real service the command reaches the vehicle a
latency L after ξ_k was taken: the state's own age when the feedback starts
(a state that waited while the last step finished) plus the feedback phase's
time.  Near 1 ms that is harmless; a solver slower than the control period
(a loaded core, a binding bound, ``--inject-solver-delay-ms``) makes the plan's
stage 0 start from a state the vehicle left 20 ms ago, and its first input
then acts on a different vehicle.  Measured without this (real-time SITL,
every feedback 20 ms slower, the adversarial grid of docs/scenarios.md): 2
collisions and 4 misses of the tube target in 9 points.

So the feedback phase is given ξ̂ at the instant the command takes effect:
ξ_k integrated through the controller's own model (eq 9, RK4 at ≤
``substep_s``) under the torques the vehicle holds meanwhile
(:class:`TorqueSegment`).  The vehicle is a discrete-time one (sim/simproc.py
in real time): at the end of each period it flies that period under the last
command it received, so a command sent L after its state takes effect from
the start of the period it arrived in, floor(L/Δt)·Δt after the state
(:func:`effective_latency_s`), and each period before that flies the last
command sent before its end (:func:`held_torques`).  The service compensates
only a solver slower than the period (the running median of its feedback
phases at or over Δt): a shorter one makes the next tick or not by a few ms of
the state's age, and predicting a whole period then is as often wrong as right.  L is the state's measured age plus the
expected feedback time (:class:`LatencyEstimate`, a running median of the
feedback phases just measured).  The plan then starts where the vehicle will
be when its stage 0 takes effect, and :meth:`minmpc.ocp.RtiOcp.feedback`
picks the stage from the time beyond the prediction
(``latency_compensated_s``), not from the whole step.

A step slower than Δt also costs rate: the service sends a command every other
period, and the vehicle would hold each one two periods while the plan assumed
one.  So with each command the service sends the plan's next stages
(MINMPC_ROTOR_PLAN, :class:`SentCommand`), which the simulator flies, one per
period, until a newer command arrives; the prediction above follows them too
(:meth:`SentCommand.torque_for`).

What it does not do: predict the pilot (νʳ is the latest input), or correct
the model's mismatch with the vehicle over L.  A lockstep run has no latency
(the simulator waits for the command) and compensates nothing.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from minmpc.layout import StateIndex
from minmpc.model import QuadrotorModel
from minmpc.sim.plant import TorqueSegment

__all__ = ["LatencyCompensator", "LatencyEstimate", "LatencySettings", "SentCommand", "TorqueSegment",
           "effective_latency_s", "held_torques"]


@dataclass(frozen=True)
class LatencySettings:
    """``compensate`` predict the state over the latency (default True); ``window`` feedback phases in the
    running median of :class:`LatencyEstimate` (default 16, ≥ 1); ``max_s`` the longest latency predicted
    over, s (default 0.1: about 7 control periods; beyond it the state is stale, not late, and the link
    watch's business: :class:`minmpc.service.linkloss.SimLinkWatch`); ``substep_s`` the RK4 step of the
    prediction, s (default 1 ms, the simulator's own)."""

    compensate: bool = True
    window: int = 16
    max_s: float = 0.1
    substep_s: float = 0.001

    def __post_init__(self) -> None:
        if not isinstance(self.compensate, bool):
            raise ValueError(f"LatencySettings.compensate must be a bool, got {self.compensate!r}")
        if isinstance(self.window, bool) or not isinstance(self.window, int) or self.window < 1:
            raise ValueError(f"LatencySettings.window must be an integer >= 1, got {self.window!r}")
        for name in ("max_s", "substep_s"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0):
                raise ValueError(f"LatencySettings.{name} must be a positive number of seconds, got {v!r}")


def effective_latency_s(latency_s: float, period_s: float) -> float:
    """When a command sent ``latency_s`` after its state takes effect, s after that state: the start of the
    period it arrives in, floor(L/Δt)·Δt (module docstring; 0 for L < Δt)."""
    if not (math.isfinite(latency_s) and latency_s > 0.0):
        return 0.0
    return math.floor(latency_s / period_s + 1e-9) * period_s


@dataclass(frozen=True)
class SentCommand:
    """A command as sent: at ``sent_at_s`` (the sender's clock, s) torque ``tau_nm`` (4,) N·m, and the plan's
    next stages sent with it (MINMPC_ROTOR_PLAN): ``plan_nm`` (S, 4) N·m from sim time ``plan_start_s`` on,
    one per period (None: no plan)."""

    sent_at_s: float
    tau_nm: np.ndarray
    plan_start_s: float | None = None
    plan_nm: np.ndarray | None = None

    def torque_for(self, arrived_period: int, period: int, period_start_s: float, period_s: float) -> np.ndarray:
        """What the vehicle flies in ``period`` (relative index, starting at sim time ``period_start_s``) when
        this is the last command it has, which arrived in ``arrived_period``: the command in its own period,
        after it the plan's stage for the period (its last one held), else the command."""
        if period > arrived_period and self.plan_nm is not None and self.plan_start_s is not None:
            j = round((period_start_s - self.plan_start_s) / period_s)
            if j >= 0:
                return self.plan_nm[min(j, len(self.plan_nm) - 1)]
        return self.tau_nm


def held_torques(sent: list[SentCommand], taken_at_s: float, t_state_s: float, applied_tau_nm: np.ndarray,
                 latency_s: float, period_s: float) -> list[TorqueSegment]:
    """The torques a discrete-time vehicle flies from a state's instant until a command sent ``latency_s``
    later takes effect.  The state of sim time ``t_state_s`` was taken at ``taken_at_s`` (the sender's clock);
    period p (from there + p·Δt) flies the last of ``sent`` (oldest first) sent before the period ends — its
    torque in the period it arrived in, its plan's stage in later ones (:meth:`SentCommand.torque_for`) —
    else ``applied_tau_nm`` (4,), the torque the vehicle reported with the state.  Empty when the command
    takes effect at once."""
    n = int(round(effective_latency_s(latency_s, period_s) / period_s))
    out: list[TorqueSegment] = []
    for p in range(n):
        end = taken_at_s + (p + 1) * period_s
        last = None
        for c in sent:
            if c.sent_at_s < end:
                last = c
        if last is None:
            tau = np.asarray(applied_tau_nm, float)
        else:
            arrived = math.floor((last.sent_at_s - taken_at_s) / period_s + 1e-9)
            tau = np.asarray(last.torque_for(arrived, p, t_state_s + p * period_s, period_s), float)
        if out and np.array_equal(out[-1].tau_nm, tau):
            out[-1] = TorqueSegment(out[-1].duration_s + period_s, tau)
        else:
            out.append(TorqueSegment(period_s, tau))
    return out


class LatencyEstimate:
    """The expected feedback time: the median of the last ``window`` measured ones, s (0 before any)."""

    def __init__(self, window: int) -> None:
        self._recent: deque[float] = deque(maxlen=window)

    def observe(self, feedback_s: float) -> None:
        """One feedback phase's measured time, s (a non-finite or negative one is not a measurement)."""
        if math.isfinite(feedback_s) and feedback_s >= 0.0:
            self._recent.append(float(feedback_s))

    @property
    def expected_s(self) -> float:
        return float(np.median(self._recent)) if self._recent else 0.0

    def clear(self) -> None:
        self._recent.clear()


class LatencyCompensator:
    """configure (model, control period Δt s, settings) -> :meth:`predict`; one per controller.

    ``predict(xi, segments)`` integrates ξ (16,) through the segments' torques in order (RK4 at the
    substep nearest ``settings.substep_s`` that divides Δt, as the simulator does) and returns ξ̂ at the
    end, clipped to ``settings.max_s`` of total duration.
    """

    def __init__(self, model: QuadrotorModel, period_s: float,
                 settings: LatencySettings = LatencySettings()) -> None:
        if not (math.isfinite(period_s) and period_s > 0):
            raise ValueError(f"LatencyCompensator: period_s must be positive, got {period_s!r}")
        self.settings = settings
        self.estimate = LatencyEstimate(settings.window)
        n = max(1, round(period_s / settings.substep_s))
        self._period_s = period_s
        self._sub_s = period_s / n
        # whole periods in one call (a Python call costs ~0.1 ms: a 15 ms latency at 1 ms steps, one call
        # per step, took 2.4 ms), what is left at the substep
        self._tau_max = model.params.tau_max_nm
        self._period = model.discrete(period_s, n)
        self._sub = model.discrete(self._sub_s, 1)
        self.predictions = 0  # feedback phases given a predicted state
        self.max_predicted_s = 0.0  # the longest latency predicted over, s

    def predict(self, xi: np.ndarray, segments: list[TorqueSegment]) -> tuple[np.ndarray, float]:
        """ξ̂ (16,) after the segments (module docstring) and the duration predicted over, s (≤ ``max_s``;
        each segment to the substep)."""
        x = np.asarray(xi, float)
        left = self.settings.max_s
        total = 0.0
        for seg in segments:
            d = min(max(float(seg.duration_s), 0.0), left)
            if not math.isfinite(d) or d <= 0.0:
                continue
            subs = int(round(d / self._sub_s))
            per = round(self._period_s / self._sub_s)
            tau = np.clip(np.asarray(seg.tau_nm, float), -self._tau_max, self._tau_max)  # (as the vehicle does)
            for _ in range(subs // per):
                x = np.asarray(self._period(x, tau)).ravel()
            for _ in range(subs % per):
                x = np.asarray(self._sub(x, tau)).ravel()
            total += subs * self._sub_s
            left -= d
            if left <= 0.0:
                break
        if total > 0.0:
            self.predictions += 1
            self.max_predicted_s = max(self.max_predicted_s, total)
        if not np.all(np.isfinite(x)):  # (a model blown up by a wild torque: fly the measurement)
            return np.asarray(xi, float).copy(), 0.0
        x[StateIndex.OMEGA] = np.maximum(x[StateIndex.OMEGA], 0.0)  # rotor speeds stay ≥ 0, as the simulator keeps them
        return x, total
