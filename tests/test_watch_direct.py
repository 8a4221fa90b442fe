"""src/minmpc/watch.py's main() in this process (tests/test_watch.py runs it as a subprocess behind a slow
reader): the samples it prints, --topic and --count, --config, and its refusals.  Loopback Zenoh on a free
port (the service's own config: no scouting), a publisher thread of this process."""

from __future__ import annotations

import json
import signal
import socket
import threading

import pytest

from minmpc import watch
from minmpc.proto import telemetry as T
from minmpc.service.telemetry import TelemetryPublisher, load_zenoh_config
from minmpc.sitl import free_port

VEHICLE = "wd1"
WAIT_S = 30.0  # bound on the publisher thread's life: the watch ends long before


@pytest.fixture(autouse=True)
def _signals():
    """main() installs SIGINT/SIGTERM handlers for its own process; a test gives them back."""
    saved = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    yield
    for s, h in saved.items():
        signal.signal(s, h)


def _blend(k: int) -> dict:
    return T.message("blend", round(0.015 * k, 6), k, **{"lambda": 0.5 + 0.001 * k, "d_res_m": 0.01,
                                                         "d_max_m": 0.02, "d_sat_m": 0.03})


class _Publishing:
    """A TelemetryPublisher listening on a free loopback port, publishing a ``blend`` sample every 5 ms
    (step 0, 1, ...) until stopped; ``config``: what its config queryable answers."""

    def __init__(self, config: dict | None = None) -> None:
        port = free_port(socket.SOCK_STREAM)
        self.endpoint = f"tcp/127.0.0.1:{port}"
        self.pub = TelemetryPublisher(load_zenoh_config(None, self.endpoint, []), VEHICLE,
                                      config_provider=(lambda: config) if config is not None else None)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        k = 0
        while not self.stop.wait(0.005) and k < WAIT_S / 0.005:
            self.pub.publish("blend", _blend(k))
            k += 1

    def __enter__(self) -> "_Publishing":
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop.set()
        self.thread.join(WAIT_S)
        self.pub.close()


def test_prints_count_samples_of_the_topic_as_json_lines(capsys):
    with _Publishing() as p:
        rc = watch.main(["--vehicle", VEHICLE, "--connect", p.endpoint, "--topic", "blend", "--count", "5"])
    out = capsys.readouterr().out.splitlines()
    assert rc == 0 and len(out) == 5, out
    lines = [json.loads(x) for x in out]
    assert {x["key"] for x in lines} == {f"minmpc/{VEHICLE}/telemetry/blend"}
    steps = [x["payload"]["step"] for x in lines]
    assert steps == sorted(steps) and len(set(steps)) == 5  # in order, no sample twice
    for x in lines:
        assert x["payload"] == _blend(x["payload"]["step"])  # what was published, as published


def test_config_prints_the_services_live_parameters(capsys):
    params = {"MI_R": 0.175, "MI_NB": 10}
    with _Publishing(config=params) as p:
        rc = watch.main(["--vehicle", VEHICLE, "--connect", p.endpoint, "--config", "--timeout-s", "10"])
    assert rc == 0 and json.loads(capsys.readouterr().out) == params


def test_config_without_a_service_says_so_and_exits_1(capsys):
    silent = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"  # nobody listens there
    assert watch.main(["--vehicle", VEHICLE, "--connect", silent, "--config", "--timeout-s", "0.5"]) == 1
    assert f"no reply from minmpc/{VEHICLE}/config" in capsys.readouterr().err


@pytest.mark.parametrize(("argv", "message"), [
    (["--vehicle", "a/b"], "minmpc watch: "),
    (["--vehicle", ""], "minmpc watch: "),
    (["--connect", "tcp/10.1.2.3:7447"], "minmpc watch: tcp/10.1.2.3:7447 is not a loopback endpoint; pass "
                                         "--allow-remote to use it"),
])
def test_refusals_are_one_line_and_exit_2(argv, message, capsys):
    assert watch.main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith(message) and err.count("\n") == 1, err
