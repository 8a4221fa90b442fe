"""The closed loop against a stored golden run (tests/data/golden_novice_300.npz), and independent checks
of the two recorded inputs the suite trusts: the golden run's states against a second implementation of
eq (9) (tests/helpers/eq9.py, written from the paper) driven by its own stored torques, and the
``helix-replay`` stick file (sim/scenarios/experienced-sticks.csv) against the physics of the helix it
was recorded on."""

import importlib.util
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from helpers.eq9 import C_T, G, M, OMEGA_MAX, R_np, rk4

DATA = Path(__file__).with_name("data")
SCENARIOS = Path(__file__).parents[1] / "sim" / "scenarios"
DT = 0.015  # control period, s
PLANT_SUBSTEPS = 15  # the simulator's plant: 1 ms RK4 substeps (docs/model.md)


def test_novice_run_matches_the_golden_run():
    spec = importlib.util.spec_from_file_location("regen_golden", DATA / "regen_golden.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    pos, lam, tau = mod.golden_run()
    gold = np.load(DATA / "golden_novice_300.npz")
    dpos = float(np.abs(pos - gold["pos_m"]).max())
    dlam = float(np.abs(lam - gold["lam"]).max())
    dtau = float(np.abs(tau - gold["tau_nm"]).max())
    print(f"golden run: max |Δp| = {dpos:.3e} m, max |Δλ| = {dlam:.3e}, max |Δτ| = {dtau:.3e} N·m")
    # Same wheel, same JIT code: bit-identical here.  Another compiler or libm
    # may move the QP's interior-point path within its 1e-6 (scaled) tolerance;
    # 1e-6 m / 1e-6 / 1e-7 N·m still catch any change of the model, cost or loop.
    assert dpos < 1e-6
    assert dlam < 1e-6
    assert dtau < 1e-7


@pytest.mark.slow
def test_golden_positions_are_eq9_flown_with_the_golden_torques():
    """The golden run's path is what the paper's model makes of its torques: from hover at the scenario's
    start (Ω_hov = sqrt(m g / 4 C_T), at rest, level), each stored τ_k held for one period through the
    NumPy eq (9) with the plant's 1 ms RK4, and nothing of minmpc's model or simulator on the way."""
    gold = np.load(DATA / "golden_novice_300.npz")
    pos, tau = gold["pos_m"], gold["tau_nm"]
    ref = tomllib.loads((SCENARIOS / "helix-novice.toml").read_text())["reference"]
    xi = np.zeros(16)  # level, at rest: the vehicle starts hovering at the reference's t = 0 point
    xi[:3] = np.add(ref["center_m"], [ref["radius_m"] * math.cos(ref["phase0_rad"]),
                                      ref["radius_m"] * math.sin(ref["phase0_rad"]), 0.0])
    xi[12:] = math.sqrt(M * G / (4 * C_T))
    assert np.array_equal(xi[:3], pos[0])
    path, half = [xi], [xi]
    for k in range(len(pos) - 1):
        path.append(rk4(path[-1], tau[k], DT, PLANT_SUBSTEPS))
    path = np.array(path)
    for k in range(60):  # the integrator's own error: the first 0.9 s again with 0.5 ms substeps
        half.append(rk4(half[-1], tau[k], DT, 2 * PLANT_SUBSTEPS))
    err_rk4 = float(np.abs(np.array(half)[:, :3] - path[:61, :3]).max())
    diff = float(np.abs(path[:, :3] - pos).max())
    moved = float(np.linalg.norm(pos[-1] - pos[0]))
    print(f"golden vs NumPy eq (9): max |Δp| = {diff:.2e} m over {len(pos)} steps ({moved:.2f} m flown); "
          f"RK4 1 ms vs 0.5 ms over 60 steps {err_rk4:.2e} m")
    assert moved > 0.3  # the comparison is of a real flight, not of a vehicle at rest
    # The same integration in another operation order: roundoff (1e-16 m a step) grown by an open loop
    # over 4.5 s.  1e-10 m is 1e6 x that roundoff and 60 x the 1 ms step's own error over 0.9 s (printed),
    # orders below what a changed model constant or integrator would move the path by.
    assert diff < 1e-10


def _replay():
    sc = tomllib.loads((SCENARIOS / "helix-replay.toml").read_text())
    d = np.genfromtxt(SCENARIOS / sc["pilot"]["replay_file"], delimiter=",", names=True)
    return sc, d


def test_replay_sticks_hold_the_helix_climb_by_momentum():
    """The recorded pilot's thrust, as the stick file says it (thrust in [0, 1] of 4 C_T Ω̄², roll and pitch
    in [-1, 1] of max_tilt), has the vertical impulse the helix asks for: ∫(F cosφ cosθ − m g) dt = m Δv_z,
    with Δv_z the reference's climb rate (it starts at rest)."""
    sc, d = _replay()
    t = d["t_s"]
    assert np.allclose(np.diff(t), DT, atol=1e-12) and t[0] == 0.0 and len(t) == round(sc["duration_s"] / DT)
    tilt = math.radians(sc["pilot"]["max_tilt_deg"])
    assert np.all(np.abs(d["roll"]) <= 1) and np.all(np.abs(d["pitch"]) <= 1)
    assert np.all((d["thrust"] >= 0) & (d["thrust"] <= 1))
    f_n = d["thrust"] * 4 * C_T * OMEGA_MAX ** 2
    f_vert = f_n * np.cos(d["roll"] * tilt) * np.cos(d["pitch"] * tilt)
    span_s = len(t) * DT  # each sample held for one period
    want = M * G + M * sc["reference"]["climb_rate_mps"] / span_s
    print(f"replay sticks: mean vertical thrust {f_vert.mean():.6f} N, m g + m Δv_z / T = {want:.6f} N")
    # The pilot flies through the blend (λ near 1 for this pilot), so the vehicle's own climb at the end
    # may differ from the reference's: 0.01 m/s of it is m · 0.01 / T of mean thrust (5e-4 N).  Without
    # the climb term the mean would be off by 2.6e-3 N: the check sees the climb itself.
    assert abs(f_vert.mean() - want) < M * 0.01 / span_s


def test_replay_sticks_ask_for_the_helix_centripetal_acceleration():
    """After the reference's speed ramp, the horizontal acceleration the sticks command (thrust along the
    body z axis, rotated by the commanded roll and pitch, yaw 0) is the helix's R ω², pointing at its axis."""
    sc, d = _replay()
    ref, tilt = sc["reference"], math.radians(sc["pilot"]["max_tilt_deg"])
    f_n = d["thrust"] * 4 * C_T * OMEGA_MAX ** 2
    acc = np.array([f / M * R_np(np.array([r * tilt, p * tilt, 0.0])) @ [0.0, 0.0, 1.0]
                    for f, r, p in zip(f_n, d["roll"], d["pitch"])])
    t = d["t_s"]
    ramp = ref["ramp_s"]
    s = np.where(t < ramp, t * t / (2 * ramp), t - ramp / 2)  # the reference's progress (sim/reference.py)
    alpha = ref["phase0_rad"] + ref["angular_rate_radps"] * s
    to_axis = -np.stack([np.cos(alpha), np.sin(alpha)], axis=1)
    late = t >= ramp + 1.0  # a second after the ramp: the pilot has caught up with the speed
    a_h = np.linalg.norm(acc[late, :2], axis=1)
    centripetal = ref["radius_m"] * ref["angular_rate_radps"] ** 2
    cos_axis = np.sum(acc[late, :2] * to_axis[late], axis=1) / a_h
    print(f"replay sticks: mean horizontal acceleration {a_h.mean():.4f} m/s² vs R ω² = {centripetal:.4f}; "
          f"mean cosine to the axis {cos_axis.mean():.4f}")
    # 2 %: the experienced flight stays within ~0.02 m of R = 1 m, and R ω² scales with the radius flown
    assert a_h.mean() == pytest.approx(centripetal, rel=0.02)
    assert cos_axis.mean() > 0.99  # within ~8° of the axis on average
