"""SITL scenario runs: three real processes on 127.0.0.1 (simulator, service, pilot)."""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

from helpers.zenoh_sub import samples, zenoh_subscriber
from minmpc.inproc import ClosedLoop, RunOptions
from minmpc.service.runlog import read_steps, read_summary
from minmpc.sim.scenario import builtin_scenario, load_scenario, open_scenario
from minmpc.sitl import SIM_LISTENING, SitlError, SitlOptions, run_scenario_sitl

STEPS = 200
TIMING_FIELDS = ("prep_ms", "feedback_ms", "total_ms")


def _without_timing(msg: dict) -> dict:
    m = json.loads(json.dumps(msg))
    for k in TIMING_FIELDS:
        m["solver"].pop(k)
    return m


@pytest.fixture(scope="module")
def sitl_runs(tmp_path_factory):
    """Two lockstep runs of one scenario started at the same instant (each child binds port 0 and says
    which port it got, so they cannot race for one)."""
    scenario = builtin_scenario("helix-novice")
    a = tmp_path_factory.mktemp("sitl-a")
    b = tmp_path_factory.mktemp("sitl-b")
    with ThreadPoolExecutor(2) as pool:
        fa = pool.submit(run_scenario_sitl, scenario, a, SitlOptions(steps=STEPS, zenoh=False))
        fb = pool.submit(run_scenario_sitl, scenario, b, SitlOptions(steps=STEPS, zenoh=False))
        sa, sb = fa.result(), fb.result()
    return (a, sa), (b, sb)


def test_two_runs_started_at_once_both_complete_on_ports_of_their_own(sitl_runs):
    """No port is picked by the runner: the simulator's and the service's are the ones they bound, and the
    two simultaneous runs got different ones."""
    (a, sa), (b, sb) = sitl_runs
    assert (sa["outcome"], sa["steps"], sb["outcome"], sb["steps"]) == ("completed", STEPS, "completed", STEPS)
    ports = []
    for d in (a, b):
        sim_port = int(SIM_LISTENING.search((d / "sim.log").read_text()).group(1))
        svc = json.loads((d / "service-ports.json").read_text())
        ports.append((sim_port, svc["gcs"]))
        assert 0 not in ports[-1]
    assert len(set(ports[0]) | set(ports[1])) == 4, ports


def test_lockstep_run_completes_and_writes_the_inproc_outputs(sitl_runs):
    (a, s), _ = sitl_runs
    assert s["outcome"] == "completed" and s["mode"] == "sitl" and s["steps"] == STEPS
    assert read_summary(a / "log.mcap")["steps"] == STEPS
    assert len(list(read_steps(a / "log.mcap"))) == STEPS
    for name in ("sim.log", "service.log", "pilot.log"):
        assert (a / name).exists()


def test_lockstep_is_deterministic(sitl_runs):
    (a, _), (b, _) = sitl_runs
    la = [_without_timing(m) for m in read_steps(a / "log.mcap")]
    lb = [_without_timing(m) for m in read_steps(b / "log.mcap")]
    # Everything but the wall-clock solver timings is bit-identical: simulated
    # time, not the machine's load, drives every process.
    assert la == lb


def test_lockstep_agrees_with_inproc(sitl_runs, tmp_path):
    (a, _), _ = sitl_runs
    sitl = list(read_steps(a / "log.mcap"))
    loop = ClosedLoop(load_scenario(builtin_scenario("helix-novice")),
                      RunOptions(steps=STEPS, deadline_s=math.inf, wire_sticks=True))
    ref = loop.run(tmp_path).records
    pos_s = np.array([m["pos_m"] for m in sitl])
    pos_i = np.array([r.xi[:3] for r in ref])
    lam_s = np.array([m["blend"]["lambda"] for m in sitl])
    lam_i = np.array([r.lam for r in ref])
    dpos, dlam = float(np.abs(pos_s - pos_i).max()), float(np.abs(lam_s - lam_i).max())
    print(f"SITL vs in-process (sticks through MANUAL_CONTROL's encoding): max |Δp| = {dpos:.2e} m, "
          f"max |Δλ| = {dlam:.2e}")
    # The wire carries float32 (relative 6e-8) state and telemetry; over 200
    # closed-loop steps that grew to 8e-8 m / 4e-7 when measured: 1e-6 m and
    # 1e-5 leave margin without hiding a real divergence (sticks not quantized
    # the same way already give 7e-4 m).
    assert dpos < 1e-6
    assert dlam < 1e-5


