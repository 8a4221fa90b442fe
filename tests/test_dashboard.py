"""``minmpc telemetry``: the dashboard model, its rendering, and live Zenoh telemetry on loopback.

Every Zenoh session here uses the project's loopback-only configuration
(multicast and gossip scouting off, tcp/127.0.0.1 endpoints on free ports);
subprocesses are time-bounded and stopped in ``finally`` blocks.
"""

from __future__ import annotations

import io
import os
import re
import signal
import socket
import subprocess
import sys
import time

import pytest
import zenoh
from rich.console import Console

from helpers.procs import stop_all
from helpers.telemetry_pub import Publishing

from minmpc import dashboard as D
from minmpc.proto import telemetry as T
from minmpc.service.telemetry import TelemetryPublisher, load_zenoh_config, wait_for_subscribers
from minmpc.sitl import free_port

VEHICLE = "dash1"


def fields(topic: str) -> dict:
    """Topic fields with distinctive values (exact in binary where the display rounds them)."""
    if topic == "state":
        return {"pos_m": [1.0, 2.0, 3.0], "euler_rad": [0.0, 0.0, 0.1], "vel_body_mps": [0.0, 0.0, 0.0],
                "rate_body_radps": [0.0, 0.0, 0.0], "omega_khz": [0.05, 0.05, 0.05, 0.05]}
    if topic == "pilot":
        return {"roll_rad": 0.1, "pitch_rad": -0.05, "omega_khz": 0.05,
                "sticks": {"roll": 0.25, "pitch": -0.5, "thrust": 0.625}, "input_age_s": 0.0125}
    if topic == "command":
        return {"tau_nm": [0.01, 0.02, 0.03, 0.04], "mi_roll_rad": 0.1, "mi_pitch_rad": -0.1,
                "mi_omega_khz": [0.05, 0.05, 0.05, 0.05], "stale_state": False}
    if topic == "blend":
        return {"lambda": 0.8391, "d_res_m": 0.1234, "d_max_m": 0.5, "d_sat_m": 0.3}
    if topic == "solver":
        return {"prep_us": 1234.5, "feedback_us": 210.4, "total_us": 1444.9, "qp_status": "qp_failed",
                "qp_iter": 7, "failures": 2, "overruns": 3}
    if topic == "prediction":
        return {"pos_m": [[1.0, 2.0, 3.0], [1.1, 2.0, 3.0]]}
    if topic == "reference":
        return {"pos_m": [[1.0, 2.0, 2.5], [1.1, 2.0, 2.5]]}  # stage 0 is 0.5 m below the state
    if topic == "health":
        return {"armed": True, "authority": "recovering", "sim_link_lost": True,
                "rejected": {"out_of_range": 4, "other_target": 1}, "rejected_inputs": 4,
                "bad_frames": {"gcs": 6, "sim": 0}, "rejected_states": 0, "pilot_loss_events": 2,
                "sim_link_loss_events": 1, "stale_states": 9, "controller_restarts": 1, "stale_commands": 0,
                "skipped_states": 2, "pilot_timeouts": 0, "pilot_resends": 0, "takeovers": 1, "solver_failures": 2,
                "overruns": 3,
                "gcs_poll_max_ms": 0.4, "gcs_poll_cpu_max_ms": 0.3, "late_stage_max": 1}
    raise AssertionError(topic)


FENCE_STEP = 10_000
"""The step of the samples that close a warm-up (no published step is this large)."""


def payload(topic: str, step: int) -> dict:
    return T.message(topic, round(step * 0.015, 6), step, **fields(topic))


def text_of(model: D.DashboardModel, now_s: float) -> str:
    console = Console(record=True, width=120, file=io.StringIO())
    console.print(D.render(model, now_s))
    return console.export_text()


def row(text: str, label: str) -> str:
    """The first line of ``text`` in which ``label`` appears."""
    for line in text.splitlines():
        if label in line:
            return line
    raise AssertionError(f"no line with {label!r} in\n{text}")


