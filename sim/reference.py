"""Reference trajectories η^r(t) for the task variables η = p (Section IV.A.2).

The paper's offline planner provides "a Cartesian helical trajectory η^r that
avoids collisions with existing obstacles".  :class:`HelixReference` is that
trajectory in the inertial frame {I} of :mod:`minmpc.model` (z up, metres,
seconds): a helix about the vertical axis through ``center_m[:2]``, starting at
height ``center_m[2]``.

Smooth start.  The vehicle starts hovering at the helix start point, so the
reference starts at rest: both the angular and the vertical motion follow a
common *progress* ``s(t)`` (seconds of nominal motion) instead of ``t``::

    s(t) = 0                        t <= 0        (hold at the start point)
    s(t) = t² / (2 ramp_s)          0 < t < ramp_s
    s(t) = t - ramp_s / 2           t >= ramp_s

so ``s'(t) = clip(t / ramp_s, 0, 1)``: s and s' are continuous, ``s'(0) = 0``
(velocity zero at t = 0) and the nominal speed is reached at ``t = ramp_s``.
With ``ramp_s = 0`` the progress is ``max(t, 0)`` (velocity jumps at t = 0).

Then::

    α(t) = phase0_rad + angular_rate_radps · s(t)
    p(t) = (cx + R cos α, cy + R sin α, cz + climb_rate_mps · s(t))
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

__all__ = ["FigureEightReference", "HelixReference", "Reference"]


@runtime_checkable
class Reference(Protocol):
    """A position reference η^r(t) in {I} (z up), metres, time in seconds."""

    def position_m(self, t_s: np.ndarray | float) -> np.ndarray:
        """Positions at times ``t_s`` (any shape ``S``); returns shape ``S + (3,)``."""
        ...

    def horizon(self, t0_s: float, n: int, dt_s: float) -> np.ndarray:
        """Positions at ``t0_s + i·dt_s``, i = 0..n-1; returns shape (n, 3)."""
        ...


def _finite(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _progress(t_s: np.ndarray | float, ramp_s: float) -> np.ndarray:
    """The smooth-start progress s(t) of the module docstring, s; same shape as ``t_s``."""
    t = np.asarray(t_s, dtype=float)
    if ramp_s == 0.0:
        return np.maximum(t, 0.0)
    tc = np.clip(t, 0.0, ramp_s)
    return tc * tc / (2.0 * ramp_s) + np.maximum(t - ramp_s, 0.0)


def _progress_rate(t_s: np.ndarray | float, ramp_s: float) -> np.ndarray:
    """ds/dt of :func:`_progress`, in [0, 1]; same shape as ``t_s``."""
    t = np.asarray(t_s, dtype=float)
    if ramp_s == 0.0:
        return np.where(t >= 0.0, 1.0, 0.0)
    return np.clip(t / ramp_s, 0.0, 1.0)


def _horizon(ref: "Reference", owner: str, t0_s: float, n: int, dt_s: float) -> np.ndarray:
    if not _finite(t0_s):
        raise ValueError(f"{owner}.horizon: t0_s must be finite, got {t0_s!r}")
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"{owner}.horizon: n must be an int >= 1, got {n!r}")
    if not (_finite(dt_s) and dt_s > 0):
        raise ValueError(f"{owner}.horizon: dt_s must be finite and > 0, got {dt_s!r}")
    return ref.position_m(float(t0_s) + float(dt_s) * np.arange(int(n)))


@dataclass(frozen=True)
class HelixReference:
    """Helix about the vertical axis through ``center_m`` (see module docstring).

    Fields (frame {I}, z up):

    * ``center_m``: (x, y, z) m; the axis passes through (x, y); z is the start height;
    * ``radius_m``: helix radius R > 0, m;
    * ``climb_rate_mps``: nominal vertical speed (any finite sign), m/s;
    * ``angular_rate_radps``: nominal angular rate about +z, non-zero; the sign
      sets the direction (positive = counter-clockwise seen from above), rad/s;
    * ``phase0_rad``: start angle α(0) measured from +x, rad;
    * ``ramp_s``: duration of the smooth start ramp (>= 0), s.

    The start point ``position_m(0)`` is ``center + (R cos phase0, R sin phase0, 0)``.
    """

    center_m: tuple[float, float, float]
    radius_m: float
    climb_rate_mps: float
    angular_rate_radps: float
    phase0_rad: float = 0.0
    ramp_s: float = 0.0

    def __post_init__(self) -> None:
        center = tuple(self.center_m) if isinstance(self.center_m, (tuple, list)) else None
        if center is None or len(center) != 3 or not all(_finite(c) for c in center):
            raise ValueError(f"HelixReference.center_m must be 3 finite numbers, got {self.center_m!r}")
        object.__setattr__(self, "center_m", tuple(float(c) for c in center))
        if not (_finite(self.radius_m) and self.radius_m > 0):
            raise ValueError(f"HelixReference.radius_m must be a finite number > 0, got {self.radius_m!r}")
        if not _finite(self.climb_rate_mps):
            raise ValueError(f"HelixReference.climb_rate_mps must be finite, got {self.climb_rate_mps!r}")
        if not (_finite(self.angular_rate_radps) and self.angular_rate_radps != 0):
            raise ValueError(
                f"HelixReference.angular_rate_radps must be finite and non-zero, got {self.angular_rate_radps!r}")
        if not _finite(self.phase0_rad):
            raise ValueError(f"HelixReference.phase0_rad must be finite, got {self.phase0_rad!r}")
        if not (_finite(self.ramp_s) and self.ramp_s >= 0):
            raise ValueError(f"HelixReference.ramp_s must be a finite number >= 0, got {self.ramp_s!r}")
        for name in ("radius_m", "climb_rate_mps", "angular_rate_radps", "phase0_rad", "ramp_s"):
            object.__setattr__(self, name, float(getattr(self, name)))

    # -- progress s(t) -----------------------------------------------------------------

    def progress_s(self, t_s: np.ndarray | float) -> np.ndarray:
        """Progress s(t) in seconds of nominal motion, same shape as ``t_s``."""
        return _progress(t_s, self.ramp_s)

    def progress_rate(self, t_s: np.ndarray | float) -> np.ndarray:
        """ds/dt, dimensionless, in [0, 1]; same shape as ``t_s`` (0 for t < 0)."""
        return _progress_rate(t_s, self.ramp_s)

    # -- trajectory --------------------------------------------------------------------

    def position_m(self, t_s: np.ndarray | float) -> np.ndarray:
        """η^r(t) in {I}, m; ``t_s`` of shape ``S`` gives shape ``S + (3,)``."""
        s = self.progress_s(t_s)
        alpha = self.phase0_rad + self.angular_rate_radps * s
        cx, cy, cz = self.center_m
        return np.stack(
            (cx + self.radius_m * np.cos(alpha),
             cy + self.radius_m * np.sin(alpha),
             cz + self.climb_rate_mps * s),
            axis=-1,
        )

    def velocity_mps(self, t_s: np.ndarray | float) -> np.ndarray:
        """dη^r/dt in {I}, m/s (analytic); ``t_s`` of shape ``S`` gives shape ``S + (3,)``."""
        s = self.progress_s(t_s)
        sd = self.progress_rate(t_s)
        alpha = self.phase0_rad + self.angular_rate_radps * s
        rw = self.radius_m * self.angular_rate_radps
        return np.stack(
            (-rw * np.sin(alpha) * sd,
             rw * np.cos(alpha) * sd,
             self.climb_rate_mps * sd),
            axis=-1,
        )

    def horizon(self, t0_s: float, n: int, dt_s: float) -> np.ndarray:
        """Positions at ``t0_s + i·dt_s`` for i = 0..n-1, shape (n, 3), m."""
        return _horizon(self, "HelixReference", t0_s, n, dt_s)


@dataclass(frozen=True)
class FigureEightReference:
    """A climbing figure eight (lemniscate of Gerono): it turns both ways, one lobe each.

    With the progress s(t) of the module docstring (smooth start over ``ramp_s``)::

        α(t) = angular_rate_radps · s(t)
        (u, v) = (half_length_m · sin α,  half_width_m · sin α cos α)
        p(t) = center_m + u · e + v · e⊥ + (0, 0, climb_rate_mps · s(t))

    where e = (cos heading_rad, sin heading_rad, 0) is the eight's long axis and
    e⊥ = (−sin, cos, 0).  It starts at its crossing point ``center_m`` (at rest),
    runs along +e (``angular_rate_radps`` > 0) or −e, and one loop takes 2π/|rate| s.
    The turn rate changes sign between the lobes: counter-clockwise round one,
    clockwise round the other.  Frame {I}, z up, metres, seconds.
    """

    center_m: tuple[float, float, float]
    half_length_m: float
    half_width_m: float
    climb_rate_mps: float
    angular_rate_radps: float
    heading_rad: float = 0.0
    ramp_s: float = 0.0

    def __post_init__(self) -> None:
        center = tuple(self.center_m) if isinstance(self.center_m, (tuple, list)) else None
        if center is None or len(center) != 3 or not all(_finite(c) for c in center):
            raise ValueError(f"FigureEightReference.center_m must be 3 finite numbers, got {self.center_m!r}")
        object.__setattr__(self, "center_m", tuple(float(c) for c in center))
        for name in ("half_length_m", "half_width_m"):
            v = getattr(self, name)
            if not (_finite(v) and v > 0):
                raise ValueError(f"FigureEightReference.{name} must be a finite number > 0, got {v!r}")
        if not _finite(self.climb_rate_mps):
            raise ValueError(f"FigureEightReference.climb_rate_mps must be finite, got {self.climb_rate_mps!r}")
        if not (_finite(self.angular_rate_radps) and self.angular_rate_radps != 0):
            raise ValueError(f"FigureEightReference.angular_rate_radps must be finite and non-zero, "
                             f"got {self.angular_rate_radps!r}")
        if not _finite(self.heading_rad):
            raise ValueError(f"FigureEightReference.heading_rad must be finite, got {self.heading_rad!r}")
        if not (_finite(self.ramp_s) and self.ramp_s >= 0):
            raise ValueError(f"FigureEightReference.ramp_s must be a finite number >= 0, got {self.ramp_s!r}")
        for name in ("half_length_m", "half_width_m", "climb_rate_mps", "angular_rate_radps", "heading_rad",
                     "ramp_s"):
            object.__setattr__(self, name, float(getattr(self, name)))

    def progress_s(self, t_s: np.ndarray | float) -> np.ndarray:
        """Progress s(t), s; same shape as ``t_s``."""
        return _progress(t_s, self.ramp_s)

    def _frame(self) -> tuple[np.ndarray, np.ndarray]:
        c, s = math.cos(self.heading_rad), math.sin(self.heading_rad)
        return np.array([c, s, 0.0]), np.array([-s, c, 0.0])

    def position_m(self, t_s: np.ndarray | float) -> np.ndarray:
        """η^r(t) in {I}, m; ``t_s`` of shape ``S`` gives shape ``S + (3,)``."""
        s = self.progress_s(t_s)
        a = self.angular_rate_radps * s
        e, n = self._frame()
        u = self.half_length_m * np.sin(a)
        v = self.half_width_m * np.sin(a) * np.cos(a)
        return (np.asarray(self.center_m) + u[..., None] * e + v[..., None] * n
                + (self.climb_rate_mps * s)[..., None] * np.array([0.0, 0.0, 1.0]))

    def velocity_mps(self, t_s: np.ndarray | float) -> np.ndarray:
        """dη^r/dt in {I}, m/s (analytic); ``t_s`` of shape ``S`` gives shape ``S + (3,)``."""
        s = self.progress_s(t_s)
        sd = _progress_rate(t_s, self.ramp_s)
        w = self.angular_rate_radps
        a = w * s
        e, n = self._frame()
        du = self.half_length_m * w * np.cos(a) * sd
        dv = self.half_width_m * w * np.cos(2.0 * a) * sd
        return du[..., None] * e + dv[..., None] * n + (self.climb_rate_mps * sd)[..., None] * np.array([0.0, 0.0, 1.0])

    def horizon(self, t0_s: float, n: int, dt_s: float) -> np.ndarray:
        """Positions at ``t0_s + i·dt_s`` for i = 0..n-1, shape (n, 3), m."""
        return _horizon(self, "FigureEightReference", t0_s, n, dt_s)
