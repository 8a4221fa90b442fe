"""Zenoh telemetry: payload schema, keys, config loader, and a real subscriber in another process.

Network use is loopback only: every Zenoh config here disables multicast
scouting and gossip and uses tcp/127.0.0.1 endpoints on ports picked free by
the OS; subprocesses are time-bounded and killed in ``finally`` blocks.
"""

from __future__ import annotations

import json
import math
import re
import socket
import statistics
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import jsonschema
import numpy as np
import pytest
import zenoh

from minmpc.proto import telemetry as T
from minmpc.service import telemetry as S
from minmpc.service.telemetry import TelemetryPublisher, load_zenoh_config

VEHICLE = "test1"
N_PER_TOPIC = 50


def free_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    try:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
    finally:
        s.close()


def local_config(port: int) -> zenoh.Config:
    return load_zenoh_config(None, f"tcp/127.0.0.1:{port}", [])


def sample_payload(topic: str, k: int) -> dict:
    """A valid payload (without schema/version) for step k; floats chosen so they round-trip exactly."""
    t = round(k * 0.015, 6)
    a = 0.1 * k + 0.25
    if topic == "state":
        f = {"pos_m": [a, -a, 1.0 + a], "euler_rad": [0.01 * k, -0.02, 0.3], "vel_body_mps": [0.5, 0.0, -0.125],
             "rate_body_radps": [0.0, 0.1, -0.1], "omega_khz": [1.1, 1.2, 1.3, 1.4 + k]}
    elif topic == "pilot":
        f = {"roll_rad": 0.05, "pitch_rad": -0.05 * k, "omega_khz": 1.25,
             "sticks": {"roll": 0.5, "pitch": -1.0, "thrust": 0.75}, "input_age_s": 0.02 * k}
    elif topic == "command":
        f = {"tau_nm": [0.01, 0.02, 0.03, 0.04 * k], "mi_roll_rad": 0.1, "mi_pitch_rad": -0.1,
             "mi_omega_khz": [1.0, 1.0, 1.0, 1.0], "stale_state": k % 7 == 0}
    elif topic == "blend":
        f = {"lambda": (k % 11) / 10.0, "d_res_m": 0.5 * k, "d_max_m": 2.0, "d_sat_m": 1.5}
    elif topic == "solver":
        f = {"prep_us": 1200 + k, "feedback_us": 300.5, "total_us": 1500.5 + k,
             "qp_status": T.QP_STATUSES[k % 4], "qp_iter": k % 9, "failures": k // 10, "overruns": k // 20}
    elif topic == "prediction":
        f = {"pos_m": [[a + i, 0.5 * i, 1.0] for i in range(51)]}
    elif topic == "reference":
        f = {"pos_m": [[a, 0.25 * i, 2.0] for i in range(51)]}
    elif topic == "health":
        f = {"armed": k % 2 == 0, "authority": ("pilot", "recovering", "automatic")[k % 3],
             "sim_link_lost": k % 5 == 0, "rejected": {"out_of_range": k, "other_target": 1},
             "rejected_inputs": k, "bad_frames": {"gcs": 2, "sim": k // 3}, "rejected_states": 0,
             "pilot_loss_events": k // 4, "sim_link_loss_events": k // 6, "stale_states": 3 * k,
             "controller_restarts": k // 6, "stale_commands": 1, "skipped_states": k // 5,
             "pilot_timeouts": 0, "pilot_resends": k // 7, "takeovers": k // 9, "solver_failures": k // 10,
             "overruns": k // 20, "gcs_poll_max_ms": 0.05 * k, "gcs_poll_cpu_max_ms": 0.04 * k,
             "late_stage_max": k // 20}
    else:  # pragma: no cover
        raise AssertionError(topic)
    return {"t_s": t, "step": k, **f}


def full(topic: str, payload: dict) -> dict:
    return {"schema": f"minmpc.telemetry.{topic}", "version": 1, **payload}


# ----------------------------------------------------------------- (a) schema


def test_schema_file_is_valid_2020_12_with_one_definition_per_topic():
    schema = T.load_schema()
    assert schema["$schema"] == "https://json-schema.org/draft/2020-12/schema"
    jsonschema.Draft202012Validator.check_schema(schema)
    assert set(T.TOPICS) <= set(schema["$defs"])
    assert [b["$ref"] for b in schema["oneOf"]] == [f"#/$defs/{t}" for t in T.TOPICS]
    # the top-level oneOf picks exactly one branch by the "schema" constant
    v = jsonschema.Draft202012Validator(schema)
    for t in T.TOPICS:
        v.validate(full(t, sample_payload(t, 3)))


@pytest.mark.parametrize("topic", T.TOPICS)
def test_round_trip(topic):
    p = sample_payload(topic, 12)
    data = T.encode(topic, p)
    assert isinstance(data, bytes)
    assert b" " not in data.replace(b'"ok"', b"")  # compact separators
    assert T.decode(topic, data) == full(topic, p)
    # the hot path encodes the same bytes without validating
    assert T.encode(topic, p, validate=False) == data
    # a payload that already carries schema/version is taken as is
    assert T.encode(topic, full(topic, p)) == data
    assert T.decode(topic, data.decode()) == full(topic, p)
    assert T.decode(topic, zenoh.ZBytes(data)) == full(topic, p)


def test_encode_accepts_numpy():
    p = sample_payload("state", 1)
    p["pos_m"] = np.array([1.0, 2.0, 3.0])
    p["omega_khz"] = np.array([1.0, 1.5, 2.0, 2.5], dtype=np.float32)
    p["step"] = np.int64(1)
    msg = T.decode("state", T.encode("state", p))
    assert msg["pos_m"] == [1.0, 2.0, 3.0] and msg["omega_khz"] == [1.0, 1.5, 2.0, 2.5] and msg["step"] == 1


def test_keys_and_helpers():
    assert T.telemetry_key("quad1", "state") == "minmpc/quad1/telemetry/state"
    assert T.config_key("quad1") == "minmpc/quad1/config"
    assert T.alive_key("quad1") == "minmpc/quad1/alive"
    assert T.telemetry_wildcard("quad1") == "minmpc/quad1/telemetry/**"
    assert T.parse_telemetry_key("minmpc/quad1/telemetry/blend") == ("quad1", "blend")
    assert T.schema_name("solver") == "minmpc.telemetry.solver"
    for t in T.TOPICS:
        zenoh.KeyExpr(T.telemetry_key("quad-1_x.y", t))  # valid Zenoh key expressions
    m = T.message("blend", 0.03, 2, **{"lambda": 1.0, "d_res_m": 0.0, "d_max_m": 1.0, "d_sat_m": 0.5})
    assert T.decode("blend", T.encode("blend", m)) == m


@pytest.mark.parametrize(("topic", "mutate", "field"), [
    ("state", lambda m: m.pop("omega_khz"), "omega_khz"),
    ("state", lambda m: m.__setitem__("pos_m", [1.0, 2.0]), r"pos_m"),
    ("state", lambda m: m.__setitem__("extra_m", 1.0), "extra_m"),
    ("state", lambda m: m.__setitem__("t_s", -1.0), "t_s"),
    ("state", lambda m: m.__setitem__("step", 1.5), "step"),
    ("pilot", lambda m: m["sticks"].pop("thrust"), r"sticks\.thrust"),
    ("pilot", lambda m: m["sticks"].__setitem__("roll", 1.5), r"sticks\.roll"),
    ("pilot", lambda m: m.__setitem__("input_age_s", -0.1), "input_age_s"),
    ("command", lambda m: m.__setitem__("stale_state", 1), "stale_state"),
    ("command", lambda m: m.__setitem__("mi_omega_khz", [1.0, 1.0, 1.0]), "mi_omega_khz"),
    ("blend", lambda m: m.__setitem__("lambda", 1.5), "lambda"),
    ("solver", lambda m: m.__setitem__("qp_status", "exploded"), "qp_status"),
    ("solver", lambda m: m.__setitem__("qp_iter", -1), "qp_iter"),
    ("prediction", lambda m: m["pos_m"][2].pop(), r"pos_m\[2\]"),
    ("reference", lambda m: m.__setitem__("pos_m", []), "pos_m"),
])
def test_rejections_name_the_field(topic, mutate, field):
    p = sample_payload(topic, 5)
    mutate(p)
    with pytest.raises(T.TelemetrySchemaError, match=field) as ei:
        T.encode(topic, p)
    assert ei.value.topic == topic
    # decode always validates, even bytes that were encoded without validation
    data = T.encode(topic, p, validate=False)
    with pytest.raises(T.TelemetrySchemaError, match=field):
        T.decode(topic, data)


def test_rejections_schema_version_topic_and_non_finite():
    p = sample_payload("blend", 1)
    with pytest.raises(T.TelemetrySchemaError, match="version"):
        T.encode("blend", {**full("blend", p), "version": 2})
    state = T.encode("state", sample_payload("state", 1))
    with pytest.raises(T.TelemetrySchemaError, match="schema"):
        T.decode("blend", state)  # the payload names another topic
    with pytest.raises(ValueError, match="unknown telemetry topic 'bogus'"):
        T.encode("bogus", p)
    bad = sample_payload("state", 1)
    bad["pos_m"] = [0.0, math.nan, 1.0]
    for validate in (True, False):  # JSON has no NaN: rejected even on the hot path
        with pytest.raises(T.TelemetrySchemaError, match=r"pos_m\[1\]"):
            T.encode("state", bad, validate=validate)
    text = T.encode("blend", p).decode().replace('"d_max_m":2.0', '"d_max_m":Infinity')
    with pytest.raises(T.TelemetrySchemaError, match="Infinity"):
        T.decode("blend", text.encode())
    with pytest.raises(T.TelemetrySchemaError, match="not valid JSON"):
        T.decode("blend", b"{not json")
    with pytest.raises(T.TelemetrySchemaError, match="not JSON serializable"):
        T.encode("blend", {**p, "d_res_m": object()}, validate=False)


# ------------------------------------------------------------- (b) vehicle id


@pytest.mark.parametrize("bad", ["", "   ", "a/b", "quad*", "$x", "q?1", "q#1", "@admin", None, 3])
def test_vehicle_id_is_one_key_chunk(bad):
    with pytest.raises(ValueError, match="vehicle id"):
        T.telemetry_key(bad, "state")
    with pytest.raises(ValueError, match="vehicle id"):
        T.config_key(bad)
    with pytest.raises(ValueError, match="vehicle id"):
        T.alive_key(bad)


def test_vehicle_error_names_the_id():
    with pytest.raises(ValueError, match=r"'quad/1'.*'/'"):
        T.validate_vehicle("quad/1")
    with pytest.raises(ValueError, match="unknown telemetry topic"):
        T.telemetry_key("quad1", "nope")
    with pytest.raises(ValueError, match="not a minmpc telemetry key"):
        T.parse_telemetry_key("minmpc/quad1/config")


# ------------------------------------------------------------ (c) config loader


def test_default_config_is_loopback_peer_without_multicast():
    cfg = load_zenoh_config()
    assert json.loads(cfg.get_json("mode")) == "peer"
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert json.loads(cfg.get_json("scouting/gossip/enabled")) is False
    assert json.loads(cfg.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(cfg.get_json("connect/endpoints")) == []
    cfg = load_zenoh_config(None, "tcp/127.0.0.1:7999", ["tcp/127.0.0.1:7998"])
    assert json.loads(cfg.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7999"]
    assert json.loads(cfg.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7998"]


def _write(tmp_path: Path, name: str, body: dict | str) -> Path:
    p = tmp_path / name
    p.write_text(body if isinstance(body, str) else json.dumps(body))
    return p


LOCAL = {"mode": "peer", "listen": {"endpoints": ["tcp/127.0.0.1:7450"]}, "connect": {"endpoints": []},
         "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}}}


def test_config_loader_refuses_multicast(tmp_path):
    on = _write(tmp_path, "on.json5", {**LOCAL, "scouting": {"multicast": {"enabled": True}}})
    with pytest.raises(ValueError, match="multicast scouting"):
        load_zenoh_config(on)
    unset = _write(tmp_path, "unset.json5", {k: v for k, v in LOCAL.items() if k != "scouting"})
    with pytest.raises(ValueError, match=r"multicast.*default"):
        load_zenoh_config(unset)
    cfg = load_zenoh_config(on, allow_multicast=True)  # only builds a Config: nothing is opened
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is True


@pytest.mark.parametrize("endpoint", ["tcp/192.168.1.10:7447", "tcp/[::]:7447", "udp/10.0.0.1:7447",
                                      "tls/example.com:7447", "tcp/[fe80::1%eth0]:7447", "serial//dev/ttyUSB0"])
def test_config_loader_refuses_remote_endpoints(tmp_path, endpoint):
    with pytest.raises(ValueError, match=r"non-loopback listen endpoint\(s\) " + re.escape(endpoint)):
        load_zenoh_config(None, listen=endpoint)
    with pytest.raises(ValueError, match="non-loopback connect endpoint"):
        load_zenoh_config(None, connect=["tcp/127.0.0.1:7447", endpoint])
    f = _write(tmp_path, "remote.json5", {**LOCAL, "connect": {"endpoints": [endpoint]}})
    with pytest.raises(ValueError, match="connect/endpoints"):
        load_zenoh_config(f)
    cfg = load_zenoh_config(None, connect=[endpoint], allow_remote=True)
    assert json.loads(cfg.get_json("connect/endpoints")) == [endpoint]


def test_config_loader_endpoint_details(tmp_path):
    assert S.is_loopback_endpoint("tcp/127.0.0.1:7447")
    assert S.is_loopback_endpoint("tcp/127.3.2.1:7447")
    assert S.is_loopback_endpoint("tcp/[::1]:7447")
    assert S.is_loopback_endpoint("tcp/localhost:7447")
    assert S.is_loopback_endpoint("tls/127.0.0.1:7447#root_ca_certificate=/x.pem")
    assert S.is_loopback_endpoint("unixsock-stream//tmp/minmpc.sock")
    assert not S.is_loopback_endpoint("tcp/[::]:0")
    assert not S.is_loopback_endpoint("127.0.0.1:7447")
    # no listen section: Zenoh's default (wildcard) listen endpoint is refused
    nolisten = _write(tmp_path, "nolisten.json5", {k: v for k, v in LOCAL.items() if k != "listen"})
    with pytest.raises(ValueError, match="non-loopback listen"):
        load_zenoh_config(nolisten)
    assert json.loads(load_zenoh_config(nolisten, "tcp/127.0.0.1:7451").get_json("listen/endpoints")) == [
        "tcp/127.0.0.1:7451"]
    permode = _write(tmp_path, "permode.json5", {**LOCAL, "listen": {"endpoints": {
        "peer": ["tcp/127.0.0.1:7452"], "router": ["tcp/10.1.1.1:7447"]}}})
    with pytest.raises(ValueError, match="10.1.1.1"):
        load_zenoh_config(permode)
    with pytest.raises(ValueError, match="not a Zenoh endpoint"):
        load_zenoh_config(None, "7447")
    with pytest.raises(FileNotFoundError):
        load_zenoh_config(tmp_path / "missing.json5")


def test_cli_arguments():
    import argparse

    p = argparse.ArgumentParser()
    S.add_zenoh_arguments(p)
    args = p.parse_args(["--zenoh-listen", "tcp/127.0.0.1:7460", "--zenoh-connect", "tcp/127.0.0.1:7461"])
    cfg = S.zenoh_config_from_args(args)
    assert json.loads(cfg.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7460"]
    assert json.loads(cfg.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7461"]
    with pytest.raises(ValueError, match="non-loopback"):
        S.zenoh_config_from_args(p.parse_args(["--zenoh-connect", "tcp/192.168.0.2:7447"]))


# ------------------------------------------------- (d) independent subscriber

SUBSCRIBER = textwrap.dedent(r'''
    import json, os, sys, threading, time
    import zenoh

    port, vehicle, out_path, slow_s = int(sys.argv[1]), sys.argv[2], sys.argv[3], float(sys.argv[4])
    watchdog = threading.Timer(30.0, lambda: os._exit(3))  # hard bound on the helper's life
    watchdog.daemon = True
    watchdog.start()

    lock = threading.Lock()
    stopping = threading.Event()
    out = open(out_path, "a", encoding="utf-8")

    def emit(**rec):
        with lock:
            out.write(json.dumps(rec) + "\n")
            out.flush()

    conf = {"mode": "peer", "listen": {"endpoints": []},
            "connect": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
            "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}}}
    session = zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))

    def on_sample(s):
        emit(ev="sample", key=str(s.key_expr), payload=s.payload.to_string(), encoding=str(s.encoding))
        if slow_s:
            stopping.wait(slow_s)  # a slow consumer, until asked to quit

    def on_alive(s):
        emit(ev="alive", kind="PUT" if s.kind == zenoh.SampleKind.PUT else "DELETE", key=str(s.key_expr))

    sub = session.declare_subscriber(f"minmpc/{vehicle}/telemetry/**", on_sample)
    live = session.liveliness().declare_subscriber(f"minmpc/{vehicle}/alive", on_alive, history=True)
    emit(ev="ready", zid=str(session.zid()))
    for line in sys.stdin:
        cmd = line.strip()
        if cmd == "alive?":
            keys = [str(r.ok.key_expr) for r in session.liveliness().get(f"minmpc/{vehicle}/alive", timeout=2.0)
                    if r.ok is not None]
            emit(ev="alive_get", keys=keys)
        elif cmd == "config?":
            for r in session.get(f"minmpc/{vehicle}/config", timeout=5.0):
                if r.ok is not None:
                    emit(ev="config", key=str(r.ok.key_expr), payload=r.ok.payload.to_string(),
                         encoding=str(r.ok.encoding))
                else:
                    emit(ev="config_err", payload=r.err.payload.to_string())
            emit(ev="config_done")
        elif cmd == "quit":
            break
    stopping.set()
    sub.undeclare()
    live.undeclare()
    session.close()
    emit(ev="bye")
''')


class Subscriber:
    """The helper script in a subprocess; records are read back from its JSON-lines file."""

    def __init__(self, tmp_path: Path, port: int, slow_s: float = 0.0):
        script = tmp_path / "zsub.py"
        script.write_text(SUBSCRIBER)
        self.out = tmp_path / f"zsub-{port}.jsonl"
        self.out.touch()
        self.stderr = open(tmp_path / f"zsub-{port}.err", "w+")
        self.proc = subprocess.Popen([sys.executable, str(script), str(port), VEHICLE, str(self.out), str(slow_s)],
                                     stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=self.stderr,
                                     text=True)

    def records(self) -> list[dict]:
        lines = self.out.read_text(encoding="utf-8").splitlines()
        return [json.loads(x) for x in lines if x.endswith("}")]

    def wait(self, pred, timeout_s: float = 10.0, what: str = "records") -> list[dict]:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            recs = self.records()
            if pred(recs):
                return recs
            if self.proc.poll() is not None:
                break
            time.sleep(0.02)
        self.stderr.flush()
        self.stderr.seek(0)
        raise AssertionError(f"timed out waiting for {what}; helper rc={self.proc.poll()}, "
                             f"stderr={self.stderr.read()[-2000:]!r}, last records={self.records()[-3:]!r}")

    def send(self, cmd: str) -> None:
        self.proc.stdin.write(cmd + "\n")
        self.proc.stdin.flush()

    def stop(self) -> None:
        try:
            if self.proc.poll() is None:
                try:
                    self.send("quit")
                    self.proc.stdin.close()
                except OSError:
                    pass
                try:
                    self.proc.wait(timeout=5)
                except subprocess.TimeoutExpired:
                    pass
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
                self.proc.wait(timeout=5)
            self.stderr.close()


def _events(recs: list[dict], ev: str) -> list[dict]:
    return [r for r in recs if r["ev"] == ev]


def test_end_to_end_with_subscriber_in_another_process(tmp_path):
    port = free_port()
    params = {"MI_DEADLINE_MS": 15.0, "horizon_steps": 50, "deadline_s": math.inf, "names": ("a", "b")}
    sub = None
    pub = TelemetryPublisher(local_config(port), VEHICLE, config_provider=lambda: params, validate=True)
    try:
        sub = Subscriber(tmp_path, port)
        sub.wait(lambda r: _events(r, "ready"), what="the subscriber to start")
        assert S.wait_for_subscribers(pub, timeout_s=10.0), "the subscriber never matched the publishers"
        sub.wait(lambda r: any(e["kind"] == "PUT" for e in _events(r, "alive")), what="the liveliness token")

        sent = {t: [] for t in T.TOPICS}
        for k in range(N_PER_TOPIC):
            for t in T.TOPICS:
                p = sample_payload(t, k)
                assert pub.publish(t, p)
                sent[t].append(full(t, p))
            # a controller publishes once per step, not in a burst: the next step's samples once the drain
            # thread has put this step's (with validate=True ~0.26 ms a message; a loaded core takes longer,
            # and a queue that overflowed would drop by design, which is test_full_queue_drops_...)
            deadline = time.monotonic() + 30.0
            while pub.stats()["queued"] and time.monotonic() < deadline:
                time.sleep(0.001)
        total = N_PER_TOPIC * len(T.TOPICS)
        recs = sub.wait(lambda r: len(_events(r, "sample")) >= total, what=f"{total} samples")

        got = {t: [] for t in T.TOPICS}
        for r in _events(recs, "sample"):
            vehicle, topic = T.parse_telemetry_key(r["key"])
            assert vehicle == VEHICLE
            assert r["encoding"] == f"application/json;minmpc.telemetry.{topic}"
            got[topic].append(T.decode(topic, r["payload"].encode()))
        for t in T.TOPICS:
            assert got[t] == sent[t], t  # all of them, in order, with the same content
        st = pub.stats()
        assert st["published"] == dict.fromkeys(T.TOPICS, N_PER_TOPIC)
        assert st["dropped"] == dict.fromkeys(T.TOPICS, 0) and st["errors"] == dict.fromkeys(T.TOPICS, 0)

        sub.send("config?")
        recs = sub.wait(lambda r: _events(r, "config_done"), what="the config reply")
        (reply,) = _events(recs, "config")
        assert reply["key"] == f"minmpc/{VEHICLE}/config"
        assert reply["encoding"] == "application/json"
        assert json.loads(reply["payload"]) == {"MI_DEADLINE_MS": 15.0, "horizon_steps": 50,
                                                "deadline_s": "inf", "names": ["a", "b"]}

        sub.send("alive?")
        recs = sub.wait(lambda r: _events(r, "alive_get"), what="the liveliness query")
        assert _events(recs, "alive_get")[-1]["keys"] == [f"minmpc/{VEHICLE}/alive"]

        pub.close()
        pub.close()  # idempotent
        assert not pub.publish("state", sample_payload("state", 99))  # after close: dropped, counted
        assert pub.stats()["dropped"]["state"] == 1

        sub.wait(lambda r: any(e["kind"] == "DELETE" for e in _events(r, "alive")), what="the token to vanish")
        n_before = len(_events(sub.records(), "alive_get"))
        sub.send("alive?")
        recs = sub.wait(lambda r: len(_events(r, "alive_get")) > n_before, what="the second liveliness query")
        assert _events(recs, "alive_get")[-1]["keys"] == []
    finally:
        pub.close()
        if sub is not None:
            sub.stop()


def test_config_query_from_second_session_and_provider_errors():
    port = free_port()
    calls = []

    def provider():
        calls.append(1)
        if len(calls) == 2:
            raise RuntimeError("parameter table locked")
        return {"MI_MAX_TILT": 30.0, "count": len(calls)}

    with TelemetryPublisher(local_config(port), VEHICLE, config_provider=provider) as pub:
        cfg = zenoh.Config.from_json5(json.dumps({
            "mode": "peer", "listen": {"endpoints": []}, "connect": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
            "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}}}))
        with zenoh.open(cfg) as other:
            deadline = time.monotonic() + 10.0
            replies = []
            while time.monotonic() < deadline and not replies:
                replies = [r for r in other.get(T.config_key(VEHICLE), timeout=2.0)]
                if not replies:
                    time.sleep(0.05)
            assert len(replies) == 1 and replies[0].ok is not None
            assert json.loads(replies[0].ok.payload.to_string()) == {"MI_MAX_TILT": 30.0, "count": 1}
            (err,) = list(other.get(T.config_key(VEHICLE), timeout=2.0))
            assert err.err is not None and "parameter table locked" in err.err.payload.to_string()
            assert [str(r.ok.key_expr) for r in other.liveliness().get(T.alive_key(VEHICLE), timeout=2.0)] == [
                T.alive_key(VEHICLE)]
            pub.close()
            deadline = time.monotonic() + 5.0
            keys = ["?"]
            while time.monotonic() < deadline and keys:
                keys = [str(r.ok.key_expr) for r in other.liveliness().get(T.alive_key(VEHICLE), timeout=0.5)
                        if r.ok is not None]
            assert keys == []


# ---------------------------------------------------------- (e) non-blocking


def test_publish_cost_without_subscriber():
    port = free_port()
    with TelemetryPublisher(local_config(port), VEHICLE) as pub:
        payloads = [sample_payload("state", k) for k in range(1000)]
        times = []
        for p in payloads:
            t0 = time.perf_counter_ns()
            pub.publish("state", p)
            times.append(time.perf_counter_ns() - t0)
        med_us = statistics.median(times) / 1e3
        p99_us = sorted(times)[989] / 1e3
        # the cost is a figure to read (speed is measured by benchmarks, not asserted in a unit test); that
        # publish() never waits for the network is test_full_queue_drops_oldest_and_counts
        print(f"\npublish() without subscriber: median {med_us:.1f} us, p99 {p99_us:.1f} us, "
              f"max {max(times) / 1e3:.1f} us over 1000 calls")
    st = pub.stats()
    assert st["published"]["state"] + st["dropped"]["state"] == 1000
    assert st["errors"]["state"] == 0 and st["queued"] == 0


STUCK_PUT_S = 60.0
"""How long a stuck put waits for its release at most, s (the tests release it themselves)."""


def _stuck_publisher(monkeypatch, queue_size: int = 8):
    """A publisher whose drain thread blocks in put until ``release`` is set; ``put_steps`` records
    (topic, step) of every put, ``entered`` is set by the first."""
    pub = TelemetryPublisher(local_config(free_port()), VEHICLE, queue_size=queue_size)
    entered, release = threading.Event(), threading.Event()
    put_steps: list[tuple[str, int]] = []

    def slow_put(topic, data):
        put_steps.append((topic, json.loads(data)["step"]))
        entered.set()
        release.wait(STUCK_PUT_S)

    monkeypatch.setattr(pub, "_put", slow_put)
    return pub, put_steps, entered, release


def test_full_queue_drops_oldest_and_counts(monkeypatch):
    pub, put_steps, entered, release = _stuck_publisher(monkeypatch)
    try:
        assert pub.publish("blend", sample_payload("blend", 0))
        assert entered.wait(5.0)  # the drain thread is now stuck in put with message 0
        results = []

        def publish_all() -> None:
            for k in range(1, 21):
                topic = "solver" if k <= 4 else "blend"
                results.append(pub.publish(topic, sample_payload(topic, k)))

        # publish() never waits for the network: all 20 return while the put is still stuck (a publish that
        # waited for it would still be waiting when the join gives up, long before the put is released)
        publisher = threading.Thread(target=publish_all, daemon=True)
        publisher.start()
        publisher.join(STUCK_PUT_S / 2)
        assert not publisher.is_alive() and not release.is_set() and put_steps == [("blend", 0)]
        assert results == [True] * 8 + [False] * 12
        st = pub.stats()
        assert st["queued"] == 8
        assert st["dropped"] == {**dict.fromkeys(T.TOPICS, 0), "solver": 4, "blend": 8}
    finally:
        release.set()
        pub.close()
    st = pub.stats()
    assert put_steps == [("blend", 0)] + [("blend", k) for k in range(13, 21)]  # the oldest were dropped
    assert st["published"]["blend"] == 9 and st["queued"] == 0


def test_publish_many_queues_in_order_drops_the_oldest_and_refuses_unknown_topics(monkeypatch):
    """A step's topics in one hand-off: same order and drop rule as one publish() per topic."""
    pub, put_steps, entered, release = _stuck_publisher(monkeypatch)
    try:
        assert pub.publish_many([("blend", sample_payload("blend", 0))]) == 0
        assert entered.wait(5.0)  # the drain thread is stuck in put with message 0
        batch = [("solver" if k % 2 else "state", sample_payload("solver" if k % 2 else "state", k))
                 for k in range(1, 11)]
        assert pub.publish_many(batch) == 2  # 10 into a queue of 8: the two oldest go
        with pytest.raises(ValueError, match="unknown telemetry topic 'nope'"):
            pub.publish_many([("state", sample_payload("state", 99)), ("nope", {})])
        st = pub.stats()
        assert st["queued"] == 8  # nothing of the refused batch was queued
        assert st["dropped"] == {**dict.fromkeys(T.TOPICS, 0), "solver": 1, "state": 1}
    finally:
        release.set()
        pub.close()
    assert put_steps == [("blend", 0)] + [(t, p["step"]) for t, p in batch[2:]]
    assert pub.publish_many([("state", sample_payload("state", 100))]) == 1  # closed: dropped and counted
    assert pub.stats()["dropped"]["state"] == 2


def test_close_is_bounded_when_put_hangs(monkeypatch):
    port = free_port()
    pub = TelemetryPublisher(local_config(port), VEHICLE, close_timeout_s=0.3)
    release, entered = threading.Event(), threading.Event()
    monkeypatch.setattr(pub, "_put", lambda topic, data: (entered.set(), release.wait(STUCK_PUT_S)))
    try:
        for k in range(5):
            pub.publish("state", sample_payload("state", k))
        assert entered.wait(10.0)
        # close() gives up on the hanging put after close_timeout_s: it returns while the put still hangs
        t0 = time.perf_counter()
        closer = threading.Thread(target=pub.close, daemon=True)
        closer.start()
        closer.join(STUCK_PUT_S / 2)
        assert not closer.is_alive() and not release.is_set()
        assert time.perf_counter() - t0 >= 0.3  # and not before its timeout
        assert pub.stats()["dropped"]["state"] == 4  # one in flight, four abandoned
    finally:
        release.set()


def test_bad_payload_is_counted_not_raised():
    port = free_port()
    with TelemetryPublisher(local_config(port), VEHICLE, validate=True) as pub:
        bad = sample_payload("blend", 1)
        bad["lambda"] = 3.0
        pub.publish("blend", bad)
        nan = sample_payload("state", 1)
        nan["pos_m"] = [math.nan, 0.0, 0.0]
        pub.publish("state", nan)
        pub.publish("pilot", sample_payload("pilot", 1))
        with pytest.raises(ValueError, match="unknown telemetry topic"):
            pub.publish("nope", {})
    st = pub.stats()
    assert st["errors"]["blend"] == 1 and st["errors"]["state"] == 1 and st["published"]["pilot"] == 1


def test_slow_subscriber_does_not_slow_publish(tmp_path):
    port = free_port()
    sub = None
    pub = TelemetryPublisher(local_config(port), VEHICLE)
    try:
        sub = Subscriber(tmp_path, port, slow_s=0.05)
        sub.wait(lambda r: _events(r, "ready"), what="the subscriber to start")
        assert S.wait_for_subscribers(pub, ["prediction"], timeout_s=10.0)
        times = []
        for k in range(500):
            p = sample_payload("prediction", k)
            t0 = time.perf_counter_ns()
            pub.publish("prediction", p)
            times.append(time.perf_counter_ns() - t0)
            if k % 10 == 0:
                time.sleep(0.001)
        read_meanwhile = len(_events(sub.records(), "sample"))
        med_us = statistics.median(times) / 1e3
        print(f"\npublish() with a slow subscriber: median {med_us:.1f} us, max {max(times) / 1e3:.1f} us; "
              f"the subscriber had read {read_meanwhile} of the 500 meanwhile")
        # publish() did not wait for the subscriber: it reads one sample per 50 ms (25 s for all 500), and
        # the 500 calls were over before it had read them all
        assert read_meanwhile < 500
        sub.wait(lambda r: _events(r, "sample"), what="a first sample")
        closer = threading.Thread(target=pub.close, kwargs={"timeout_s": 1.0}, daemon=True)
        closer.start()
        closer.join(30.0)
        assert not closer.is_alive()  # bounded by its timeout, not by the subscriber's backlog
        st = pub.stats()
        assert st["published"]["prediction"] + st["dropped"]["prediction"] + st["errors"]["prediction"] == 500
    finally:
        pub.close()
        if sub is not None:
            sub.stop()