def topic_row(text: str, topic: str) -> list[str]:
    """The cells of the topics table's row for ``topic``: [topic, received, rate, age, errors, step]."""
    for line in text.splitlines():
        cells = [c.strip() for c in line.split("│")]
        if topic in cells:
            return cells[cells.index(topic):][:6]
    raise AssertionError(f"no topics row for {topic!r} in\n{text}")


# ------------------------------------------------------------------ (a) unit


def test_render_shows_the_latest_values_with_their_formats():
    m = D.DashboardModel(VEHICLE, endpoints=["tcp/127.0.0.1:7447"])
    for topic in T.TOPICS:
        assert m.ingest(topic, T.encode(topic, payload(topic, 41)), 10.0)
    assert m.complete() and m.missing() == []
    out = text_of(m, 10.5)
    assert f"vehicle {VEHICLE}" in out and "t 0.615 s" in out and "step 41" in out
    assert re.search(r"λ\s+0\.8391\b", row(out, "λ"))
    assert re.search(r"d_res\s+0\.123 m", out) and re.search(r"d_max\s+0\.500 m", out)
    assert re.search(r"d_sat\s+0\.300 m", out)
    assert re.search(r"deviation \|p-r0\|\s+0\.500 m \(step 41\)", out)
    assert re.search(r"sticks r/p/thr\s+\+0\.250 / -0\.500 / 0\.625", out)
    assert re.search(r"prep\s+1234\.5 µs", out) and re.search(r"feedback\s+210\.4 µs", out)
    assert re.search(r"total\s+1444\.9 µs", out) and re.search(r"qp status\s+qp_failed", out)
    assert re.search(r"qp iterations\s+7\b", out) and re.search(r"failures\s+2\b", out)
    assert re.search(r"│ overruns\s+3\b", out) and re.search(r"stale state\s+no\b", out)
    assert re.search(r"armed\s+yes", out) and re.search(r"authority\s+recovering", out)
    assert re.search(r"sim link\s+LOST", out)
    assert re.search(r"rejected\s+other_target 1, out_of_range 4", out)
    assert re.search(r"bad frames gcs/sim\s+6 / 0", out)
    assert re.search(r"pilot loss events\s+2\b", out) and re.search(r"stale states\s+9\b", out)
    assert topic_row(out, "blend") == ["blend", "1", "—", "0.50 s", "0", "41"]
    assert "undecodable payloads: 0" in out


def test_rates_come_from_the_receive_times():
    m = D.DashboardModel(VEHICLE)
    for i in range(50):  # 50 samples over one second: 50 Hz
        m.ingest("state", T.encode("state", payload("state", i)), 100.0 + 0.02 * i)
    for i in range(5):  # health at 1 Hz
        m.update("health", payload("health", i), 96.0 + i)
    out = text_of(m, 100.98)
    assert topic_row(out, "state") == ["state", "50", "50.0 Hz", "0.00 s", "0", "49"]
    assert topic_row(out, "health") == ["health", "5", "1.0 Hz", "0.98 s", "0", "4"]
    assert topic_row(out, "blend")[1:3] == ["0", "—"]
    # ten seconds later the samples have left the 5 s window: no rate, only the age
    assert topic_row(text_of(m, 110.98), "state")[2:4] == ["—", "10.00 s"]
    assert "not yet seen: pilot, command, blend, solver, prediction, reference" in out


def test_rate_counter_window_and_memory():
    rc = D.RateCounter(window_s=2.0, buckets=8)
    assert rc.rate_hz(0.0) is None
    for i in range(1000):  # 100 Hz for 10 s: only the last ~2 s count, the ring does not grow
        rc.add(0.01 * i)
    assert rc.rate_hz(9.995) == pytest.approx(100.0, rel=1e-6)
    assert len(rc._count) == 8
    with pytest.raises(ValueError, match="window_s"):
        D.RateCounter(window_s=0.0)
    with pytest.raises(ValueError, match="buckets"):
        D.RateCounter(buckets=1)


