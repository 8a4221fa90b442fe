"""A background publisher of synthetic telemetry for the subscriber tests (dashboard, Rerun recorder)."""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence


class Publishing:
    """Publishes ``payload(topic, step)`` for every topic in ``topics`` each ``period_s`` until the ``with`` ends."""

    def __init__(self, pub, payload: Callable[[str, int], dict], topics: Sequence[str],
                 period_s: float = 0.02) -> None:
        self.pub, self.payload, self.topics, self.period_s = pub, payload, tuple(topics), period_s
        self.step = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            for t in self.topics:
                self.pub.publish(t, self.payload(t, self.step))
            self.step += 1
            self._stop.wait(self.period_s)

    def __enter__(self) -> "Publishing":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(5.0)
