"""The simulated workspace: arena, obstacles and collision checks.

Everything is in the inertial frame {I} of :mod:`minmpc.model` (z up, metres).
The vehicle is a sphere of radius ``World.vehicle_radius_m`` about its CoM;
obstacles are solids with an exact Euclidean signed distance (negative
inside).  Clearances are "distance from the vehicle's surface": the signed
distance of the CoM minus the vehicle radius, so a clearance < 0 is a collision.

All point arguments are arrays of shape ``(..., 3)``; distance results have
shape ``(...)`` (a plain ``float`` for a single point of shape (3,)).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Union

import numpy as np

__all__ = ["Arena", "Box", "Cylinder", "CollisionCheck", "Obstacle", "World",
           "ARENA_INDEX", "NO_COLLISION_INDEX"]

ARENA_INDEX = -1
"""``CollisionCheck.obstacle_index`` for a collision with the arena walls, floor or ceiling."""
NO_COLLISION_INDEX = -2
"""``CollisionCheck.obstacle_index`` when nothing collides."""


def _finite(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _vec(owner: str, name: str, value: object, n: int) -> tuple[float, ...]:
    if not isinstance(value, (tuple, list, np.ndarray)) or len(value) != n or not all(_finite(v) for v in value):
        raise ValueError(f"{owner}.{name} must be {n} finite numbers, got {value!r}")
    return tuple(float(v) for v in value)


def _points(p: np.ndarray) -> np.ndarray:
    pts = np.asarray(p, dtype=float)
    if pts.ndim == 0 or pts.shape[-1] != 3:
        raise ValueError(f"points must have shape (..., 3), got {pts.shape}")
    return pts


def _out(d: np.ndarray) -> float | np.ndarray:
    return float(d) if np.ndim(d) == 0 else d


def _box_sdf(pts: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Exact signed distance of points (..., 3) to the solid box [lo, hi]."""
    center = 0.5 * (lo + hi)
    half = 0.5 * (hi - lo)
    q = np.abs(pts - center) - half
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
    inside = np.minimum(np.max(q, axis=-1), 0.0)
    return outside + inside


def _cylinder_sdf(pts: np.ndarray, cx: np.ndarray, cy: np.ndarray, zc: np.ndarray, h: np.ndarray,
                  r: np.ndarray) -> np.ndarray:
    """Exact signed distance of points (..., 3) to k solid vertical cylinders: (..., k).

    Axis (cx, cy), mid-height zc, half-height h, radius r, each (k,).  The 2-D box
    distance in the (ρ, z) half-plane through the axis (exact for a solid of revolution).
    """
    q = pts[..., None, :]
    d_r = np.hypot(q[..., 0] - cx, q[..., 1] - cy) - r
    d_z = np.abs(q[..., 2] - zc) - h
    outside = np.hypot(np.maximum(d_r, 0.0), np.maximum(d_z, 0.0))
    inside = np.minimum(np.maximum(d_r, d_z), 0.0)
    return outside + inside


def _cylinder_params(cyls: list["Cylinder"]) -> tuple[np.ndarray, ...]:
    """(cx, cy, zc, h, r), each (k,), of :func:`_cylinder_sdf` for the cylinders ``cyls``."""
    return (np.array([c.center_xy_m[0] for c in cyls]), np.array([c.center_xy_m[1] for c in cyls]),
            np.array([0.5 * (c.z_min_m + c.z_max_m) for c in cyls]),
            np.array([0.5 * (c.z_max_m - c.z_min_m) for c in cyls]), np.array([c.radius_m for c in cyls]))