def test_bad_payloads_are_counted_and_shown():
    m = D.DashboardModel(VEHICLE)
    assert m.ingest("blend", T.encode("blend", payload("blend", 3)), 1.0)
    assert not m.ingest("blend", b"{not json", 1.1)
    bad = {**payload("blend", 4), "lambda": 1.5}  # outside [0, 1]: encoded without validation
    assert not m.ingest("blend", T.encode("blend", bad, validate=False), 1.2)
    assert m.stats["blend"].errors == 2 and m.stats["blend"].received == 3
    assert m.latest["blend"]["step"] == 3  # the last valid one is still shown
    out = text_of(m, 1.3)
    assert topic_row(out, "blend")[:2] == ["blend", "3"] and topic_row(out, "blend")[4:] == ["2", "3"]
    assert "undecodable payloads: 2" in out and "lambda" in row(out, "undecodable payloads")
    with pytest.raises(ValueError, match="unknown telemetry topic"):
        m.update("bogus", {}, 1.0)


def test_deviation_pairs_state_and_reference_of_the_same_step():
    m = D.DashboardModel(VEHICLE)
    m.update("state", payload("state", 5), 1.0)
    assert m.deviation_m is None
    m.update("reference", payload("reference", 5), 1.0)
    assert m.deviation_m == pytest.approx(0.5) and m.deviation_step == 5
    far = {**payload("state", 6), "pos_m": [1.0, 2.0, 4.5]}
    m.update("state", far, 1.1)  # step 6 has no reference yet: step 5's value stays
    assert m.deviation_step == 5
    m.update("reference", payload("reference", 6), 1.1)
    assert m.deviation_m == pytest.approx(2.0) and m.deviation_step == 6 and m.max_deviation_m == pytest.approx(2.0)
    m.update("state", payload("state", 7), 1.2)
    m.update("reference", payload("reference", 7), 1.2)
    assert m.deviation_m == pytest.approx(0.5) and m.max_deviation_m == pytest.approx(2.0)


class _FakeSample:
    def __init__(self, key: str, data: bytes):
        self.key_expr = key
        self.payload = zenoh.ZBytes(data)


class _FakeSession:
    def __init__(self):
        self.callback = None
        self.undeclared = False

    def declare_subscriber(self, key, callback):
        assert key == T.telemetry_wildcard(VEHICLE)
        self.callback = callback
        return self

    def undeclare(self):
        self.undeclared = True


def test_feed_counts_every_sample_and_decodes_the_newest():
    clock = iter([1.0 + 0.25 * i for i in range(20)]).__next__  # receive times, s
    session = _FakeSession()
    feed = D.TelemetryFeed(session, VEHICLE, max_queue=4, clock=clock)
    key = T.telemetry_key(VEHICLE, "blend")
    session.callback(_FakeSample(key, b"{broken"))  # superseded before decoding: counted, not decoded
    for step in (1, 2):
        session.callback(_FakeSample(key, T.encode("blend", payload("blend", step))))
    session.callback(_FakeSample(f"minmpc/{VEHICLE}/telemetry/bogus", b"{}"))
    m = D.DashboardModel(VEHICLE)
    assert feed.drain(m) == 4
    st = m.stats["blend"]
    assert (st.received, st.errors, st.last_rx_s, m.latest["blend"]["step"]) == (3, 0, 1.5, 2)
    assert m.stats[D.UNKNOWN_TOPIC].errors == 1 and m.queue_overflows == 0
    for _ in range(2):  # 6 samples into a queue of 4: the 2 oldest are dropped and counted
        session.callback(_FakeSample(key, T.encode("blend", payload("blend", 9))))
    for k in range(4):
        session.callback(_FakeSample(key, T.encode("blend", payload("blend", 10 + k))))
    assert feed.drain(m) == 4 and m.queue_overflows == 2 and m.latest["blend"]["step"] == 13
    out = text_of(m, 4.0)
    assert "queue overflows: 2" in out and topic_row(out, D.UNKNOWN_TOPIC)[4] == "1"
    feed.close()
    feed.close()
    assert session.undeclared


