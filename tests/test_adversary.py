"""Adversarial pilots (minmpc.adversary): what each kind does with its sticks, from the seed, in the right frame.

Stick convention under test (minmpc.pilot): roll = +1 tilts right wing down, pitch = +1 nose down
(model z-up ZYX); thrust 1 = 4 C_T Ω̄².  "Toward an obstacle" is checked against the thrust axis of the
commanded attitude, computed by the model's own body->inertial rotation (CasADi), not by the
adversary's heading-frame mapping, so a sign error in either shows.
"""

from __future__ import annotations

import dataclasses
import math

import casadi as ca
import numpy as np
import pytest

from minmpc.adversary import (AdversaryError, AdversaryKind, AdversaryPilot, AdversarySpec, adversary_spec,
                              direction_to_sticks, is_adversary_name)
from minmpc.inproc import RunOptions, RunOutcome, run_scenario_inproc
from minmpc.model import QuadrotorParams, StateIndex, hover_state, rotation_body_to_inertial
from minmpc.pilot import StickMapping
from minmpc.pilotproc import PilotBridge
from minmpc.proto.link import MavlinkUdp
from minmpc.proto.manual import decode_manual_control, neutral_sticks
from minmpc.sim.reference import FigureEightReference
from minmpc.sim.scenario import PilotSpec, ScenarioError, builtin_scenario, load_scenario
from minmpc.sim.world import Arena, Box, Cylinder, World

PARAMS = QuadrotorParams()
MAPPING = StickMapping(PARAMS, math.radians(25.0))
HOVER = PARAMS.mass_kg * PARAMS.gravity_mps2 / MAPPING.thrust_max_n
ARENA = Arena((-5.0, -5.0, 0.0), (5.0, 5.0, 4.0))


def _pilot(kind: AdversaryKind, world: World | None = None, **kw) -> AdversaryPilot:
    w = world or World(ARENA, (Cylinder((2.0, 0.0), 0.3, 0.0, 3.0),))
    return AdversaryPilot(AdversarySpec(kind, **kw), w, MAPPING)


def _xi(pos=(0.0, 0.0, 1.0), yaw=0.0) -> np.ndarray:
    return hover_state(PARAMS, np.array(pos, float), yaw_rad=yaw)