@dataclass(frozen=True)
class Cylinder:
    """Solid vertical cylinder: axis through ``center_xy_m`` (m), ``radius_m`` > 0,
    spanning heights ``z_min_m < z_max_m`` (m, frame {I}), flat caps."""

    center_xy_m: tuple[float, float]
    radius_m: float
    z_min_m: float
    z_max_m: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "center_xy_m", _vec("Cylinder", "center_xy_m", self.center_xy_m, 2))
        if not (_finite(self.radius_m) and self.radius_m > 0):
            raise ValueError(f"Cylinder.radius_m must be a finite number > 0, got {self.radius_m!r}")
        if not (_finite(self.z_min_m) and _finite(self.z_max_m)):
            raise ValueError(f"Cylinder.z_min_m and Cylinder.z_max_m must be finite, got "
                             f"{self.z_min_m!r}, {self.z_max_m!r}")
        if not self.z_min_m < self.z_max_m:
            raise ValueError(f"Cylinder.z_min_m must be < z_max_m, got {self.z_min_m!r} >= {self.z_max_m!r}")
        for name in ("radius_m", "z_min_m", "z_max_m"):
            object.__setattr__(self, name, float(getattr(self, name)))

    def signed_distance_m(self, p: np.ndarray) -> float | np.ndarray:
        """Exact Euclidean signed distance (m) of points (..., 3) to the solid; < 0 inside."""
        return _out(_cylinder_sdf(_points(p), *_cylinder_params([self]))[..., 0])


def _set_corners(obj: object, owner: str) -> None:
    """Validate and normalize ``obj.min_m < obj.max_m`` (frozen dataclass fields)."""
    lo = _vec(owner, "min_m", obj.min_m, 3)  # type: ignore[attr-defined]
    hi = _vec(owner, "max_m", obj.max_m, 3)  # type: ignore[attr-defined]
    if not all(a < b for a, b in zip(lo, hi)):
        raise ValueError(f"{owner}.min_m must be < {owner}.max_m component-wise, got {lo} and {hi}")
    object.__setattr__(obj, "min_m", lo)
    object.__setattr__(obj, "max_m", hi)


@dataclass(frozen=True)
class Box:
    """Solid axis-aligned box with corners ``min_m < max_m`` (component-wise, m, frame {I})."""

    min_m: tuple[float, float, float]
    max_m: tuple[float, float, float]

    def __post_init__(self) -> None:
        _set_corners(self, "Box")

    def signed_distance_m(self, p: np.ndarray) -> float | np.ndarray:
        """Exact Euclidean signed distance (m) of points (..., 3) to the solid; < 0 inside."""
        return _out(_box_sdf(_points(p), np.asarray(self.min_m), np.asarray(self.max_m)))


Obstacle = Union[Cylinder, Box]


@dataclass(frozen=True)
class Arena:
    """The flight volume, an axis-aligned box ``[min_m, max_m]`` in {I}, m.

    ``min_m[2]`` is the floor, ``max_m[2]`` the ceiling.
    """

    min_m: tuple[float, float, float]
    max_m: tuple[float, float, float]

    def __post_init__(self) -> None:
        _set_corners(self, "Arena")

    def inner_distance_m(self, p: np.ndarray) -> float | np.ndarray:
        """Exact distance (m) of points (..., 3) to the nearest wall/floor/ceiling,
        positive inside the arena, negative (minus the distance to the volume) outside."""
        return _out(-_box_sdf(_points(p), np.asarray(self.min_m), np.asarray(self.max_m)))


@dataclass(frozen=True)
class CollisionCheck:
    """Result of :meth:`World.check` for one position.

    * ``collided``: the vehicle sphere penetrates an obstacle or leaves the arena;
    * ``clearance_m``: the smallest clearance (m) over all obstacles and the arena
      (vehicle surface to the nearest surface; negative = penetration depth);
    * ``obstacle_index``: when ``collided``, the index into ``World.obstacles`` of
      the deepest penetration, :data:`ARENA_INDEX` (-1) for the arena; otherwise
      :data:`NO_COLLISION_INDEX` (-2).
    """

    collided: bool
    clearance_m: float
    obstacle_index: int


