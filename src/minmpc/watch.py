"""``minmpc watch`` — print a running service's Zenoh telemetry as JSON lines.

An independent subscriber (peer mode, no router): it connects to the
service's Zenoh endpoint (default ``tcp/127.0.0.1:7447``, the shipped
config's listen endpoint), subscribes to ``minmpc/<vehicle>/telemetry/**``
and writes one line per sample: ``{"key": ..., "payload": {...}}``.  With
``--config`` it also prints the service's live parameters (queryable
``minmpc/<vehicle>/config``) and exits.

Freshness: samples go from Zenoh's receive thread into a bounded queue of the
newest :data:`QUEUE_SAMPLES` and are printed from there, so a slow reader of
the output (a terminal, a pipe) makes this subscriber drop its oldest samples
instead of falling ever further behind (a blocked callback had left it 15 s
late after a minute); the drops are counted and said on stderr at exit.
"""

from __future__ import annotations

import argparse
import collections
import json
import signal
import sys
import threading

from minmpc.cliconv import (EXIT_BAD_INPUT, EXIT_OK, EXIT_RUN_FAILED, add_common_options, configure_logging,
                            exit_codes_epilog, plain_text)
from minmpc.proto.telemetry import DEFAULT_ENDPOINT, config_key, telemetry_wildcard, validate_vehicle


QUEUE_SAMPLES = 16
"""Samples kept between Zenoh's receive thread and the output: the newest; older ones are dropped (counted)."""


def _session_config(connect: list[str], allow_remote: bool):
    import zenoh

    from minmpc.service.telemetry import is_loopback_endpoint

    for ep in connect:
        if not allow_remote and not is_loopback_endpoint(ep):
            raise ValueError(f"{ep} is not a loopback endpoint; pass --allow-remote to use it")
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("connect/endpoints", json.dumps(connect))
    return conf


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="minmpc watch", description=plain_text(__doc__),
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=exit_codes_epilog(EXIT_OK, EXIT_RUN_FAILED, EXIT_BAD_INPUT, say={
                                    EXIT_OK: "--count samples printed, or stopped by Ctrl-C/SIGTERM",
                                    EXIT_RUN_FAILED: "--config: no reply within --timeout-s"}))
    p.add_argument("--vehicle", default="quad1", help="vehicle id (default quad1)")
    p.add_argument("--connect", action="append", default=None,
                   help=f"Zenoh endpoint of the service (default {DEFAULT_ENDPOINT}; repeatable)")
    p.add_argument("--topic", default=None, help="only this topic (state, pilot, command, blend, solver, ...)")
    p.add_argument("--count", type=int, default=0, help="stop after this many samples (default 0 = until Ctrl-C)")
    p.add_argument("--config", action="store_true", help="print the live parameters and exit")
    p.add_argument("--timeout-s", type=float, default=10.0, help="--config: query timeout, s (default 10)")
    p.add_argument("--allow-remote", action="store_true", help="allow non-loopback endpoints")
    add_common_options(p)
    args = p.parse_args(argv)
    configure_logging(args)
    import zenoh

    try:
        vehicle = validate_vehicle(args.vehicle)
        conf = _session_config(args.connect or [DEFAULT_ENDPOINT], args.allow_remote)
    except ValueError as exc:
        print(f"minmpc watch: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    done = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: done.set())
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    with zenoh.open(conf) as session:
        if args.config:
            for reply in session.get(config_key(vehicle), timeout=args.timeout_s):
                if reply.ok is not None:
                    print(json.dumps(json.loads(reply.ok.payload.to_bytes())))
                    return EXIT_OK
            print(f"minmpc watch: no reply from {config_key(vehicle)}", file=sys.stderr)
            return EXIT_RUN_FAILED
        n = dropped = 0
        lock = threading.Lock()
        ready = threading.Event()
        queue: collections.deque = collections.deque(maxlen=QUEUE_SAMPLES)
        key = telemetry_wildcard(vehicle) if args.topic is None else f"minmpc/{vehicle}/telemetry/{args.topic}"

        def on_sample(sample) -> None:
            # Zenoh's receive thread: never blocks on our output, so the link never backs up
            nonlocal dropped
            with lock:
                if len(queue) == queue.maxlen:
                    dropped += 1  # the oldest goes: the reader is slower than the telemetry
                queue.append((str(sample.key_expr), sample.payload.to_bytes()))
            ready.set()

        sub = session.declare_subscriber(key, on_sample)
        try:
            while not done.is_set():
                ready.wait(0.1)
                with lock:
                    batch = list(queue)
                    queue.clear()
                    ready.clear()
                for k, data in batch:
                    print(json.dumps({"key": k, "payload": json.loads(data)}), flush=True)
                    n += 1
                    if args.count and n >= args.count:
                        done.set()
                        break
        except BrokenPipeError:  # the reader went away: nothing left to say
            pass
        finally:
            sub.undeclare()
        if dropped:
            print(f"minmpc watch: {dropped} samples dropped (the output was read slower than the telemetry "
                  f"came; the newest {QUEUE_SAMPLES} were kept)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