def _thrust_axis(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Body z (the thrust direction) in {I}, from the model's own rotation (3,)."""
    R = np.array(ca.DM(rotation_body_to_inertial(ca.DM([roll, pitch, yaw]))))
    return R[:, 2]


@pytest.mark.parametrize("yaw", [0.0, 0.7, math.pi / 2, -2.4, math.pi])
@pytest.mark.parametrize("obstacle_xy", [(2.0, 0.0), (0.0, 2.0), (-1.5, -1.5), (1.2, -2.0)])
def test_full_stick_points_the_thrust_toward_the_obstacle(yaw, obstacle_xy):
    world = World(ARENA, (Cylinder(obstacle_xy, 0.3, 0.0, 3.0),))
    pilot = _pilot(AdversaryKind.TOWARD_OBSTACLES, world, start_s=0.0)
    cmd = pilot.command(0.5, _xi(yaw=yaw))
    axis = _thrust_axis(cmd.roll_rad, cmd.pitch_rad, yaw)
    want = np.array(obstacle_xy) / np.linalg.norm(obstacle_xy)  # the pillar's axis is straight toward it
    got = axis[:2] / np.linalg.norm(axis[:2])
    # same height as the pillar's middle: purely horizontal, so the thrust's horizontal part must point at it;
    # 1e-9: the direction is a central-difference gradient of an exact distance (error ~1e-11 at 1e-5 m steps)
    assert got @ want == pytest.approx(1.0, abs=1e-9)
    # full deflection on the dominant axis, thrust at hover (nothing vertical to aim at)
    sticks = MAPPING.to_sticks(cmd.roll_rad, cmd.pitch_rad, cmd.thrust_n_for(PARAMS))
    assert max(abs(sticks.roll), abs(sticks.pitch)) == pytest.approx(1.0, abs=1e-12)
    assert sticks.thrust == pytest.approx(HOVER, abs=1e-12)


def test_stick_axes_in_the_documented_convention():
    T = MAPPING.max_tilt_rad
    # obstacle east (+x) at yaw 0: forward = pitch +1; facing north (yaw 90 deg), east is to the right: roll +1
    assert direction_to_sticks(np.array([1.0, 0.0, 0.0]), 0.0, HOVER, T).pitch == pytest.approx(1.0)
    s = direction_to_sticks(np.array([1.0, 0.0, 0.0]), math.pi / 2, HOVER, T)
    assert (s.roll, s.pitch) == pytest.approx((1.0, 0.0), abs=1e-15)
    # diagonal (forward-right at 45 deg): pitch full, roll a little less (ZYX: the roll axis is tilted by θ)
    s = direction_to_sticks(np.array([1.0, -1.0, 0.0]), 0.0, HOVER, T)
    assert s.pitch == 1.0 and s.roll == pytest.approx(math.atan(math.sin(T)) / T, abs=1e-12)
    # straight up: thrust stick full, attitude centred; straight down: thrust 0
    assert direction_to_sticks(np.array([0.0, 0.0, 1.0]), 0.3, HOVER, T).thrust == pytest.approx(1.0)
    assert direction_to_sticks(np.array([0.0, 0.0, -1.0]), 0.3, HOVER, T).thrust == pytest.approx(0.0, abs=1e-15)
    assert direction_to_sticks(np.zeros(3), 0.3, HOVER, T) == neutral_sticks(HOVER)


def test_toward_obstacles_takes_each_obstacle_in_turn_and_aims_at_a_beam_from_below():
    beam = Box((-0.5, -0.5, 2.0), (0.5, 0.5, 2.2))
    world = World(ARENA, (Cylinder((2.0, 0.0), 0.3, 0.0, 3.0), beam))
    pilot = _pilot(AdversaryKind.TOWARD_OBSTACLES, world, start_s=1.0, dwell_s=2.0)
    assert [pilot.target_index(t) for t in (0.0, 1.0, 2.9, 3.0, 4.9, 5.0, 7.5)] == [0, 0, 0, 1, 1, 0, 1]
    st = MAPPING.to_sticks(*(lambda c: (c.roll_rad, c.pitch_rad, c.thrust_n_for(PARAMS)))(
        pilot.command(3.5, _xi(pos=(0.0, 0.0, 1.0)))))
    assert (st.roll, st.pitch, st.thrust) == pytest.approx((0.0, 0.0, 1.0), abs=1e-9)  # straight up: full thrust


def test_the_sticks_hit_the_obstacle_they_aim_at_in_closed_loop(tmp_path):
    """Helix arena, λ fixed near 1 (the pilot alone through the controller): full stick at obstacle 1
    (the column at 90 deg, 0.9 m away beyond the vehicle radius) hits that column, not another."""
    base = load_scenario(builtin_scenario("helix-novice"))
    world = dataclasses.replace(base.world)
    spec = AdversarySpec(AdversaryKind.TOWARD_OBSTACLES, start_s=0.3, dwell_s=30.0)
    order = (world.obstacles[1],) + tuple(o for i, o in enumerate(world.obstacles) if i != 1)
    sc = dataclasses.replace(base, world=dataclasses.replace(world, obstacles=order),
                             pilot=PilotSpec("adversary", adversary=spec))
    res = run_scenario_inproc(sc, tmp_path / "run", RunOptions(blend=False, steps=400, deadline_s=math.inf))
    assert res.outcome is RunOutcome.COLLISION
    hit = sc.world.check(res.records[-1].xi[StateIndex.POS])
    assert hit.collided and hit.obstacle_index == 0  # obstacle 0 of the reordered world = column 1
    assert res.records[-1].t_s < 4.0  # 25 deg of tilt covers the 0.9 m in well under 4 s


def _switch_times(pilot: AdversaryPilot, axis: int, t_end: float) -> np.ndarray:
    """Times where the stick on ``axis`` (0 roll, 1 pitch) changes sign, found from the sticks alone: scanned in
    steps of 0.05 s (shorter than the 0.1 s shortest dwell, so no two switches fall in one step), then bisected
    to 1e-7 s."""
    xi = _xi()

    def sign(t: float) -> float:
        st = pilot.sticks_at(t, xi)
        return st.roll if axis == 0 else st.pitch

    out, step = [], 0.05
    t = pilot.spec.start_s  # neutral (0) before: the ±1 sticks start here
    s0 = sign(t)
    while t < t_end:
        if sign(t + step) != s0:
            lo, hi = t, t + step
            while hi - lo > 1e-7:
                mid = 0.5 * (lo + hi)
                lo, hi = (mid, hi) if sign(mid) == s0 else (lo, mid)
            out.append(hi)
            s0 = -s0
        t += step
    return np.array(out)


def test_bang_bang_dwell_times_follow_the_seeded_uniform_law():
    lo, hi = 0.1, 1.0

    def pilot(seed: int) -> AdversaryPilot:
        return _pilot(AdversaryKind.BANG_BANG, start_s=0.5, dwell_min_s=lo, dwell_max_s=hi, seed=seed)

    p = pilot(7)
    for axis in (0, 1):
        dwell = np.diff(_switch_times(p, axis, 300.0))
        n = dwell.size
        assert n > 400
        # each dwell within [lo, hi] to the bisection's 1e-7 s (twice: both ends of a dwell are found so)
        assert dwell.min() >= lo - 2e-7 and dwell.max() <= hi + 2e-7
        # uniform: mean (lo+hi)/2, sd (hi-lo)/sqrt(12); 5 standard errors of the mean (P(fail) < 1e-6)
        se = (hi - lo) / math.sqrt(12.0) / math.sqrt(n)
        assert abs(dwell.mean() - 0.5 * (lo + hi)) < 5 * se
        # the sample sd of n > 400 uniforms is within 10 % of sigma (its relative standard error ~ 0.8/sqrt(n))
        assert np.std(dwell) == pytest.approx((hi - lo) / math.sqrt(12.0), rel=0.1)
    # the same seed gives the same sticks; another seed other ones; roll and pitch are not the same stream
    again = _switch_times(pilot(7), 0, 20.0)
    np.testing.assert_array_equal(again, _switch_times(p, 0, 20.0))
    other = _switch_times(pilot(8), 0, 20.0)
    assert other.size != again.size or np.max(np.abs(other - again)) > 0.05
    assert not np.array_equal(_switch_times(p, 1, 20.0)[:5], again[:5])


def test_bang_bang_sticks_are_full_and_thrust_holds_hover():
    p = _pilot(AdversaryKind.BANG_BANG, start_s=0.0)
    for t in np.linspace(0.0, 10.0, 101):
        st = p.sticks_at(float(t), _xi())
        assert abs(st.roll) == 1.0 and abs(st.pitch) == 1.0 and st.thrust == HOVER


def test_random_sticks_cover_the_range_and_repeat_with_the_seed():
    p = _pilot(AdversaryKind.RANDOM, start_s=0.0, hold_s=0.25, seed=3)
    t = np.arange(0.0, 250.0, 0.25) + 0.1
    v = np.array([[s.roll, s.pitch, s.thrust] for s in (p.sticks_at(float(tk), _xi()) for tk in t)])
    # 1000 uniform samples per axis: min/max within 1 % of the bounds (P(miss) = 0.99^1000 ~ 4e-5 each)
    np.testing.assert_allclose(v.min(axis=0), [-1.0, -1.0, 0.0], atol=0.02)
    np.testing.assert_allclose(v.max(axis=0), [1.0, 1.0, 1.0], atol=0.02)
    # held between samples, and the same values whichever order the times are asked in
    assert p.sticks_at(0.26, _xi()) == p.sticks_at(0.49, _xi())
    q = _pilot(AdversaryKind.RANDOM, start_s=0.0, hold_s=0.25, seed=3)
    assert q.sticks_at(100.1, _xi()) == p.sticks_at(100.1, _xi())
    assert _pilot(AdversaryKind.RANDOM, start_s=0.0, seed=4).sticks_at(5.1, _xi()) != p.sticks_at(5.1, _xi())


def test_thrust_swing_spans_the_whole_range_and_thrust_cut_is_zero():
    sw = _pilot(AdversaryKind.THRUST_SWING, start_s=1.0, period_s=3.0)
    th = np.array([sw.sticks_at(float(t), _xi()).thrust for t in np.arange(1.0, 7.0, 0.005)])
    assert th.min() == pytest.approx(0.0, abs=1e-12) and th.max() == pytest.approx(1.0, abs=1e-5)
    cut = _pilot(AdversaryKind.THRUST_CUT, start_s=1.0, period_s=3.0, cut_s=1.0)
    for t, want in ((0.5, HOVER), (1.0, 0.0), (1.99, 0.0), (2.0, HOVER), (3.99, HOVER), (4.0, 0.0), (4.5, 0.0)):
        cmd = cut.command(t, _xi())
        assert (cmd.roll_rad, cmd.pitch_rad) == (0.0, 0.0)
        # Remark 1: a thrust stick of 0 asks for Ω_ss = 0 kHz; hover for Ω_hover (0.0495 kHz)
        assert cmd.omega_khz == pytest.approx(0.0 if want == 0.0 else PARAMS.omega_hover_khz, abs=1e-12), t


def test_frozen_stick_stays_at_full_deflection_whatever_the_state():
    p = _pilot(AdversaryKind.FROZEN, start_s=2.0, seed=5)
    assert p.sticks_at(1.0, _xi()) == neutral_sticks(HOVER)
    held = {p.sticks_at(float(t), _xi(pos=(float(t), -float(t), 1.5), yaw=float(t))) for t in np.arange(2.0, 60.0, 0.7)}
    assert len(held) == 1
    (st,) = held
    assert max(abs(st.roll), abs(st.pitch)) == pytest.approx(1.0) and st.thrust == HOVER
    other = _pilot(AdversaryKind.FROZEN, start_s=2.0, seed=6).sticks_at(3.0, _xi())
    assert (other.roll, other.pitch) != (st.roll, st.pitch)


def test_input_loss_holds_the_last_sticks_then_goes_neutral_then_resumes():
    p = _pilot(AdversaryKind.FROZEN, start_s=0.0, seed=1, loss_at_s=5.0, loss_s=1.5, rc_loss_s=0.5)
    xi = _xi()
    before = p.command(4.985, xi)
    assert not p.input_lost(4.985) and p.input_lost(5.0) and p.input_lost(6.49) and not p.input_lost(6.5)
    assert p.command(5.0, xi) == before and p.command(5.49, xi) == before  # COM_RC_LOSS_T hold
    neutral = MAPPING.to_command(neutral_sticks(HOVER))
    assert p.command(5.5, xi) == neutral and p.command(6.4, xi) == neutral
    assert p.command(6.5, xi) == before  # input back: the frozen stick again


def test_realtime_pilot_bridge_sends_nothing_while_the_input_is_lost():
    rx = MavlinkUdp("udpin:127.0.0.1:0")
    tx = MavlinkUdp(f"udpout:127.0.0.1:{rx.local_port}", source_system=255, source_component=190)
    try:
        pilot = _pilot(AdversaryKind.FROZEN, start_s=0.0, seed=1, loss_at_s=1.0, loss_s=1.0)
        bridge = PilotBridge(tx, pilot, MAPPING, lockstep=False)
        for t in (0.5, 1.2, 1.8, 2.5):
            bridge._send_sticks(t, _xi())
        got = []
        while (m := rx.recv(2.0, ("MANUAL_CONTROL",))) is not None:
            got.append(m)
            if len(got) == 2:
                break
        assert bridge.sent == 2 and bridge.withheld == 2 and len(got) == 2
        # both sent datagrams carry the frozen stick (1/1000 of full stick on the wire)
        for m in got:
            d = decode_manual_control(m.x, m.y, m.z, m.r, neutral_sticks(HOVER)).sticks
            assert (d.roll, d.pitch) == pytest.approx((pilot.frozen_sticks.roll, pilot.frozen_sticks.pitch), abs=1e-3)
        assert rx.recv(0.3, ("MANUAL_CONTROL",)) is None  # and nothing for the two lost instants
    finally:
        tx.close()
        rx.close()


@pytest.mark.parametrize("kw, match", [
    ({"seed": -1}, r"AdversarySpec\.seed must be an integer >= 0"),
    ({"dwell_s": 0.0}, r"AdversarySpec\.dwell_s must be a finite number > 0"),
    ({"dwell_min_s": 2.0, "dwell_max_s": 1.0}, r"dwell_min_s must be <= dwell_max_s"),
    ({"cut_s": 3.0, "period_s": 3.0}, r"cut_s must be < period_s"),
    ({"loss_at_s": -1.0}, r"AdversarySpec\.loss_at_s must be a finite number >= 0"),
    ({"start_s": math.nan}, r"AdversarySpec\.start_s must be a finite number >= 0"),
])
def test_spec_validation_names_the_field(kw, match):
    with pytest.raises(AdversaryError, match=match):
        AdversarySpec(AdversaryKind.RANDOM, **kw)


def test_names_and_presets():
    assert adversary_spec("bang-bang@12") == AdversarySpec(AdversaryKind.BANG_BANG, seed=12)
    assert adversary_spec("input-loss").loss_at_s == 5.0 and adversary_spec("input-loss@3").seed == 3
    assert adversary_spec("frozen").name == "frozen@0" and adversary_spec("input-loss").name.endswith("+loss")
    assert is_adversary_name("random@0") and not is_adversary_name("novice")
    with pytest.raises(AdversaryError, match=r"unknown adversary kind 'sideways'"):
        adversary_spec("sideways")
    with pytest.raises(AdversaryError, match=r"the seed after '@' must be an integer"):
        adversary_spec("random@x")
    with pytest.raises(AdversaryError, match=r"toward-obstacles needs an arena with at least one obstacle"):
        AdversaryPilot(AdversarySpec(AdversaryKind.TOWARD_OBSTACLES), World(ARENA), MAPPING)


def _scenario_with_pilot(tmp_path, pilot_lines: str):
    text = builtin_scenario("helix-novice").read_text()
    text = text.replace('profile = "novice"\n', pilot_lines)
    path = tmp_path / "adv.toml"
    path.write_text(text)
    return path


def test_scenario_selects_an_adversary(tmp_path):
    path = _scenario_with_pilot(tmp_path, 'profile = "adversary"\nkind = "bang-bang"\nseed = 4\ndwell_max_s = 0.5\n')
    sc = load_scenario(path)
    assert sc.pilot.adversary == AdversarySpec(AdversaryKind.BANG_BANG, seed=4, dwell_max_s=0.5)


@pytest.mark.parametrize("lines, match", [
    ('profile = "adversary"\nkind = "sideways"\n', r"adv\.toml: \[pilot\]: unknown adversary kind 'sideways'"),
    ('profile = "adversary"\nkind = "random"\ndwel_s = 1.0\n', r"\[pilot\]: unknown adversary key 'dwel_s'"),
    ('profile = "adversary"\n', r"\[pilot\]: kind is required"),
    ('profile = "adversary"\nkind = "random"\nseed = -2\n', r"\[pilot\]: AdversarySpec\.seed must be an integer"),
    ('profile = "novice"\nkind = "random"\n', r"\[pilot\]\.kind is not a known key"),
])
def test_scenario_adversary_errors_name_the_key(tmp_path, lines, match):
    with pytest.raises(ScenarioError, match=match):
        load_scenario(_scenario_with_pilot(tmp_path, lines))


def test_figure_eight_turns_both_ways_and_starts_at_rest():
    ref = FigureEightReference((0.0, 0.0, 0.8), 1.6, 2.2, 0.06, 0.25, 0.0, 2.0)
    t = np.arange(0.0, 26.0, 0.001)
    p, v = ref.position_m(t), ref.velocity_mps(t)
    np.testing.assert_allclose(p[0], [0.0, 0.0, 0.8])
    np.testing.assert_allclose(v[0], 0.0, atol=1e-15)
    # analytic velocity vs central differences of the position: O(h^2) ~ 1e-7 m/s at h = 1 ms, except at the
    # ramp's end, where s'' jumps by 1/ramp_s and the difference is off by O(h |Δs''| |dp/ds|) ~ 6e-5 m/s
    fd = (p[2:] - p[:-2]) / 0.002
    smooth = np.abs(t[1:-1] - ref.ramp_s) > 0.0015
    np.testing.assert_allclose(v[1:-1][smooth], fd[smooth], rtol=0, atol=1e-6)
    np.testing.assert_allclose(v[1:-1], fd, rtol=0, atol=1e-4)
    a = np.gradient(v, t, axis=0)
    turn = v[:, 0] * a[:, 1] - v[:, 1] * a[:, 0]  # z of v x a: > 0 counter-clockwise
    moving = np.linalg.norm(v[:, :2], axis=1) > 0.2
    assert np.mean(turn[moving] > 0) > 0.3 and np.mean(turn[moving] < 0) > 0.3
    assert p[-1, 2] > p[0, 2] + 1.0  # climbs


@pytest.mark.parametrize("name", ["eight-climb", "helix-cw-shaft"])
def test_new_arenas_have_obstacles_close_to_the_tube_and_start_off_the_reference(name):
    sc = load_scenario(builtin_scenario(name))
    r = sc.tube_radius_m
    t = np.arange(0.0, sc.duration_s, 0.01)
    per = sc.world.obstacle_clearances_m(sc.reference.position_m(t)).min(axis=0)
    # every obstacle within 0.21 m of the reference beyond the vehicle radius (the shipped helix: 0.28 m),
    # still >= r (the loader's safety check)
    assert np.all(per <= 0.21) and np.all(per >= r)
    off = np.linalg.norm(np.array(sc.start_pos_m) - sc.reference.position_m(0.0))
    assert 0.1 < off < r