@dataclass(frozen=True)
class World:
    """Arena, obstacles and the vehicle's collision sphere radius (m, >= 0)."""

    arena: Arena
    obstacles: tuple[Obstacle, ...] = ()
    vehicle_radius_m: float = 0.3

    def __post_init__(self) -> None:
        if not isinstance(self.arena, Arena):
            raise ValueError(f"World.arena must be an Arena, got {type(self.arena).__name__}")
        if not isinstance(self.obstacles, (tuple, list)):
            raise ValueError(f"World.obstacles must be a tuple of Cylinder/Box, got {type(self.obstacles).__name__}")
        for i, ob in enumerate(self.obstacles):
            if not isinstance(ob, (Cylinder, Box)):
                raise ValueError(f"World.obstacles[{i}] must be a Cylinder or a Box, got {type(ob).__name__}")
        object.__setattr__(self, "obstacles", tuple(self.obstacles))
        if not (_finite(self.vehicle_radius_m) and self.vehicle_radius_m >= 0):
            raise ValueError(f"World.vehicle_radius_m must be a finite number >= 0, got {self.vehicle_radius_m!r}")
        object.__setattr__(self, "vehicle_radius_m", float(self.vehicle_radius_m))
        # All cylinders, and all boxes, in one vectorized evaluation each (a check runs every step).
        cyl = [i for i, ob in enumerate(self.obstacles) if isinstance(ob, Cylinder)]
        box = [i for i, ob in enumerate(self.obstacles) if isinstance(ob, Box)]
        object.__setattr__(self, "_cyl_index", np.array(cyl, dtype=int))
        object.__setattr__(self, "_cyl_params", _cylinder_params([self.obstacles[i] for i in cyl]))
        object.__setattr__(self, "_box_index", np.array(box, dtype=int))
        object.__setattr__(self, "_box_lo", np.array([self.obstacles[i].min_m for i in box]).reshape(-1, 3))
        object.__setattr__(self, "_box_hi", np.array([self.obstacles[i].max_m for i in box]).reshape(-1, 3))

    def obstacle_clearances_m(self, p: np.ndarray) -> np.ndarray:
        """Per-obstacle clearance (signed distance minus vehicle radius), m; shape (..., n_obstacles)."""
        pts = _points(p)
        d = np.empty(pts.shape[:-1] + (len(self.obstacles),))
        if self._cyl_index.size:
            d[..., self._cyl_index] = _cylinder_sdf(pts, *self._cyl_params)
        if self._box_index.size:
            d[..., self._box_index] = _box_sdf(pts[..., None, :], self._box_lo, self._box_hi)
        return d - self.vehicle_radius_m

    def clearance_m(self, p: np.ndarray) -> float | np.ndarray:
        """Min over obstacles of (signed distance - vehicle radius), m; shape (...); inf without obstacles."""
        c = self.obstacle_clearances_m(p)
        if c.shape[-1] == 0:
            return _out(np.full(c.shape[:-1], np.inf))
        return _out(np.min(c, axis=-1))

    def arena_clearance_m(self, p: np.ndarray) -> float | np.ndarray:
        """Distance to the nearest arena wall/floor/ceiling minus vehicle radius, m; shape (...)."""
        return _out(np.asarray(self.arena.inner_distance_m(p)) - self.vehicle_radius_m)

    def collides(self, p: np.ndarray) -> bool:
        """True if the point (3,) -- or any point of a path (..., 3) -- collides with an
        obstacle (clearance < 0) or leaves the arena (arena clearance < 0)."""
        pts = _points(p)
        return bool(np.any(np.asarray(self.clearance_m(pts)) < 0.0)
                    or np.any(np.asarray(self.arena_clearance_m(pts)) < 0.0))

    def check(self, p: np.ndarray) -> CollisionCheck:
        """Collision check of one CoM position ``p`` (shape (3,), m)."""
        pts = _points(p)
        if pts.shape != (3,):
            raise ValueError(f"World.check takes one point of shape (3,), got {pts.shape}")
        per_obstacle = self.obstacle_clearances_m(pts)
        arena_c = float(self.arena_clearance_m(pts))
        if per_obstacle.size and float(np.min(per_obstacle)) < arena_c:
            idx = int(np.argmin(per_obstacle))
            clearance = float(per_obstacle[idx])
        else:
            idx, clearance = ARENA_INDEX, arena_c
        if clearance < 0.0:
            return CollisionCheck(collided=True, clearance_m=clearance, obstacle_index=idx)
        return CollisionCheck(collided=False, clearance_m=clearance, obstacle_index=NO_COLLISION_INDEX)