def test_dead_child_fails_the_run_naming_it(tmp_path):
    def kill_when_flying() -> None:
        # in flight, not after a fixed delay (a whole run can take less than 4 s): once the service's
        # log holds its first chunk of steps
        deadline = time.monotonic() + 60
        mcap = tmp_path / "log.mcap"
        size0 = 0  # the header and schemas, written at open
        while time.monotonic() < deadline:
            size = mcap.stat().st_size if mcap.exists() else 0
            if size0 == 0:
                size0 = size
            elif size > size0 + 5000:
                break
            time.sleep(0.005)
        pilot[0].kill()

    pilot: list[subprocess.Popen] = []

    def kill_pilot(children):
        pilot.append(children["pilot"])
        threading.Thread(target=kill_when_flying, daemon=True).start()

    t0 = time.monotonic()
    with pytest.raises(SitlError, match="pilot exited with status -9"):
        run_scenario_sitl(builtin_scenario("helix-novice"), tmp_path,
                          SitlOptions(zenoh=False, on_started=kill_pilot, timeout_s=120))
    assert time.monotonic() - t0 < 60
    pids = json.loads((tmp_path / "sitl-pids.json").read_text())
    for pid in pids.values():
        assert not Path(f"/proc/{pid}").exists() or "zombie" in Path(f"/proc/{pid}/status").read_text().lower()


def _ignore_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)


@pytest.mark.parametrize("inherited", ["default", "ignored"])
def test_ctrl_c_stops_every_process(tmp_path, inherited):
    """Ctrl-C (SIGINT) in the middle of a real-time flight (20 s of wall clock: it lands mid-flight on any
    machine), also to a run that inherited SIGINT ignored, as a shell without job control starts a
    background command: that run had ignored it and flown to its end (exit 0) while its children stopped."""
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "minmpc", "scenario", "run", "helix-novice", "--sitl",
                             "--realtime", "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, preexec_fn=_ignore_sigint if inherited == "ignored" else None)
    t_sent = t_stopped = None
    try:
        # fly until the service's log holds at least one flushed chunk (67 steps, 1 s)
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            if (out / "log.mcap").exists() and next(iter(read_steps(out / "log.mcap")), None) is not None:
                break
            time.sleep(0.25)
        t_sent = time.monotonic()
        proc.send_signal(signal.SIGINT)
        rc = proc.wait(30)
        t_stopped = time.monotonic()
    finally:
        if proc.poll() is None:
            proc.kill()
    assert rc != 0
    assert t_sent is not None and t_stopped - t_sent < 15  # stopped, not flown on to the end of its 20 s
    pids = json.loads((out / "sitl-pids.json").read_text())
    time.sleep(0.5)
    alive = [n for n, pid in pids.items() if Path(f"/proc/{pid}").exists()
             and "zombie" not in Path(f"/proc/{pid}/status").read_text().lower()]
    assert alive == []
    # what was flown is kept: the service closed its log on SIGINT
    assert len(list(read_steps(out / "log.mcap"))) > 0


