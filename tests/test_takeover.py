"""Taking over a flight in progress (service/takeover.py).

Unit tests of the slew limit, then the service's own step (``_on_state``, its
sockets unused) handing over from a first service to a second one after a
0.6 s failsafe at hover torque: the plant is the simulator's
(:class:`minmpc.sim.plant.QuadrotorPlant`, 1 ms sub-steps), the pilot's sticks
are fixed.  The real-process restart is in tests/test_restart.py.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from minmpc.model import QuadrotorModel, QuadrotorParams, hover_state
from minmpc.pilot import StickInput
from minmpc.service.takeover import TakeoverEvent, TakeoverSettings, TorqueTakeover
from minmpc.sim.plant import QuadrotorPlant
from minmpc.sim.scenario import load_scenario, resolve_scenario
from minmpc.sitl import free_port

P = QuadrotorParams()
DT = 0.015
SLEW = TakeoverSettings().slew_nm_per_step
# The QP meets its bounds to its 1e-6 tolerance in scaled units (τ/τ_max): 1.3e-7 N·m; the service also
# clips to the limit, so the command's step can exceed the slew by rounding only.
STEP_TOL_NM = 1e-12


def test_box_is_a_widening_envelope_around_the_applied_torque():
    t = TorqueTakeover(50, P.tau_max_nm)
    assert t.box() is None and not t.active
    t.start(np.array([0.07, 0.08, 0.075, 0.076]))
    lo, hi = t.box()
    assert lo.shape == hi.shape == (50, 4)
    assert np.allclose(hi[0] - lo[0], 2 * SLEW) and np.allclose(hi[9] - lo[9], 20 * SLEW)
    assert np.allclose((lo + hi)[0] / 2, [0.07, 0.08, 0.075, 0.076])
    assert np.allclose(t.clip(np.array([0.2, -0.2, 0.075, 0.0])), [0.08, 0.07, 0.075, 0.066])
    assert np.allclose(hi[49] - lo[49], 100 * SLEW)


def test_released_after_steps_clear_of_the_limit():
    t = TorqueTakeover(50, P.tau_max_nm, TakeoverSettings(release_after_steps=3))
    tau = np.full(4, P.tau_hover_nm)
    t.start(tau)
    assert t.update(tau + SLEW) is None  # on the limit
    assert t.limited_steps == 1
    events = [t.update(tau + SLEW + 0.001 * k) for k in (1, 2, 3)]  # 0.001 per step: clear of it
    assert events == [None, None, TakeoverEvent.RELEASED] and not t.active and t.box() is None


def test_limit_doubles_every_doubling_steps_until_it_cannot_bind():
    st = TakeoverSettings(doubling_steps=5)
    t = TorqueTakeover(50, P.tau_max_nm, st)
    tau = np.full(4, P.tau_hover_nm)
    t.start(tau)
    slews, events = [], []
    while t.active:
        slews.append(t.slew_nm)
        lo, hi = t.box()
        tau = hi[0].copy()  # always on the limit
        assert np.allclose(hi[3] - tau, 3 * slews[-1])  # stage i: (i + 1) s_k from the previous torque
        events.append(t.update(tau))
    assert np.allclose(slews[:11:5], [SLEW, 2 * SLEW, 4 * SLEW])
    # released when s_k >= 2 τ_max: 2^(k/5) >= 25.7 -> k = 24 steps (0.36 s)
    assert len(slews) == 24 and events[-1] is TakeoverEvent.WIDENED and events[:-1] == [None] * 23
    assert st.slew_at(24) >= 2 * P.tau_max_nm > st.slew_at(23)


@pytest.mark.parametrize("field, value, match", [
    ("slew_nm_per_step", 0.0, "slew_nm_per_step must be positive"),
    ("slew_nm_per_step", math.nan, "slew_nm_per_step must be positive"),
    ("release_after_steps", 0, "release_after_steps must be an integer >= 1"),
    ("release_after_steps", True, "release_after_steps must be an integer >= 1"),
    ("doubling_steps", 2.5, "doubling_steps must be an integer >= 1"),
])
def test_settings_are_validated(field, value, match):
    with pytest.raises(ValueError, match=match):
        TakeoverSettings(**{field: value})


def test_start_rejects_non_finite_torque():
    with pytest.raises(ValueError, match="tau_applied_nm must be 4 finite torques"):
        TorqueTakeover(50, P.tau_max_nm).start(np.array([0.07, math.nan, 0.07, 0.07]))


# --------------------------------------------------------------- the service's step


def _service(settings_kw: dict):
    from minmpc.service.daemon import ControlService, ServiceSettings

    sc = load_scenario(resolve_scenario("helix-novice"))
    svc = ControlService(sc, ServiceSettings(gcs_url="udpin:127.0.0.1:0", sim_url=f"udpout:127.0.0.1:{free_port()}",
                                             zenoh=False, lockstep_pilot=True, arm_on_start=True,
                                             recorder_in_process=True, **settings_kw))
    svc.gcs._sticks = StickInput(0.15, -0.1, 0.53)  # as if MANUAL_CONTROL had set them
    svc._wait_pilot_input = lambda resend=None: True
    sent: list[np.ndarray] = []
    svc._send_command = lambda t_us, tau: sent.append(np.array(tau, float))
    return svc, sc, sent


def _fly(svc, plant, sent, k_from: int, k_to: int, applied: np.ndarray) -> None:
    """Steps k_from..k_to-1; ``applied`` (4,) the torque over the step before k_from, as the simulator reports."""
    for k in range(k_from, k_to):
        svc._assembler.applied_tau_nm = applied.copy()
        svc._on_state(k * 15000, plant.state)
        applied = sent[-1]
        plant.advance(applied)


def _handover(takeover: TakeoverSettings | None, fly_s: float = 5.0, gap_s: float = 0.6):
    """First service flies ``fly_s``, the vehicle holds hover torque for ``gap_s``, a second one takes over."""
    model = QuadrotorModel()
    first, sc, sent1 = _service({})
    second, _, sent2 = _service({"takeover": takeover})
    try:
        plant = QuadrotorPlant(model, hover_state(P, np.array(sc.start_pos_m, float)), DT, 0.001)
        n_fly, n_gap = int(round(fly_s / DT)), int(round(gap_s / DT))
        hover = np.full(4, P.tau_hover_nm)
        _fly(first, plant, sent1, 0, n_fly, hover)
        for _ in range(n_gap):  # the simulator's failsafe
            plant.advance(hover)
        k0 = n_fly + n_gap
        recs = []
        add = second.recorder.summary.add
        second.recorder.summary.add = lambda r: (recs.append(r), add(r))
        _fly(second, plant, sent2, k0, k0 + 300, hover)
        normal = float(np.abs(np.diff(np.array(sent1[67:]), axis=0)).max())  # after the start transient
        steps = np.abs(np.diff(np.array([hover, *sent2]), axis=0)).max(axis=1)
        dev = np.array([np.linalg.norm(r.xi[0:3] - r.ref_pos_m) for r in recs])
        return normal, steps, dev, second.takeover
    finally:
        for s in (first, second):
            s.gcs.close()
            s.sim.close()


def test_second_service_takes_over_without_a_torque_spike():
    normal, steps, dev, tk = _handover(TakeoverSettings())
    _, raw_steps, raw_dev, _ = _handover(None)  # full authority at once
    schedule = np.array([TakeoverSettings().slew_at(k) for k in range(len(steps))])
    print(f"\nafter a 0.6 s failsafe: first torque step {steps[0]:.4f} N·m with the slew limit, largest "
          f"{steps.max():.4f} ({tk.limited_steps} steps on it); without: first {raw_steps[0]:.4f}, largest "
          f"{raw_steps.max():.4f}; normal flight {normal:.4f} N·m; max deviation {dev.max():.3f} m "
          f"(without the limit {raw_dev.max():.3f} m)")
    assert steps[0] <= SLEW + STEP_TOL_NM
    assert np.all(steps <= schedule + STEP_TOL_NM)  # step k moves at most s_k
    # the spike the limit removes: 10x a normal flight step (measured 0.0149 against 0.0015 N·m;
    # 0.074 N·m with the 13x slower paper-literal rotor)
    assert raw_steps[0] > 5 * normal and raw_steps[0] > SLEW
    assert steps.max() < 0.8 * raw_steps.max()  # measured 0.0152 against 0.0221 N·m
    assert not tk.active and tk.takeovers == 1
    assert dev.max() < 0.175  # the vehicle stays inside the tube r
