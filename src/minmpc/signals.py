"""Stopping a long-running command cleanly on SIGINT / SIGTERM."""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Callable, Iterator
from typing import Any


@contextlib.contextmanager
def _handlers(handlers: dict[signal.Signals, Callable[..., Any]]) -> Iterator[None]:
    """``handlers`` installed inside (main thread only: elsewhere nothing changes); the previous ones come
    back afterwards."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = {s: signal.signal(s, h) for s, h in handlers.items()}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


@contextlib.contextmanager
def stop_on_signals(stop: threading.Event) -> Iterator[None]:
    """SIGINT/SIGTERM set ``stop`` (main thread only); the previous handlers come back afterwards."""
    with _handlers({s: lambda *_: stop.set() for s in (signal.SIGINT, signal.SIGTERM)}):
        yield


@contextlib.contextmanager
def interruptible() -> Iterator[None]:
    """SIGINT raises KeyboardInterrupt inside, even when this process inherited SIGINT ignored.

    A shell without job control starts its background commands (``cmd &`` in a script, ``nohup``
    wrappers of CI jobs) with SIGINT ignored, and Python then installs no KeyboardInterrupt handler:
    ``kill -INT`` of a ``minmpc scenario run`` did nothing and the run went on to its end, while the
    service, simulator and pilot it had started stop on SIGINT whatever they inherited (their own
    handlers).  The previous handler comes back afterwards; outside the main thread nothing changes.
    """
    with _handlers({signal.SIGINT: signal.default_int_handler}):
        yield