def test_argument_errors_exit_2(capsys):
    assert D.main(["--vehicle", "a/b", "--once"]) == 2
    assert "vehicle id 'a/b'" in capsys.readouterr().err
    assert D.main(["--connect", "tcp/192.168.1.20:7447", "--once"]) == 2
    assert "non-loopback" in capsys.readouterr().err
    assert D.main(["--refresh-hz", "0", "--once"]) == 2
    assert "--refresh-hz" in capsys.readouterr().err
    with pytest.raises(SystemExit) as ei:
        D.main(["--help"])
    assert ei.value.code == 0
    assert "--refresh-hz" in capsys.readouterr().out


# ------------------------------------------------------ (b) loopback Zenoh


def _publisher() -> tuple[TelemetryPublisher, str]:
    port = free_port(socket.SOCK_STREAM)
    pub = TelemetryPublisher(load_zenoh_config(None, f"tcp/127.0.0.1:{port}", []), VEHICLE, validate=True)
    return pub, f"tcp/127.0.0.1:{port}"




def test_feed_over_loopback_shows_the_latest_published_values():
    pub, endpoint = _publisher()
    try:
        with zenoh.open(load_zenoh_config(None, [], [endpoint])) as session:
            feed = D.TelemetryFeed(session, VEHICLE)
            try:
                assert wait_for_subscribers(pub, timeout_s=10.0), "the dashboard's subscriber never matched"
                # matching can precede the route's last hop: warm up with step 0 until every topic is through
                warm = D.DashboardModel(VEHICLE)
                deadline = time.monotonic() + 10.0
                while not warm.complete() and time.monotonic() < deadline:
                    for t in T.TOPICS:
                        pub.publish(t, payload(t, 0))
                    time.sleep(0.05)
                    feed.drain(warm)
                assert warm.complete(), f"warm-up: nothing on {warm.missing()}"
                # a fence: Zenoh delivers one publisher's samples of a key in order, so once the fence is
                # the latest of every topic no warm-up sample is still on its way to the next model
                deadline = time.monotonic() + 10.0
                for t in T.TOPICS:
                    assert pub.publish(t, payload(t, FENCE_STEP))
                while time.monotonic() < deadline and not all(
                        warm.latest.get(t, {}).get("step") == FENCE_STEP for t in T.TOPICS):
                    time.sleep(0.02)
                    feed.drain(warm)
                assert {t: warm.latest[t]["step"] for t in T.TOPICS} == dict.fromkeys(T.TOPICS, FENCE_STEP)
                n = 30
                for k in range(1, n + 1):
                    for t in T.TOPICS:
                        assert pub.publish(t, payload(t, k))
                    time.sleep(0.01)  # like a controller, one step at a time
                m = D.DashboardModel(VEHICLE, endpoints=[endpoint])
                deadline = time.monotonic() + 10.0
                while time.monotonic() < deadline:
                    feed.drain(m)
                    if all(m.latest.get(t, {}).get("step") == n for t in T.TOPICS):
                        break
                    time.sleep(0.05)
                assert {t: m.latest.get(t, {}).get("step") for t in T.TOPICS} == dict.fromkeys(T.TOPICS, n)
                assert {t: m.stats[t].received for t in T.TOPICS} == dict.fromkeys(T.TOPICS, n)
                assert m.total_errors() == 0
                out = text_of(m, time.monotonic())
                assert re.search(r"λ\s+0\.8391", out) and re.search(r"total\s+1444\.9 µs", out)
                assert re.search(r"deviation \|p-r0\|\s+0\.500 m \(step 30\)", out)
                rate = float(topic_row(out, "state")[2].split()[0])
                assert 20.0 < rate < 200.0  # ~70 Hz as published; loose: scheduling on a busy machine
            finally:
                feed.close()
    finally:
        pub.close()


def plain_env() -> dict[str, str]:
    """This environment for a child that must see a non-terminal stdout 120 columns wide."""
    env = {k: v for k, v in os.environ.items() if k not in ("FORCE_COLOR", "TTY_COMPATIBLE", "TTY_INTERACTIVE")}
    return {**env, "COLUMNS": "120"}


