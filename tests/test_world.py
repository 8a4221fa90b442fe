"""Signed distances, clearances and collision checks of minmpc.sim.world, and the helix reference."""

from __future__ import annotations

import math

import numpy as np
import pytest

from minmpc.sim.reference import HelixReference, Reference
from minmpc.sim.world import ARENA_INDEX, NO_COLLISION_INDEX, Arena, Box, CollisionCheck, Cylinder, World

# ----------------------------------------------------------------------------- cylinder

CYL = Cylinder(center_xy_m=(1.0, 2.0), radius_m=0.5, z_min_m=0.0, z_max_m=2.0)


@pytest.mark.parametrize(
    ("point", "expected"),
    [
        ((2.0, 2.0, 1.0), 0.5),                     # beside the mantle, +x
        ((1.0, 0.5, 1.5), 1.0),                     # beside the mantle, -y
        ((1.0, 2.0, 3.0), 1.0),                     # above the top cap, on the axis
        ((1.2, 2.0, -0.25), 0.25),                  # below the bottom cap, over the disc
        ((2.5, 2.0, 3.0), math.sqrt(2.0)),          # off the top rim: (1, 1) in (ρ, z)
        ((1.0 + 0.6 * 0.8, 2.0 + 0.6 * 0.6, 2.0), 0.1),  # level with the top, 0.1 outside the rim
        ((1.2, 2.0, 1.0), -0.3),                    # inside, nearest the mantle
        ((1.0, 2.0, 1.9), -0.1),                    # inside, nearest the top cap
        ((1.0, 2.0, 1.0), -0.5),                    # centre: mantle at 0.5, caps at 1.0
    ],
)
def test_cylinder_signed_distance(point, expected):
    assert CYL.signed_distance_m(np.array(point)) == pytest.approx(expected, abs=1e-12)


def test_cylinder_validation():
    with pytest.raises(ValueError, match="Cylinder.radius_m"):
        Cylinder((0.0, 0.0), -1.0, 0.0, 1.0)
    with pytest.raises(ValueError, match="Cylinder.z_min_m"):
        Cylinder((0.0, 0.0), 1.0, 2.0, 1.0)
    with pytest.raises(ValueError, match="Cylinder.center_xy_m"):
        Cylinder((0.0, 0.0, 0.0), 1.0, 0.0, 1.0)


# ----------------------------------------------------------------------------- box

BOX = Box(min_m=(0.0, 0.0, 0.0), max_m=(1.0, 2.0, 3.0))


@pytest.mark.parametrize(
    ("point", "expected"),
    [
        ((2.0, 1.0, 1.5), 1.0),               # beside the +x face
        ((0.5, -0.5, 1.5), 0.5),              # beside the -y face
        ((0.5, 1.0, 4.0), 1.0),               # above the top face
        ((2.0, 3.0, 1.5), math.sqrt(2.0)),    # off a vertical edge
        ((2.0, 3.0, 4.0), math.sqrt(3.0)),    # off the (1, 2, 3) corner
        ((-1.0, -2.0, -2.0), 3.0),            # off the origin corner: |(1, 2, 2)|
        ((0.5, 1.0, 1.5), -0.5),              # centre: nearest faces are x = 0, 1
        ((0.9, 1.0, 1.5), -0.1),              # inside near the +x face
        ((0.5, 1.0, 2.8), -0.2),              # inside near the top face
        ((1.0, 1.0, 1.5), 0.0),               # on the surface
    ],
)
def test_box_signed_distance(point, expected):
    assert BOX.signed_distance_m(np.array(point)) == pytest.approx(expected, abs=1e-12)


def test_box_validation():
    with pytest.raises(ValueError, match="Box.min_m"):
        Box((0.0, 0.0, 0.0), (1.0, 0.0, 1.0))
    with pytest.raises(ValueError, match="Box.max_m"):
        Box((0.0, 0.0, 0.0), (1.0, float("nan"), 1.0))


