"""``minmpc soak``'s leak check: the RSS slope it reports (src/minmpc/soak.py), bounded.

A short lockstep run (90 simulated seconds, 6000 steps, 7-25 s of wall time on 2 cores, by the hour) with
RSS sampled every 0.05 s: reading /proc costs microseconds, and a fast hour still leaves well over the 20
samples a slope needs (0.25 s apart left 18 on a 7.5 s run).  Start-up growth (allocator arenas, the
recorder's first chunks) settles within the first half; a leak of anything kept per control step does
not, so the bound is on the second half's slope, as growth per step.
"""

from __future__ import annotations

import json

import pytest

from minmpc.service.runlog import read_steps
from minmpc.soak import STEPS_PER_SIMULATED_H, _rss_report, run_soak

SIM_S, SAMPLE_S = 90.0, 0.05


def test_rss_report_slope_per_step_from_a_known_line():
    """The report's figures from samples of a known leak: 2 MiB per wall minute at 3x real time is
    120 MiB per wall hour, 40 MiB per simulated hour, 40 · 1024 / 240,000 KiB per step; a flat second
    half reads 0.  Exact up to the least-squares solve's rounding (1e-9 relative)."""
    leak = [(t, 100.0 + 2.0 * t / 60.0) for t in (3.0 + 0.5 * k for k in range(200))]
    r = _rss_report(leak, speed=3.0)
    assert r["samples"] == 200 and r["start"] == pytest.approx(100.1) and r["peak"] == r["end"]
    assert r["slope_mib_per_h"] == pytest.approx(120.0, rel=1e-9)
    assert r["growth_kib_per_step"] == pytest.approx(40.0 * 1024 / STEPS_PER_SIMULATED_H, rel=1e-9)
    assert r["growth_kib_per_step_second_half"] == pytest.approx(r["growth_kib_per_step"], rel=1e-9)
    assert r["slope_stderr_mib_per_h"] == pytest.approx(0.0, abs=1e-6)
    assert r["slope_mib_per_h_after_1_min"] == pytest.approx(120.0, rel=1e-9)
    settled = [(t, 100.0 + min(t, 50.0) / 10.0) for t in (3.0 + 0.5 * k for k in range(200))]  # grows, then flat
    s = _rss_report(settled, speed=3.0)
    assert s["growth_kib_per_step"] > 0 and s["growth_kib_per_step_second_half"] == pytest.approx(0.0, abs=1e-9)
    early = [(0.5, 90.0), (1.0, 95.0)]  # start-up samples only: no steady state, no slope
    e = _rss_report(early, speed=3.0)
    assert e["samples"] == 0 and e["slope_mib_per_h"] is None and e["growth_kib_per_step_second_half"] is None


@pytest.mark.slow
def test_soak_memory_does_not_grow_per_step(tmp_path):
    r = run_soak(tmp_path / "soak", duration_s=SIM_S, sample_s=SAMPLE_S)
    assert r["outcome"] == "completed" and r["steps"] == round(SIM_S / 0.015)
    assert r["solver_failures"] == 0 and r["rejected_inputs"] == 0
    assert r["recorder"] == {"steps_sent": r["steps"], "steps_dropped": 0, "lost": False}
    assert json.loads((tmp_path / "soak" / "soak.json").read_text()) == json.loads(json.dumps(r))
    step_bytes = len(json.dumps(next(iter(read_steps(tmp_path / "soak" / "log.mcap")))).encode())
    # The leak this check is for: something kept per step (the service once kept every step for its
    # summary, ~1.5 KB a step).  A step's record held in Python takes more than its JSON, so keeping one a
    # step grows RSS by more than step_bytes a step.  Start-up and a recorder that lags on a loaded core (its
    # backlog of steps in flight; measured 0.31 KiB/step pinned beside a hog, 0.03 idle) stay below.
    bound_kib = step_bytes / 1024
    for who in ("rss_mib", "recorder_rss_mib"):
        m = r[who]
        print(f"{who}: {m['start']:.1f} -> {m['end']:.1f} MiB (peak {m['peak']:.1f}, {m['samples']} samples); "
              f"growth {m['growth_kib_per_step']:.4f} KiB/step over all, "
              f"{m['growth_kib_per_step_second_half']:.4f} ± {m['growth_stderr_kib_per_step_second_half']:.4f} "
              f"KiB/step over the second half (bound {bound_kib:.3f}: one step's log message, "
              f"{step_bytes} bytes)")
        assert m["samples"] >= 20, m  # enough for a slope (module docstring)
        # (the recorder's MCAP chunk index is ~0.01 KiB a step in an hour's run, docs/performance.md)
        assert m["growth_kib_per_step_second_half"] < bound_kib, m
    assert r["rss_mib"]["peak"] < 300  # docs/performance.md: service peak RSS < 300 MB
