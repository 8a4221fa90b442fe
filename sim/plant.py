"""The simulated vehicle: eq (9) integrated with fine RK4 steps.

The plant uses the same CasADi model as the controller (one definition), but
integrates it with ``plant_dt_s`` (default 1 ms) RK4 sub-steps under a
zero-order hold of the rotor torques, i.e. 15 sub-steps per 15 ms controller
period.  Rotor speeds are kept >= 0: a real ESC does not reverse a propeller,
and eq (9) itself would happily integrate through zero.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from minmpc.model import NU, NX, QuadrotorModel, StateIndex


class Vehicle(Protocol):
    """The vehicle/simulator role: hold a state, advance it under a torque command."""

    @property
    def state(self) -> np.ndarray: ...

    def advance(self, tau_nm: np.ndarray, duration_s: float) -> np.ndarray: ...


@dataclass
class PlantCounters:
    """Commands the plant had to change before applying them."""

    clipped_commands: int = 0
    rejected_commands: int = 0


class QuadrotorPlant:
    """Quadrotor integrated at ``plant_dt_s`` (s); state ξ (16,) in the model's z-up frame."""

    def __init__(self, model: QuadrotorModel, xi0: np.ndarray, period_s: float = 0.015,
                 plant_dt_s: float = 0.001) -> None:
        if not (plant_dt_s > 0 and period_s > 0):
            raise ValueError("QuadrotorPlant: period_s and plant_dt_s must be positive")
        substeps = period_s / plant_dt_s
        if abs(substeps - round(substeps)) > 1e-9:
            raise ValueError(f"QuadrotorPlant: period_s={period_s} must be a multiple of plant_dt_s={plant_dt_s}")
        self.model = model
        self.period_s = period_s
        self.plant_dt_s = plant_dt_s
        self._substeps = int(round(substeps))
        self._step = model.discrete(plant_dt_s, 1)
        self._period_step = model.discrete(period_s, self._substeps)
        xi0 = np.asarray(xi0, float)
        if xi0.shape != (NX,) or not np.all(np.isfinite(xi0)):
            raise ValueError("QuadrotorPlant: xi0 must be a finite (16,) vector")
        self._xi = xi0.copy()
        self.t_s = 0.0
        self.counters = PlantCounters()
        self._last_tau = np.full(NU, model.params.tau_hover_nm)

    @property
    def state(self) -> np.ndarray:
        """Copy of ξ (16,)."""
        return self._xi.copy()

    def _sanitize(self, tau_nm: np.ndarray) -> np.ndarray:
        tau = np.asarray(tau_nm, float)
        tmax = self.model.params.tau_max_nm
        if tau.shape != (NU,) or not np.all(np.isfinite(tau)):
            # a non-finite command is never applied: hold the last good one
            self.counters.rejected_commands += 1
            return self._last_tau
        clipped = np.clip(tau, -tmax, tmax)
        if np.any(clipped != tau):
            self.counters.clipped_commands += 1
        return clipped

    def advance(self, tau_nm: np.ndarray, duration_s: float | None = None) -> np.ndarray:
        """Hold ``tau_nm`` (4,) N·m for ``duration_s`` (default one period); returns the new ξ."""
        tau = self._sanitize(tau_nm)
        self._last_tau = tau
        duration_s = self.period_s if duration_s is None else duration_s
        n = duration_s / self.plant_dt_s
        if abs(n - round(n)) > 1e-9 or n < 0:
            raise ValueError(f"advance(): duration_s={duration_s} must be a non-negative multiple of plant_dt_s")
        n = int(round(n))
        xi = self._xi
        if n == self._substeps:
            xi = np.asarray(self._period_step(xi, tau)).ravel()
        else:
            for _ in range(n):
                xi = np.asarray(self._step(xi, tau)).ravel()
        om = xi[StateIndex.OMEGA]
        xi[StateIndex.OMEGA] = np.maximum(om, 0.0)
        self._xi = xi
        self.t_s += n * self.plant_dt_s
        return xi.copy()


@dataclass(frozen=True)
class TorqueSegment:
    """The vehicle holds ``tau_nm`` (4,) N·m for ``duration_s`` (s, ≥ 0)."""

    duration_s: float
    tau_nm: np.ndarray


class TransportDelay:
    """A plant whose commands arrive ``delay_s`` after the state they answer (in process, simulated time).

    The in-process loop's model of a controller slower than its period
    (``RunOptions.inject_solver_delay_s``): the controller still steps every
    period on the state of its instant, but the command it computes reaches the
    vehicle ``delay_s`` later (rounded to the plant's step), so the vehicle holds
    the earlier commands meanwhile, as a real-time service's vehicle does while
    the feedback phase runs.  :meth:`pending` says which torques the vehicle holds
    from now until a command sent now arrives (what latency compensation predicts
    over, :mod:`minmpc.service.latency`).
    """

    def __init__(self, plant: QuadrotorPlant, delay_s: float, tau0_nm: np.ndarray | None = None) -> None:
        n = delay_s / plant.plant_dt_s
        if not (n >= 0 and abs(n - round(n)) < 1e-6):
            raise ValueError(f"TransportDelay: delay_s={delay_s!r} must be a non-negative multiple of the plant "
                             f"step {plant.plant_dt_s!r} s")
        self.plant = plant
        self.delay_steps = int(round(n))
        self._tick = 0  # plant steps flown
        hover = np.full(NU, plant.model.params.tau_hover_nm) if tau0_nm is None else np.asarray(tau0_nm, float)
        self._held = hover.copy()  # the torque the vehicle holds now
        self._queue: list[tuple[int, np.ndarray]] = []  # (plant step it arrives at, torque), in order

    @property
    def delay_s(self) -> float:
        return self.delay_steps * self.plant.plant_dt_s

    @property
    def state(self) -> np.ndarray:
        return self.plant.state

    def send(self, tau_nm: np.ndarray) -> None:
        """A command computed now: it reaches the vehicle ``delay_s`` from now."""
        self._queue.append((self._tick + self.delay_steps, np.array(tau_nm, float)))

    def pending(self) -> list[TorqueSegment]:
        """The torques held from now until a command sent now arrives, in order (empty without delay)."""
        out: list[TorqueSegment] = []
        h = self.plant.plant_dt_s
        t, tau = self._tick, self._held
        for at, nxt in self._queue:
            if at > t:
                out.append(TorqueSegment((at - t) * h, tau))
            t, tau = max(at, t), nxt
        end = self._tick + self.delay_steps
        if end > t:
            out.append(TorqueSegment((end - t) * h, tau))
        return out

    def advance(self, duration_s: float) -> np.ndarray:
        """Fly ``duration_s`` (a multiple of the plant step), each command from its arrival on."""
        n = int(round(duration_s / self.plant.plant_dt_s))
        end = self._tick + n
        while self._tick < end:
            while self._queue and self._queue[0][0] <= self._tick:
                self._held = self._queue.pop(0)[1]
            nxt = self._queue[0][0] if self._queue else end
            m = min(nxt, end) - self._tick
            self.plant.advance(self._held, m * self.plant.plant_dt_s)
            self._tick += m
        return self.plant.state