@pytest.mark.parametrize("solid", [CYL, BOX], ids=["cylinder", "box"])
def test_signed_distance_vectorized(solid):
    rng = np.random.default_rng(0)
    pts = rng.uniform(-2.0, 4.0, size=(4, 5, 3))
    d = solid.signed_distance_m(pts)
    assert d.shape == (4, 5)
    loop = np.array([[solid.signed_distance_m(pts[i, j]) for j in range(5)] for i in range(4)])
    np.testing.assert_allclose(d, loop, rtol=0, atol=1e-15)
    assert isinstance(solid.signed_distance_m(pts[0, 0]), float)


def test_signed_distance_is_a_distance():
    """An exact signed distance is 1-Lipschitz: |d(p) - d(q)| <= |p - q|."""
    rng = np.random.default_rng(1)
    p = rng.uniform(-2.0, 4.0, size=(2000, 3))
    q = p + rng.normal(scale=0.05, size=p.shape)
    for solid in (CYL, BOX):
        lip = np.abs(solid.signed_distance_m(p) - solid.signed_distance_m(q)) / np.linalg.norm(p - q, axis=-1)
        assert np.max(lip) <= 1.0 + 1e-9


def test_bad_point_shape():
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
        BOX.signed_distance_m(np.zeros((4, 2)))


# ----------------------------------------------------------------------------- world

ARENA = Arena(min_m=(-3.0, -3.0, 0.0), max_m=(3.0, 3.0, 3.5))
WORLD = World(arena=ARENA, obstacles=(CYL, BOX), vehicle_radius_m=0.3)


def test_world_clearance():
    # 1 m beside the box's +x face and (2-1, 1-2) -> sqrt(2)-0.5 from the cylinder's mantle.
    p = np.array([2.0, 1.0, 1.5])
    assert WORLD.obstacle_clearances_m(p) == pytest.approx([math.sqrt(2.0) - 0.5 - 0.3, 1.0 - 0.3])
    assert WORLD.clearance_m(p) == pytest.approx(math.sqrt(2.0) - 0.8)
    pts = np.zeros((7, 2, 3))
    assert WORLD.clearance_m(pts).shape == (7, 2)
    assert WORLD.obstacle_clearances_m(pts).shape == (7, 2, 2)


def test_world_without_obstacles():
    w = World(arena=ARENA, obstacles=(), vehicle_radius_m=0.3)
    assert w.clearance_m(np.array([0.0, 0.0, 1.0])) == math.inf
    assert np.all(np.isinf(w.clearance_m(np.zeros((3, 3)))))
    assert w.check(np.array([0.0, 0.0, 1.0])) == CollisionCheck(False, pytest.approx(0.7), NO_COLLISION_INDEX)


def test_arena_clearance():
    assert WORLD.arena_clearance_m(np.array([0.0, 0.0, 1.0])) == pytest.approx(0.7)    # floor
    assert WORLD.arena_clearance_m(np.array([2.5, 0.0, 1.7])) == pytest.approx(0.2)    # +x wall
    assert WORLD.arena_clearance_m(np.array([0.0, 0.0, 3.4])) == pytest.approx(-0.2)   # ceiling
    assert WORLD.arena_clearance_m(np.array([0.0, 0.0, -1.0])) == pytest.approx(-1.3)  # below the floor
    assert WORLD.arena_clearance_m(np.array([4.0, 4.0, 1.0])) == pytest.approx(-math.sqrt(2.0) - 0.3)
    assert WORLD.arena_clearance_m(np.zeros((5, 3))).shape == (5,)


