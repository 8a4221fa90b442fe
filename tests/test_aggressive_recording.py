"""The recorded aggressive stick file's recipe (sim/scenarios/record_aggressive_sticks.py), flown short:
MAVSDK streams the seeded aggressive pattern at 50 Hz to a real-time service and arms while the sticks
stream; the stick file is what the service received.  Idle and on one core beside a CPU hog."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from minmpc.pilot import load_stick_file
from minmpc.service.blender import BlenderSettings
from minmpc.service.linkloss import LAMBDA_RECOVERY_TAU_S
from minmpc.service.runlog import read_steps

SCRIPT = Path(__file__).resolve().parents[1] / "sim" / "scenarios" / "record_aggressive_sticks.py"
_spec = importlib.util.spec_from_file_location("record_aggressive_sticks", SCRIPT)
rec = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(rec)  # the pattern it flies (a script beside the scenarios, not a package module)
STEPS = 400  # 6 s: the arm, the λ ramp and a dozen full-stick segments
DT_S = 0.015


def test_recording_through_mavsdk_arms_with_live_sticks_and_keeps_the_wire_quantization(machine, tmp_path):
    run, csv = tmp_path / "run", tmp_path / "sticks.csv"
    p = machine.run([sys.executable, str(SCRIPT), "--out", str(run), "--csv", str(csv), "--steps", str(STEPS)],
                    capture_output=True, text=True, timeout=300, stdin=subprocess.DEVNULL)
    summary = json.loads((run / "summary.json").read_text())
    print(f"\n{machine.name}: {summary['outcome']}, {summary['steps']} steps, max deviation "
          f"{summary['max_deviation_m']:.3f} m, torques at their bound on "
          f"{100 * summary['bounds']['torque_at_bound_fraction']:.1f} % of the steps, overruns {summary['overruns']}")
    assert p.returncode == 0, (p.stdout[-2000:], p.stderr[-3000:])
    assert summary["outcome"] == "completed" and summary["max_deviation_m"] < summary["tube_radius_m"]
    samples = load_stick_file(csv)
    steps = list(read_steps(run / "log.mcap"))
    # one sample per step flown; a loaded core passes over a few states for newer ones (skipped_states)
    assert len(samples) == len(steps) == summary["steps"]
    assert 0.95 * STEPS <= len(steps) <= STEPS
    assert samples[0].t_s == 0.0  # the first armed step: the simulator's clock starts at the arm
    sticks = np.array([(s.sticks.roll, s.sticks.pitch, s.sticks.thrust) for s in samples])
    # MANUAL_CONTROL carries 1/1000 of full stick: the received sticks are on that grid (to the float
    # round trip through radians and rotor speed, 1e-6 of full stick)
    assert np.abs(sticks * 1000 - np.round(sticks * 1000)).max() < 1e-6
    # aggressive: full roll or pitch on many steps
    assert np.mean(np.abs(sticks[:, :2]).max(axis=1) >= 0.999) > 0.2
    # what the service received is the pattern MAVSDK sent (x pitch, y roll, z thrust), to the wire's
    # 1/1000: checked in the middle of each segment of >= 0.4 s, where the 60 ms slew is done for any
    # offset up to 0.14 s between the pattern's clock (MAVSDK's arm) and the simulator's (its first armed
    # step).  Idle, that segment's target arrived; on the loaded core the input may lag by more than that
    # (measured once: > 0.2 s), so there the target of that segment or of the one before it
    t = np.array([s.t_s for s in samples])
    segs = rec.pattern(STEPS * DT_S)
    own = late = 0
    for (tp, *before), (t0, *target), (t1, *_) in zip(segs, segs[1:], segs[2:]):
        if t1 - t0 >= 0.4 and t1 < t[-1]:
            got = sticks[int(np.argmin(np.abs(t - 0.5 * (t0 + t1))))]
            if got == pytest.approx(target, abs=1.5e-3):
                own += 1
            else:
                assert machine.pinned and got == pytest.approx(before, abs=1.5e-3), (t0, t1, got, target, before)
                late += 1
    assert own + late >= 3 and own >= late, (own, late)
    # the 50 Hz stream sampled by the 15 ms loop: a sample repeats on some steps and not on others
    same = np.all(np.diff(sticks, axis=0) == 0, axis=1)
    assert 0.05 < same.mean() < 0.999
    # armed while the sticks streamed: λ held at 0.5, then the recovery filter (no jump to the PH index)
    lam = np.array([m["blend"]["lambda"] for m in steps])
    n_hold = BlenderSettings().lambda_initial_hold_steps
    assert np.all(lam[:n_hold] == 0.5)
    assert lam[n_hold] - 0.5 <= DT_S / LAMBDA_RECOVERY_TAU_S * 0.5 + 1e-12, lam[n_hold]
    svc_log = (run / "service.log").read_text()
    assert "with pilot input live: lambda rises from 0.5" in svc_log, svc_log[-2000:]
