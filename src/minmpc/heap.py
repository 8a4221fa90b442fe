"""Keep Python's cyclic garbage collector out of the control loop's timing.

A long-running process accumulates its start-up objects (CasADi functions, the
generated MAVLink dialect's ~220 classes, NumPy, Zenoh) in the oldest
generation, and every full collection walks all of them: measured in the
service, one gen-2 collection took 14.9 ms at step ~213 of a lockstep run —
a whole 15 ms controller period, in real time an overrun.  :func:`settle_heap`
runs one collection once start-up is done and then freezes what survived
(:func:`gc.freeze`), so that later collections only look at objects made
since; the collector keeps running, cycles made in the loop are still freed.
"""

from __future__ import annotations

import gc
import logging
import time

log = logging.getLogger(__name__)


def settle_heap() -> int:
    """Collect once and move every surviving object out of the collector's reach (permanent generation).

    Call at the end of start-up, before the loop.  Returns the number of frozen objects.
    """
    t0 = time.perf_counter()
    gc.collect()
    gc.freeze()
    n = gc.get_freeze_count()
    log.debug("heap settled: %d objects frozen in %.1f ms", n, 1e3 * (time.perf_counter() - t0))
    return n