def test_collides_and_check():
    free = np.array([-2.0, -2.0, 1.5])
    assert not WORLD.collides(free)
    c = WORLD.check(free)
    assert (c.collided, c.obstacle_index) == (False, NO_COLLISION_INDEX)
    assert c.clearance_m == pytest.approx(0.7)  # arena: 1 m to the -x/-y walls minus 0.3 (obstacles farther)

    near_box = np.array([1.2, 1.0, 1.5])  # 0.2 m from the box: inside the vehicle sphere
    assert WORLD.collides(near_box)
    c = WORLD.check(near_box)
    assert (c.collided, c.obstacle_index) == (True, 1)
    assert c.clearance_m == pytest.approx(-0.1)

    in_cyl = np.array([1.0, 2.0, 1.0])
    assert WORLD.check(in_cyl).obstacle_index == 0
    assert WORLD.check(in_cyl).clearance_m == pytest.approx(-0.8)

    at_floor = np.array([-2.0, -2.0, 0.1])
    c = WORLD.check(at_floor)
    assert (c.collided, c.obstacle_index) == (True, ARENA_INDEX)
    assert c.clearance_m == pytest.approx(-0.2)

    # a path collides if any point does
    assert WORLD.collides(np.stack([free, at_floor]))
    assert not WORLD.collides(np.stack([free, free]))
    with pytest.raises(ValueError, match="World.check"):
        WORLD.check(np.zeros((2, 3)))


def test_world_validation():
    with pytest.raises(ValueError, match="World.vehicle_radius_m"):
        World(arena=ARENA, obstacles=(), vehicle_radius_m=-0.1)
    with pytest.raises(ValueError, match=r"World.obstacles\[1\]"):
        World(arena=ARENA, obstacles=(CYL, "pillar"))
    with pytest.raises(ValueError, match="World.arena"):
        World(arena=((0, 0, 0), (1, 1, 1)))
    with pytest.raises(ValueError, match="Arena.min_m"):
        Arena((0.0, 0.0, 1.0), (1.0, 1.0, 1.0))


# ----------------------------------------------------------------------------- helix reference

HELIX = HelixReference(center_m=(0.5, -0.5, 1.0), radius_m=1.2, climb_rate_mps=0.05,
                       angular_rate_radps=-0.35, phase0_rad=0.3, ramp_s=2.0)


def test_helix_keeps_the_reference_contract():
    """What the controller relies on of a :class:`Reference`: position_m keeps the shape of its times
    (S -> S + (3,)), and horizon(t0, n, dt) is position_m at t0 + i·dt, i = 0..n-1, as an (n, 3) array."""
    assert isinstance(HELIX, Reference)  # (the structural check; the behaviour follows)
    t = np.array([[0.0, 0.5, 1.0], [2.0, 7.5, 11.0]])
    p = HELIX.position_m(t)
    assert p.shape == (2, 3, 3)
    for idx in np.ndindex(t.shape):
        np.testing.assert_array_equal(p[idx], HELIX.position_m(float(t[idx])))
    assert HELIX.position_m(3.0).shape == (3,)
    h = HELIX.horizon(1.25, 50, 0.015)
    assert h.shape == (50, 3)
    # the same times computed the way horizon states them; 1e-15 m: one rounding of t0 + i·dt apart
    np.testing.assert_allclose(h, HELIX.position_m(1.25 + 0.015 * np.arange(50)), rtol=0, atol=1e-14)


def test_helix_positions():
    # t = 0: start point at phase0, start height, at rest.
    np.testing.assert_allclose(HELIX.position_m(0.0),
                               [0.5 + 1.2 * math.cos(0.3), -0.5 + 1.2 * math.sin(0.3), 1.0], atol=1e-15)
    np.testing.assert_allclose(HELIX.velocity_mps(0.0), [0.0, 0.0, 0.0], atol=1e-15)
    # before the start: hold the start point
    np.testing.assert_allclose(HELIX.position_m(-3.0), HELIX.position_m(0.0), atol=1e-15)
    # after the ramp, s = t - 1: at t = 11 s, s = 10 s -> α = 0.3 - 3.5, z = 1.5
    a = 0.3 - 3.5
    np.testing.assert_allclose(HELIX.position_m(11.0), [0.5 + 1.2 * math.cos(a), -0.5 + 1.2 * math.sin(a), 1.5],
                               atol=1e-14)
    # nominal speed after the ramp: sqrt((R ω)² + climb²)
    assert np.linalg.norm(HELIX.velocity_mps(11.0)) == pytest.approx(math.hypot(1.2 * 0.35, 0.05), rel=1e-14)
    # always on the cylinder of radius R
    t = np.linspace(-1.0, 30.0, 301)
    p = HELIX.position_m(t)
    assert p.shape == (301, 3)
    np.testing.assert_allclose(np.hypot(p[:, 0] - 0.5, p[:, 1] + 0.5), 1.2, rtol=1e-14)
    assert HELIX.position_m(np.zeros((2, 4))).shape == (2, 4, 3)
    assert HELIX.velocity_mps(np.zeros((2, 4))).shape == (2, 4, 3)


