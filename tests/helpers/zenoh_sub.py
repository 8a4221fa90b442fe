"""An independent Zenoh subscriber process for the SITL tests: it listens on tcp/127.0.0.1:PORT (no
scouting, no multicast) and the service connects to it (``SitlOptions.zenoh_connect``), so no sample is
lost to a connect-retry back-off.  Each sample is one JSON line ``{"key", "t_rx", "payload"}`` (``t_rx``:
the subscriber's ``time.monotonic()`` at arrival)."""

from __future__ import annotations

import contextlib
import json
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import Iterator

from helpers.procs import stop_all
from minmpc.sitl import free_port

SUBSCRIBER = textwrap.dedent("""
    import json, sys, time, zenoh
    port, out, key_expr, limit_s = sys.argv[1], sys.argv[2], sys.argv[3], float(sys.argv[4])
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    conf.insert_json5("connect/endpoints", "[]")
    with open(out, "w") as f, zenoh.open(conf) as s:
        def on(sample):
            f.write(json.dumps({"key": str(sample.key_expr), "t_rx": time.monotonic(),
                                "payload": json.loads(sample.payload.to_bytes())}) + "\\n")
            f.flush()
        sub = s.declare_subscriber(key_expr, on)
        open(out + ".ready", "w").close()
        t_end = time.monotonic() + limit_s
        try:
            while time.monotonic() < t_end:
                time.sleep(0.05)
        except KeyboardInterrupt:  # the test's SIGINT: the end, not an error
            pass
""")
READY_TIMEOUT_S = 60.0
"""How long the subscriber may take to open its session (a loaded core: seconds), s."""


@contextlib.contextmanager
def zenoh_subscriber(tmp_path: Path, key_expr: str, limit_s: float = 300.0) -> Iterator[tuple[str, Path]]:
    """A subscriber of ``key_expr`` for the block: yields (the endpoint for the service to connect to, the
    JSON-lines file it writes).  Waits until it subscribes; stopped with SIGINT (helpers.procs.stop_all) at the end."""
    port = free_port(socket.SOCK_STREAM)
    script = tmp_path / "zenoh_sub.py"
    script.write_text(SUBSCRIBER)
    got = tmp_path / "zenoh_sub.jsonl"
    ready = Path(str(got) + ".ready")
    sub = subprocess.Popen([sys.executable, str(script), str(port), str(got), key_expr, str(limit_s)],
                           stdin=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + READY_TIMEOUT_S
        while not ready.exists():
            assert sub.poll() is None, f"the Zenoh subscriber exited with status {sub.returncode}"
            assert time.monotonic() < deadline, f"the Zenoh subscriber did not start within {READY_TIMEOUT_S} s"
            time.sleep(0.05)
        yield f"tcp/127.0.0.1:{port}", got
    finally:
        stop_all([sub])


def samples(path: Path) -> list[dict]:
    """The samples the subscriber wrote, in arrival order."""
    return [json.loads(x) for x in path.read_text().splitlines()]
