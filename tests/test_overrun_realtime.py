"""The overrun rule in a real-time SITL run with fault injection (issue 13, "a deadline rule that degrades
gracefully"): ``minmpc scenario run bounds-stick-steps --sitl --realtime --inject-solver-delay-ms MS``.

Every RTI feedback phase of the service sleeps MS more (``OcpSettings.inject_delay_s``), so every step is
later than the 15 ms deadline and flies its late plan at stage ⌈t/Δt⌉ − 1 (latency compensation, off by
default, is not asked for); the states the slow service cannot keep up with are passed over for the newest
(``skipped_states``).  The scenario replays full-stick
steps and reversals, so the rotor-speed and torque bounds bind as well.  What must hold, idle and on one
core beside a CPU hog (the ``machine`` fixture): the run ends with its summary whatever happens, and the
degradation is said — the overrun warning in the service's log, ``overruns`` / ``latency_compensated`` /
``late_stage_max`` / ``skipped_states`` in ``summary.json`` and in the ``health`` topic on Zenoh, read by an independent
subscriber process while the vehicle flies.  At 20 ms (1.4 Δt) the vehicle is also still flown, idle: no
collision, brief excursions out of the tube B (figures and the 30/40 ms rows: docs/reliability.md).
"""

from __future__ import annotations

from pathlib import Path

from helpers.zenoh_sub import samples, zenoh_subscriber
from minmpc.service.runlog import read_summary
from minmpc.sim.scenario import builtin_scenario
from minmpc.sitl import SitlOptions, run_scenario_sitl

DT_S = 0.015
STEPS = 600  # 9 s of the scenario: the 1 s settle, then seven full-stick manoeuvres
VEHICLE = "ovr1"


def _fly(tmp_path: Path, delay_ms: float) -> tuple[dict, list[dict], str]:
    """The real-time SITL run with the delay injected: (summary.json, health payloads from Zenoh in arrival
    order, each with the subscriber's ``t_rx``, service log).  The processes inherit this test process's
    core (the ``machine`` fixture pins it when loaded)."""
    with zenoh_subscriber(tmp_path, f"minmpc/{VEHICLE}/telemetry/health") as (endpoint, got):
        out = tmp_path / "run"
        summary = run_scenario_sitl(builtin_scenario("bounds-stick-steps"), out, SitlOptions(
            realtime=True, steps=STEPS, vehicle=VEHICLE, zenoh_connect=(endpoint,),
            inject_solver_delay_s=delay_ms / 1000.0, timeout_s=240))
    health = [{**x["payload"], "t_rx": x["t_rx"]} for x in samples(got)]
    assert read_summary(out / "log.mcap")["overruns"] == summary["overruns"]  # the log's summary is the same
    print(f"\n{delay_ms:.0f} ms: {summary['steps']} steps, {summary['overruns']} overruns, late_stage_max "
          f"{summary['late_stage_max']}, {summary['skipped_states']} states passed over, max deviation "
          f"{summary['max_deviation_m']:.3f} m, outside B {100 * summary['fraction_outside_tube']:.1f} %, "
          f"outcome {summary['outcome']}; {len(health)} health samples")
    return summary, health, (out / "service.log").read_text()


def _says_so(summary: dict, health: list[dict], svc_log: str, delay_ms: float) -> None:
    """The degradation is reported in all three places, with the same counts."""
    steps = summary["steps"]
    assert steps >= 3, summary  # (a loaded core at 2.7 Δt can lose the flight within its first second)
    # every feedback sleeps delay_ms > Δt, so every step flown overran or failed (a failed QP is counted
    # as a failure, not an overrun; the recorder may drop a step under load: the cumulative counts of the
    # last recorded step are then larger than the steps recorded)
    assert summary["overruns"] + summary["solver_failures"] >= steps
    assert summary["overruns"] >= 0.9 * steps
    # stage ⌈t/Δt⌉ − 1 with t ≥ delay: at least ⌈delay/Δt⌉ − 1; a loaded core only makes t longer (latency
    # compensation is off by default: minmpc service --latency-compensation)
    least = max(1, -(-int(delay_ms) // int(1e3 * DT_S)) - 1)
    assert summary["late_stage_max"] >= least, summary["late_stage_max"]
    assert summary["latency_compensated"] == 0
    assert summary["skipped_states"] > 0  # the service could not keep up with one state per 15 ms
    assert "ms deadline: its plan flies from stage" in svc_log, svc_log[-3000:]
    # Zenoh health: the counts while flying (1 Hz of the wall clock), and the final ones equal the summary's
    flying = [h for h in health if h["armed"] and h["overruns"] > 0]
    assert flying, health[-5:]
    assert [h["overruns"] for h in flying] == sorted(h["overruns"] for h in flying)  # cumulative, as published
    last = max(health, key=lambda h: (h["overruns"], h["t_rx"]))
    assert last["overruns"] == summary["overruns"]
    assert last["late_stage_max"] == summary["late_stage_max"]
    assert last["skipped_states"] == summary["skipped_states"]
    assert last["latency_compensated"] == summary["latency_compensated"]


def test_a_solver_1_4_dt_slow_flies_late_plans_and_says_so(machine, tmp_path):
    """20 ms of delay against Δt = 15 ms: every step late, the vehicle still flown (no collision; it leaves
    B briefly: 0–6 % of the steps, max deviation 0.16–0.26 m idle, so ≤ 15 % is asserted, against 17–52 %
    at 40 ms) and the counts reported."""
    summary, health, svc_log = _fly(tmp_path, 20.0)
    _says_so(summary, health, svc_log, 20.0)
    if machine.pinned:
        # a loaded core adds its own waits to the 20 ms (docs/reliability.md): the flight may be lost; if so
        # the run ends with the simulator's collision as its outcome, never a hang or a crash
        assert summary["outcome"] in ("completed", "collision")
    else:
        assert summary["outcome"] == "completed" and not summary["collided"]
        assert summary["fraction_outside_tube"] <= 0.15, summary["fraction_outside_tube"]


def test_a_solver_2_7_dt_slow_degrades_and_says_so(machine, tmp_path):
    """40 ms of delay (2.7 Δt): late plans at stage ≥ 2 cannot hold the vehicle in B under full-stick
    steps.  The run must end by itself with its summary (completed or the simulator's collision), report
    the counts in the log, the summary and the health topic, and leave B in the record, not silently."""
    summary, health, svc_log = _fly(tmp_path, 40.0)
    _says_so(summary, health, svc_log, 40.0)
    assert summary["outcome"] in ("completed", "collision")
    degraded = summary["outcome"] == "collision" or summary["max_deviation_m"] > summary["tube_radius_m"]
    assert degraded, summary  # if it ever holds B at 2.7 Δt, this test and docs/reliability.md are out of date