def test_helix_velocity_matches_finite_differences():
    """Central difference with h = 1e-5 s: truncation ~h² |p'''| and round-off ~1e-16/h, both < 1e-8 m/s."""
    h = 1e-5
    # avoid t = 0 and t = ramp_s, where the second derivative jumps
    t = np.concatenate([np.linspace(0.05, 1.95, 39), np.linspace(2.05, 25.0, 60)])
    fd = (HELIX.position_m(t + h) - HELIX.position_m(t - h)) / (2 * h)
    np.testing.assert_allclose(HELIX.velocity_mps(t), fd, rtol=0, atol=1e-8)


def test_helix_ramp_continuity():
    r = HELIX.ramp_s
    eps = 1e-9
    s_lo, s_hi = HELIX.progress_s(r - eps), HELIX.progress_s(r + eps)
    assert s_lo == pytest.approx(r / 2, abs=1e-8) and s_hi == pytest.approx(r / 2, abs=1e-8)
    assert HELIX.progress_rate(r - eps) == pytest.approx(1.0, abs=1e-8)
    assert HELIX.progress_rate(r + eps) == 1.0
    assert HELIX.progress_s(0.0) == 0.0 and HELIX.progress_rate(0.0) == 0.0
    assert HELIX.progress_s(1.0) == pytest.approx(1.0 / 4.0)  # t²/(2 ramp) = 1/4
    np.testing.assert_allclose(HELIX.velocity_mps(r - eps), HELIX.velocity_mps(r + eps), atol=1e-8)
    np.testing.assert_allclose(HELIX.position_m(r - eps), HELIX.position_m(r + eps), atol=1e-8)


def test_helix_without_ramp():
    h = HelixReference((0.0, 0.0, 0.0), 1.0, 0.1, 1.0, ramp_s=0.0)
    assert h.progress_s(2.0) == 2.0 and h.progress_s(-1.0) == 0.0
    np.testing.assert_allclose(h.velocity_mps(1e-6), [0.0, 1.0, 0.1], atol=1e-6)


def test_helix_horizon():
    hz = HELIX.horizon(3.0, 50, 0.015)
    assert hz.shape == (50, 3)
    np.testing.assert_allclose(hz, HELIX.position_m(3.0 + 0.015 * np.arange(50)), atol=0)
    np.testing.assert_allclose(hz[0], HELIX.position_m(3.0))
    with pytest.raises(ValueError, match="n must"):
        HELIX.horizon(0.0, 0, 0.015)
    with pytest.raises(ValueError, match="dt_s must"):
        HELIX.horizon(0.0, 10, 0.0)


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        ({"radius_m": 0.0}, "radius_m"),
        ({"radius_m": -1.0}, "radius_m"),
        ({"angular_rate_radps": 0.0}, "angular_rate_radps"),
        ({"climb_rate_mps": float("inf")}, "climb_rate_mps"),
        ({"ramp_s": -0.5}, "ramp_s"),
        ({"phase0_rad": float("nan")}, "phase0_rad"),
        ({"center_m": (0.0, 0.0)}, "center_m"),
    ],
)
def test_helix_validation(changes, field):
    kwargs = dict(center_m=(0.0, 0.0, 1.0), radius_m=1.0, climb_rate_mps=0.0, angular_rate_radps=0.3)
    kwargs.update(changes)
    with pytest.raises(ValueError, match=rf"HelixReference\.{field} must"):
        HelixReference(**kwargs)
