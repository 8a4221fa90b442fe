"""minmpc.heap.settle_heap: start-up objects frozen out of the collector's reach, the collector still working.

Run in a child interpreter: freezing is process-wide, and the test process's collector must stay as it is.
"""

from __future__ import annotations

import json
import subprocess
import sys

CHILD = r"""
import gc, json
from minmpc.heap import settle_heap
import minmpc.proto.mavlink_minmpc  # the heaviest start-up import: ~220 generated classes
before = len(gc.get_objects())
frozen = settle_heap()
after = len(gc.get_objects())  # what a full collection would still walk

class Node:
    pass

def make_cycles(n):
    for _ in range(n):
        a, b = Node(), Node()
        a.other, b.other = b, a

gc.disable()  # (else the automatic young-generation collections free them on the way)
make_cycles(1000)
freed = gc.collect()  # cycles made after start-up are still found and freed
gc.enable()
print(json.dumps({"before": before, "frozen": frozen, "after": after, "freed": freed,
                  "count": gc.get_freeze_count()}))
"""


def test_settle_heap_freezes_start_up_and_still_frees_later_cycles():
    p = subprocess.run([sys.executable, "-c", CHILD], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    r = json.loads(p.stdout)
    print(r)
    assert r["frozen"] == r["count"] > 10_000  # the dialect and its imports: ~17,000 objects
    assert r["freed"] >= 2000  # the 1000 two-object cycles
    assert r["after"] == 0  # a full collection walks none of the start-up objects any more