def test_zenoh_telemetry_seen_by_an_independent_subscriber(tmp_path):
    out = tmp_path / "run"
    with zenoh_subscriber(tmp_path, "minmpc/sitlq/telemetry/**") as (endpoint, got):
        run_scenario_sitl(builtin_scenario("helix-novice"), out,
                          SitlOptions(steps=400, vehicle="sitlq", zenoh_connect=(endpoint,)))
    lines = samples(got)
    keys = {x["key"] for x in lines}
    for topic in ("state", "pilot", "command", "blend", "solver", "prediction", "reference"):
        assert f"minmpc/sitlq/telemetry/{topic}" in keys
    log = {m["step"]: m for m in read_steps(out / "log.mcap")}
    blends = [x["payload"] for x in lines if x["key"].endswith("/blend")]
    # Zenoh's DROP congestion control drops what a subscriber falling behind cannot take: a lockstep run
    # publishes several times faster than real time (measured 324-400 of 400 delivered, by the machine's
    # hour).  What holds whatever the hour: most arrive, and every one that does is the step the log holds.
    assert len(blends) > 400 // 2
    for b in blends:
        assert b["lambda"] == log[b["step"]]["blend"]["lambda"]
    states = [x["payload"] for x in lines if x["key"].endswith("/state")]
    for st in states[-20:]:
        assert st["pos_m"] == log[st["step"]]["pos_m"]


def test_sitl_needs_nothing_but_loopback(tmp_path):
    """The whole SITL (three processes, MAVLink, Zenoh) in a network namespace whose only
    interface is lo: proof that nothing talks beyond 127.0.0.1."""
    out = tmp_path / "ns"
    cmd = (f"ip link set lo up && {sys.executable} -m minmpc scenario run helix-experienced --sitl "
           f"--steps 60 --out {out} --json")
    p = subprocess.run(["unshare", "-n", "sh", "-c", cmd], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    s = json.loads(p.stdout)
    assert s["outcome"] == "completed" and s["steps"] == 60


def test_soak_reports_steps_counters_and_memory(tmp_path):
    from minmpc.soak import run_soak

    r = run_soak(tmp_path / "soak", duration_s=45.0, sample_s=0.5)  # ~12 s of wall time
    assert r["outcome"] == "completed" and r["steps"] == 3000
    assert r["solver_failures"] == 0 and r["rejected_inputs"] == 0
    assert r["rss_mib"]["samples"] > 0 and r["rss_mib"]["peak"] >= r["rss_mib"]["start"] > 50
    rec = r["recorder_rss_mib"]  # the recorder process, sampled beside the service
    assert rec["samples"] > 0 and rec["peak"] >= rec["start"] > 30
    assert r["recorder"] == {"steps_sent": r["steps"], "steps_dropped": 0, "lost": False}
    assert r["max_deviation_m"] < 0.175
    assert (tmp_path / "soak" / "soak.json").exists()


def test_rotor_factor_reaches_all_three_processes(tmp_path):
    """``--rotor-factor paper-literal`` flies the simulator, the service and the pilot on 1/m: the lockstep
    run equals the in-process paper-literal run and not the default (1/J_m) one."""
    steps = 120
    sc = builtin_scenario("helix-novice")
    s = run_scenario_sitl(sc, tmp_path / "sitl", SitlOptions(steps=steps, zenoh=False, rotor_factor="paper-literal"))
    assert s["outcome"] == "completed"
    pos_s = np.array([m["pos_m"] for m in read_steps(tmp_path / "sitl" / "log.mcap")])
    runs = {}
    for rf in ("paper-literal", "jm"):
        loop = ClosedLoop(open_scenario(str(sc), rf), RunOptions(steps=steps, deadline_s=math.inf,
                                                                 wire_sticks=True, write_log=False))
        runs[rf] = np.array([r.xi[:3] for r in loop.run(None).records])
    same = float(np.abs(pos_s - runs["paper-literal"]).max())
    other = float(np.abs(pos_s - runs["jm"]).max())
    print(f"paper-literal SITL vs in-process: {same:.2e} m; vs the jm model: {other:.2e} m")
    assert same < 1e-6  # the float32 wire, as in test_lockstep_agrees_with_inproc
    assert other > 1e-4  # the two models part by far more than the wire's rounding