def test_main_once_in_process(capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "120")
    for var in ("FORCE_COLOR", "TTY_COMPATIBLE", "TTY_INTERACTIVE"):
        monkeypatch.delenv(var, raising=False)
    pub, endpoint = _publisher()
    try:
        with Publishing(pub, payload, T.TOPICS):
            rc = D.main(["--once", "--connect", endpoint, "--vehicle", VEHICLE, "--timeout-s", "15"])
        out, err = capsys.readouterr()
        assert rc == 0, err
        assert re.search(r"λ\s+0\.8391", out) and re.search(r"authority\s+recovering", out)
        assert "\x1b[" not in out  # not a terminal: plain text
    finally:
        pub.close()


def test_main_once_partial_and_nothing(capsys):
    pub, endpoint = _publisher()
    try:
        with Publishing(pub, payload, ("blend", "health")):
            rc = D.main(["--once", "--connect", endpoint, "--vehicle", VEHICLE, "--timeout-s", "2"])
        out, err = capsys.readouterr()
        assert rc == 1
        assert "0.8391" in out and "missing: state, pilot, command, solver, prediction, reference" in err
    finally:
        pub.close()
    silent = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    t0 = time.monotonic()
    assert D.main(["--once", "--connect", silent, "--vehicle", VEHICLE, "--timeout-s", "0.5"]) == 1
    assert time.monotonic() - t0 < 10.0
    out, err = capsys.readouterr()
    assert out == "" and f"no telemetry on minmpc/{VEHICLE}/telemetry/** via {silent} within 0.5 s" in err


def test_cli_subprocess_once():
    pub, endpoint = _publisher()
    proc = None
    try:
        with Publishing(pub, payload, T.TOPICS):
            env = plain_env()
            proc = subprocess.Popen([sys.executable, "-m", "minmpc", "telemetry", "--once", "--connect", endpoint,
                                     "--vehicle", VEHICLE], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                    text=True, env=env)
            out, err = proc.communicate(timeout=60)
        assert proc.returncode == 0, err
        assert re.search(r"λ\s+0\.8391", out) and re.search(r"prep\s+1234\.5 µs", out)
        assert re.search(r"sim link\s+LOST", out) and re.search(r"rejected\s+other_target 1, out_of_range 4", out)
        cells = topic_row(out, "reference")
        assert cells[0] == "reference" and int(cells[1]) >= 1 and cells[4] == "0"
    finally:
        if proc is not None:
            stop_all([proc])
        pub.close()


def test_live_mode_stops_on_sigint(tmp_path):
    """The live display (forced terminal) refreshes until SIGINT, then exits 0 with the session closed."""
    pub, endpoint = _publisher()
    proc = None
    try:
        with Publishing(pub, payload, T.TOPICS):
            env = {**plain_env(), "LINES": "60", "TTY_COMPATIBLE": "1", "TTY_INTERACTIVE": "1"}
            out_path = tmp_path / "live.out"
            with open(out_path, "w") as out_f:
                proc = subprocess.Popen([sys.executable, "-m", "minmpc", "telemetry", "--connect", endpoint,
                                         "--vehicle", VEHICLE, "--refresh-hz", "10"], stdout=out_f,
                                        stderr=subprocess.PIPE, text=True, env=env)
                deadline = time.monotonic() + 30.0
                while time.monotonic() < deadline and "0.8391" not in out_path.read_text(errors="replace"):
                    assert proc.poll() is None, proc.stderr.read()
                    time.sleep(0.1)
                proc.send_signal(signal.SIGINT)
                _, err = proc.communicate(timeout=15)
        assert proc.returncode == 0, err
        assert "0.8391" in out_path.read_text(errors="replace")
    finally:
        if proc is not None and proc.poll() is None:
            proc.kill()
            proc.wait(timeout=5)
        pub.close()


def test_empty_model_renders_placeholders():
    out = text_of(D.DashboardModel(VEHICLE), 0.0)
    assert "waiting for telemetry" in out and re.search(r"λ\s+—", out) and re.search(r"health\s+—", out)
    assert topic_row(out, "state") == ["state", "0", "—", "—", "0", "—"]
    assert D.UNKNOWN_TOPIC not in out and "not yet seen" not in out
