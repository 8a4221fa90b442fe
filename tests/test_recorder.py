"""The service's recorder (service/recorder.py): the step frame, the pipe, the process, its failures.

Numbers cross the pipe as float64, so a round trip is exact (tolerance 0):
anything else is a wrong slice of the layout.
"""

from __future__ import annotations

import fcntl
import json
import logging
import math
import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from minmpc.service import recorder as R
from minmpc.service.runlog import read_steps, read_summary
from minmpc.sim.scenario import builtin_scenario, load_scenario
from minmpc.proto.logschema import NO_OBSTACLES_CLEARANCE_M
from minmpc.summary import StepRecord

N = 50
SCENARIO = builtin_scenario("helix-novice")
BOUNDS = {"omega_min_khz": 0.0, "omega_max_khz": 0.09, "tau_max_nm": 0.1285}  # the model's, for the summary


def _record(k: int, rng: np.random.Generator) -> StepRecord:
    return StepRecord(t_s=k * 0.015, xi=rng.normal(size=16), ref_pos_m=rng.normal(size=3),
                      pilot_nu=rng.normal(size=6), tau_nm=rng.normal(size=4), mi_stage1=rng.normal(size=6),
                      lam=float(rng.uniform(0.01, 0.99)), d_res_m=float(rng.uniform()), d_max_m=float(rng.uniform()),
                      d_sat_m=float(rng.uniform()), prep_s=float(rng.uniform(1e-4, 1e-3)),
                      feedback_s=float(rng.uniform(1e-4, 1e-3)), qp_status=R.QP_STATUSES[k % 4], qp_iter=k % 7,
                      failures=k // 3, overruns=k // 5, clearance_m=math.nan, collided=False, lam_held=k % 2 == 0)


def _extras(rng: np.random.Generator, href: bool = True) -> R.StepExtras:
    return R.StepExtras(sticks=tuple(rng.uniform(-1, 1, 3).tolist()), input_age_s=float(rng.uniform()),
                        stale=bool(rng.integers(2)), tube_radius_m=0.3, overhead_s=float(rng.uniform(1e-4, 1e-3)),
                        overhead_cpu_s=float(rng.uniform(1e-4, 1e-3)),
                        split_s=tuple(rng.uniform(0, 1e-4, len(R.SPLIT_PARTS)).tolist()),
                        pred_pos_m=rng.normal(size=(N + 1, 3)),
                        href_pos_m=rng.normal(size=(N + 1, 3)) if href else None)


def _flying_record(k: int) -> StepRecord:
    """A plausible step near the scenario's start (for summaries that must validate)."""
    sc = load_scenario(SCENARIO)
    xi = np.zeros(16)
    xi[0:3] = np.asarray(sc.start_pos_m) + [0.001 * k, 0.0, 0.0]
    xi[12:16] = 1.0
    return StepRecord(t_s=k * 0.015, xi=xi, ref_pos_m=np.asarray(sc.start_pos_m, float), pilot_nu=np.ones(6),
                      tau_nm=np.full(4, 0.05), mi_stage1=np.ones(6), lam=0.5, d_res_m=0.1, d_max_m=0.2, d_sat_m=0.3,
                      prep_s=3e-4, feedback_s=1e-4, qp_status="ok", qp_iter=0, failures=0, overruns=0,
                      clearance_m=math.nan, collided=False, lam_held=k < 3)


def test_step_frame_round_trip_is_exact():
    rng = np.random.default_rng(1)
    wire = R.StepWire(N)
    assert wire.payload_bytes < 4096  # under PIPE_BUF: one write is atomic
    for k, href in [(0, True), (7, False), (123456, True)]:
        rec, ex = _record(k, rng), _extras(rng, href)
        k2, rec2, ex2 = wire.unpack(wire.pack(k, rec, ex))
        assert k2 == k
        for f in ("xi", "ref_pos_m", "pilot_nu", "tau_nm", "mi_stage1"):
            np.testing.assert_array_equal(getattr(rec2, f), getattr(rec, f))
        for f in ("t_s", "lam", "d_res_m", "d_max_m", "d_sat_m", "prep_s", "feedback_s", "qp_status", "qp_iter",
                  "failures", "overruns", "lam_held"):
            assert getattr(rec2, f) == getattr(rec, f), f
        assert math.isnan(rec2.clearance_m) and rec2.collided is False  # the recorder's to fill in
        assert ex2.sticks == ex.sticks and ex2.split_s == ex.split_s and ex2.stale == ex.stale
        assert (ex2.input_age_s, ex2.overhead_s, ex2.overhead_cpu_s) == (ex.input_age_s, ex.overhead_s,
                                                                         ex.overhead_cpu_s)
        np.testing.assert_array_equal(ex2.pred_pos_m, ex.pred_pos_m)
        if href:
            np.testing.assert_array_equal(ex2.href_pos_m, ex.href_pos_m)
        else:
            assert ex2.href_pos_m is None


def test_step_frames_of_another_size_or_status_are_refused():
    wire = R.StepWire(N)
    rng = np.random.default_rng(2)
    payload = wire.pack(1, _record(1, rng), _extras(rng))
    with pytest.raises(ValueError, match=rf"step frame of 2448 bytes, expected {wire.payload_bytes} \(horizon 50\)"):
        wire.unpack(payload[:2448])
    bad = np.frombuffer(payload, dtype=np.float64).copy()
    bad[wire.layout["qp_status"]] = 9
    with pytest.raises(ValueError, match=r"QP status code 9"):
        wire.unpack(bad.tobytes())


def test_reader_reassembles_frames_split_across_reads():
    r, w = os.pipe()
    try:
        reader = R._Reader(r)
        frames = [R.frame(R.KIND_HEALTH, json.dumps({"i": i}).encode()) for i in range(5)]
        blob = b"".join(frames)
        got = []
        for cut in (3, 17, len(blob)):  # a frame header and a payload cut in two
            os.write(w, blob[:cut])
            blob = blob[cut:]
            got += reader.frames()
        assert [json.loads(p)["i"] for _, p in got] == list(range(5))
        os.close(w)
        w = -1
        assert reader.frames() == [] and reader.eof
    finally:
        os.close(r)
        if w >= 0:
            os.close(w)


def _recorder(tmp_path, **kw) -> R.Recorder:
    settings = R.RecorderSettings(scenario=SCENARIO, horizon_steps=N, out_dir=tmp_path, **BOUNDS,
                                  **kw)
    return R.open_recorder(settings, load_scenario(SCENARIO))


def test_serve_records_steps_checks_collisions_and_writes_the_summary(tmp_path):
    rec_obj = _recorder(tmp_path)
    wire = R.StepWire(N)
    rng = np.random.default_rng(3)
    r, w = os.pipe()
    fcntl.fcntl(w, fcntl.F_SETPIPE_SZ, R.PIPE_BYTES)  # (written before it is read: one page per step frame)
    for k in range(20):
        os.write(w, R.frame(R.KIND_STEP, wire.pack(k, _flying_record(k), _extras(rng))))
    os.write(w, R.frame(R.KIND_CONFIG, json.dumps({"MI_R": 0.3}).encode()))
    os.write(w, R.frame(R.KIND_FINAL, json.dumps({"outcome": "completed", "wall_s": 1.5, "blend": True}).encode()))
    os.close(w)
    summary = R.serve(r, rec_obj, wire, poll_s=0.001)
    os.close(r)
    assert summary["steps"] == 20 and summary["outcome"] == "completed"
    assert rec_obj.config == {"MI_R": 0.3}
    steps = list(read_steps(tmp_path / "log.mcap"))
    assert [s["step"] for s in steps] == list(range(20))
    sc = load_scenario(SCENARIO)
    for k in (0, 19):  # the recorder's collision check of each step's position, as the in-process run's
        want = sc.world.check(np.asarray(sc.start_pos_m, float) + [0.001 * k, 0.0, 0.0]).clearance_m
        assert steps[k]["clearance_m"] == min(want, NO_OBSTACLES_CLEARANCE_M) and not steps[k]["collided"]
    assert [s["blend"]["lambda_held"] for s in steps[:4]] == [True, True, True, False]  # the hold flag crossed
    logged = read_summary(tmp_path / "log.mcap")
    assert logged["steps"] == 20 and logged["lambda_initial_hold"] == {"steps": 3, "lambda": 0.5}
    assert logged["bounds"]["omega_max_khz"] == BOUNDS["omega_max_khz"]  # the settings' bounds
    assert logged["bounds"]["rotor_at_bound_fraction"] == 1.0  # (the records' 1 kHz is far beyond 0.09)
    assert json.loads((tmp_path / "summary.json").read_text())["service_overhead_split_ms"].keys() == set(
        R.SPLIT_PARTS)


def test_a_collision_the_simulator_reports_is_a_collision_of_the_summary(tmp_path):
    """No flown state touched an obstacle (the records fly 1 mm steps in free space), but the simulator
    reported a collision (outcome "collision": its 1 ms plant, between two flown states): the summary says
    collided, as the sweep's targets read it."""
    rec_obj = _recorder(tmp_path)
    wire = R.StepWire(N)
    r, w = os.pipe()
    for k in range(5):
        os.write(w, R.frame(R.KIND_STEP, wire.pack(k, _flying_record(k), _extras(np.random.default_rng(k)))))
    os.write(w, R.frame(R.KIND_FINAL, json.dumps({"outcome": "collision", "wall_s": 0.1, "blend": True}).encode()))
    os.close(w)
    summary = R.serve(r, rec_obj, wire, poll_s=0.001)
    os.close(r)
    steps = list(read_steps(tmp_path / "log.mcap"))
    assert not any(st["collided"] for st in steps)  # no flown state collided
    assert summary["outcome"] == "collision" and summary["collided"] is True
    assert json.loads((tmp_path / "summary.json").read_text())["collided"] is True


def test_a_pipe_closed_without_an_outcome_is_recorded_as_interrupted_and_bad_frames_are_counted(tmp_path, caplog):
    rec_obj = _recorder(tmp_path)
    wire = R.StepWire(N)
    r, w = os.pipe()
    os.write(w, R.frame(R.KIND_STEP, wire.pack(0, _flying_record(0), _extras(np.random.default_rng(4)))))
    os.write(w, R.frame(R.KIND_STEP, b"\0" * 16))  # a frame of the wrong size: rejected, not fatal
    os.write(w, R.frame(99, b"{}"))
    os.write(w, R.frame(R.KIND_STEP, wire.pack(1, _flying_record(1), _extras(np.random.default_rng(5)))))
    os.close(w)
    with caplog.at_level(logging.ERROR, logger="minmpc.service.recorder"):
        summary = R.serve(r, rec_obj, wire, poll_s=0.001)
    os.close(r)
    assert summary["outcome"] == "interrupted" and summary["steps"] == 2
    assert "rejected (2 so far)" in caplog.text and "unknown frame kind 99" in caplog.text


def _process(tmp_path, block: bool = True) -> R.RecorderProcess:
    proc = R.RecorderProcess(R.RecorderSettings(scenario=SCENARIO, horizon_steps=N,
                                                out_dir=tmp_path, **BOUNDS), block_when_full=block)
    proc.wait_ready(60)
    return proc


def test_the_process_records_what_the_service_hands_over(tmp_path):
    proc = _process(tmp_path)
    rng = np.random.default_rng(6)
    for k in range(200):
        proc.add(k, _flying_record(k), _extras(rng))
    proc.health({"t_s": 3.0})
    assert proc.finish("completed", 3.0, True) == 0
    assert proc.counters() == {"steps_sent": 200, "steps_dropped": 0, "lost": False}
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["steps"] == 200 and summary["outcome"] == "completed" and summary["blend"] is True
    assert len(list(read_steps(tmp_path / "log.mcap"))) == 200


def test_a_service_that_dies_still_leaves_a_closed_log_and_a_summary(tmp_path):
    proc = _process(tmp_path)
    for k in range(30):
        proc.add(k, _flying_record(k), _extras(np.random.default_rng(k)))
    proc._close_fd()  # what the kernel does when the service is killed
    assert proc.proc.wait(30) == 0
    assert json.loads((tmp_path / "summary.json").read_text())["outcome"] == "interrupted"
    assert read_summary(tmp_path / "log.mcap")["steps"] == 30  # the MCAP has its footer: not a cut file


def test_the_recorder_ignores_sigint(tmp_path):
    proc = _process(tmp_path)
    proc.proc.send_signal(signal.SIGINT)  # Ctrl-C reaches the whole process group
    proc.add(0, _flying_record(0), _extras(np.random.default_rng(0)))
    assert proc.finish("interrupted", 0.1, True) == 0
    assert json.loads((tmp_path / "summary.json").read_text())["steps"] == 1


def test_a_dead_recorder_is_logged_once_and_the_service_goes_on(tmp_path, caplog):
    proc = _process(tmp_path)
    proc.proc.kill()
    proc.proc.wait(10)
    with caplog.at_level(logging.ERROR, logger="minmpc.service.recorder"):
        for k in range(5):
            proc.add(k, _flying_record(k), _extras(np.random.default_rng(k)))
        proc.health({"t_s": 0.0})
    assert proc.lost and caplog.text.count("the recorder is gone") == 1
    assert proc.finish("completed", 1.0, True) == -signal.SIGKILL


def test_real_time_drops_and_counts_steps_when_the_recorder_stalls(tmp_path, caplog):
    proc = _process(tmp_path, block=False)
    os.kill(proc.proc.pid, signal.SIGSTOP)  # a stalled recorder
    try:
        with caplog.at_level(logging.WARNING, logger="minmpc.service.recorder"):
            longest = 0.0  # the longest single hand-off, s: a wait on the stalled recorder would last until SIGCONT
            for k in range(3000):  # 8.7 MB: more than the pipe and the pending buffer hold
                t0 = time.monotonic()
                proc.add(k, _flying_record(k), _extras(np.random.default_rng(0)))
                longest = max(longest, time.monotonic() - t0)
    finally:
        os.kill(proc.proc.pid, signal.SIGCONT)
    c = proc.counters()
    assert c["steps_dropped"] > 0 and c["steps_sent"] + c["steps_dropped"] == 3000
    assert "recorder pipe full: step dropped" in caplog.text
    # never waited on the stalled recorder: a hand-off packs one step (microseconds; a loaded machine may
    # deschedule the test for a few slices), a wait would hold until the SIGCONT above
    assert longest < 1.0, longest
    assert proc.finish("completed", 1.0, True) == 0
    assert json.loads((tmp_path / "summary.json").read_text())["steps"] == c["steps_sent"]


def test_a_recorder_that_cannot_start_says_why(tmp_path):
    proc = R.RecorderProcess(R.RecorderSettings(scenario=tmp_path / "nope.toml", horizon_steps=N,
                                                **BOUNDS),
                             block_when_full=True)
    with pytest.raises(R.RecorderError, match=r"the recorder failed to start: .*nope\.toml"):
        proc.wait_ready(60)


def test_settings_name_the_field():
    with pytest.raises(ValueError, match=r"RecorderSettings\.horizon_steps must be >= 1, got 0"):
        R.RecorderSettings(scenario=SCENARIO, horizon_steps=0, **BOUNDS)
    with pytest.raises(ValueError, match=r"RecorderSettings\.tau_max_nm must be positive, got 0.0"):
        R.RecorderSettings(scenario=SCENARIO, horizon_steps=N, **{**BOUNDS, "tau_max_nm": 0.0})
    with pytest.raises(ValueError, match=r"RecorderSettings\.omega_min_khz must lie in \[0, omega_max_khz\), got 0.09"):
        R.RecorderSettings(scenario=SCENARIO, horizon_steps=N, **{**BOUNDS, "omega_min_khz": 0.09})


@pytest.mark.parametrize("settings", [
    R.RecorderSettings(scenario=SCENARIO, horizon_steps=N, **BOUNDS),
    R.RecorderSettings(scenario=SCENARIO, horizon_steps=40, omega_min_khz=0.1 * 0.1,
                       omega_max_khz=0.3 - 0.21, tau_max_nm=1 / 7.7821, out_dir=Path("/tmp/x y"),
                       vehicle="v2", zenoh=True, metadata=(("gcs", "udpin:127.0.0.1:1"), ("mode", "sitl")),
                       blend=False, zenoh_config=Path("/etc/z.json5"), zenoh_listen="tcp/127.0.0.1:7448",
                       zenoh_connect=("tcp/127.0.0.1:1", "tcp/127.0.0.1:2"), zenoh_allow_remote=True,
                       zenoh_allow_multicast=True, verbose=2),
    R.RecorderSettings(scenario=SCENARIO, horizon_steps=N, zenoh=True, zenoh_connect=(), **BOUNDS),
])
def test_the_command_line_is_the_settings_both_ways(settings):
    """What the service passes is what the recorder process reads: every field, floats to the last bit."""
    args = R.build_parser().parse_args(["--fd", "9", *settings.to_args()])
    assert R.RecorderSettings.from_args(args) == settings


def test_a_service_whose_recorder_cannot_start_exits_1_with_the_reason():
    """The recorder's Zenoh listen port is taken: the service says so and exits 1, it does not fly unrecorded."""
    import socket
    import subprocess
    import sys

    from minmpc.sitl import free_port

    holder = socket.socket()
    holder.bind(("127.0.0.1", 0))
    holder.listen()
    try:
        port = holder.getsockname()[1]
        p = subprocess.run([sys.executable, "-m", "minmpc", "service", "--gcs", f"udpin:127.0.0.1:{free_port()}",
                            "--sim", f"udpout:127.0.0.1:{free_port()}", "--zenoh-listen", f"tcp/127.0.0.1:{port}"],
                           capture_output=True, text=True, timeout=120, stdin=subprocess.DEVNULL)
    finally:
        holder.close()
    assert p.returncode == 1
    assert f"minmpc service: the recorder failed to start: ZError: Can not create a new TCP listener bound to " \
           f"tcp/127.0.0.1:{port}" in p.stderr
