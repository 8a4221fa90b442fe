"""``minmpc watch`` stays fresh behind a slow reader: it drops its oldest samples, counts them, and does not
fall ever further behind (loopback Zenoh, a publisher in this process, the real CLI as a subprocess)."""

from __future__ import annotations

import json
import select
import signal
import socket
import subprocess
import sys
import threading
import time

from minmpc.sitl import free_port

RATE_HZ = 1000.0
READ_S = 6.0


def _publisher(port: int, stop: threading.Event, step: list[int]) -> None:
    import zenoh

    from minmpc.service.telemetry import load_zenoh_config

    # the service's own config (loopback, no scouting, its send buffer), on this test's port
    conf = load_zenoh_config(None, listen=f"tcp/127.0.0.1:{port}", connect=[])
    with zenoh.open(conf) as session:
        pub = session.declare_publisher("minmpc/wq1/telemetry/state",
                                        congestion_control=zenoh.CongestionControl.DROP)
        pad = "x" * 900  # ~1 kB a sample, like the state topic
        t_next = time.monotonic()
        while not stop.is_set():
            pub.put(json.dumps({"t_s": step[0] / RATE_HZ, "step": step[0], "pad": pad}))
            step[0] += 1
            t_next += 1.0 / RATE_HZ
            time.sleep(max(t_next - time.monotonic(), 0.0))


def test_watch_drops_its_oldest_samples_behind_a_slow_reader_and_stays_fresh():
    port = free_port(socket.SOCK_STREAM)
    stop = threading.Event()
    step = [0]
    pub = threading.Thread(target=_publisher, args=(port, stop, step), daemon=True)
    pub.start()
    watch = subprocess.Popen([sys.executable, "-m", "minmpc", "watch", "--vehicle", "wq1", "--connect",
                              f"tcp/127.0.0.1:{port}", "--topic", "state"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL)
    try:
        # connected and flowing: the first sample is out (bounded: a watch that prints nothing fails here)
        assert select.select([watch.stdout], [], [], 30.0)[0], "the watch printed nothing within 30 s"
        watch.stdout.readline()
        lags = []
        t_end = time.monotonic() + READ_S
        while time.monotonic() < t_end:  # a reader that takes 20 ms a line, 50 lines/s against 1000 samples/s
            line = watch.stdout.readline()
            lags.append((time.monotonic(), step[0] - json.loads(line)["payload"]["step"]))
            time.sleep(0.02)
        assert lags, "the watch printed nothing"
        watch.send_signal(signal.SIGINT)
        _, err = watch.communicate(timeout=15)
    finally:
        stop.set()
        if watch.poll() is None:
            watch.kill()
        pub.join(10)
    t0 = lags[0][0]
    mid = [lag for t, lag in lags if 2.0 <= t - t0 < 4.0]
    end = [lag for t, lag in lags if t - t0 >= 4.0]
    print(f"\nwatch read at 50 lines/s against {RATE_HZ:g} samples/s: lag max {max(mid)} samples at 2-4 s, "
          f"{max(end)} at 4-6 s; stderr: {err.decode().strip()}")
    # bounded, not growing: between the newest sample and this reader stand only the pipe's 64 kB (~70 lines)
    # and the watch's queue of 16 (~1.7 s at 50 lines/s); the blocking callback fell ever further behind
    # (2.6 s, then 6.1 s), as the subscriber did (15 s after a minute)
    assert max(end) <= 1.2 * max(mid) + 50
    assert max(end) < 2500
    assert b"samples dropped" in err
