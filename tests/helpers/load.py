"""A slower machine for the real-time tests: every process of the test on one core, beside a CPU hog.

``machine`` (the fixture in tests/conftest.py) is parametrized ``idle`` | ``one-core-hog``.  With
``one-core-hog`` the test process itself (its ground-station thread included) is pinned to
:data:`CORE` for the test's duration, every process the test starts is launched under ``taskset -c
CORE`` (util-linux; ``os.sched_setaffinity`` in the child when taskset is missing), so their own
children (the service's recorder) inherit the core, and a busy Python loop pinned to the same core
runs from before the first process starts until the test ends, pass or fail.  The hog is stopped
with SIGINT (KeyboardInterrupt ends its loop), killed only if it has not exited 5 s later.

Why this stands for a slower machine: on one core the scheduler must share it between the
simulator, the service, its recorder, the ground station and a process that never sleeps, so every
wake-up of a real-time process waits for the hog's slice to end and every process gets a fraction
of the CPU it gets on an idle 2-core machine.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from typing import Callable, Iterator

CORE = 0
"""The core the pinned tests share with the hog (core 0 exists on every machine)."""
HOG_CODE = "import signal\nsignal.signal(signal.SIGINT, signal.default_int_handler)\nwhile True:\n    pass\n"
"""The hog: a Python busy loop (never sleeps, no I/O).  SIGINT ends it with KeyboardInterrupt, also when
pytest was started where SIGINT is ignored (a background job of a script), which children inherit."""
HOG_STOP_S = 5.0
"""How long the hog may take to exit after SIGINT before it is killed, s."""


@dataclass(frozen=True)
class Machine:
    """How the test's processes are launched: ``prefix`` before each command line, ``preexec`` in each child.

    ``name``: ``idle`` (nothing changed) or ``one-core-hog``; ``core``: the core everything is pinned
    to (None: not pinned).
    """

    name: str = "idle"
    core: int | None = None
    prefix: tuple[str, ...] = ()
    preexec: Callable[[], None] | None = None

    def __post_init__(self) -> None:
        if self.name not in ("idle", "one-core-hog"):
            raise ValueError(f"Machine.name must be 'idle' or 'one-core-hog', got {self.name!r}")
        if (self.core is None) != (self.name == "idle"):
            raise ValueError("Machine.core is set exactly when the machine is pinned")

    @property
    def pinned(self) -> bool:
        return self.core is not None

    def argv(self, argv: list[str]) -> list[str]:
        """``argv`` run as this machine runs it (under taskset when pinned)."""
        return [*self.prefix, *argv]

    def popen(self, argv: list[str], **kwargs) -> subprocess.Popen:
        """:class:`subprocess.Popen` of ``argv`` on this machine."""
        if self.preexec is not None:
            kwargs.setdefault("preexec_fn", self.preexec)
        return subprocess.Popen(self.argv(argv), **kwargs)

    def run(self, argv: list[str], **kwargs) -> subprocess.CompletedProcess:
        """:func:`subprocess.run` of ``argv`` on this machine."""
        if self.preexec is not None:
            kwargs.setdefault("preexec_fn", self.preexec)
        return subprocess.run(self.argv(argv), **kwargs)


IDLE = Machine()


def pinned_machine(core: int = CORE) -> Machine:
    """A :class:`Machine` that starts every process on ``core``: ``taskset -c core`` if util-linux has it."""
    taskset = shutil.which("taskset")
    if taskset is not None:
        return Machine("one-core-hog", core, (taskset, "-c", str(core)))
    return Machine("one-core-hog", core, (), lambda: os.sched_setaffinity(0, {core}))


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of process ``pid`` so far, s (/proc/PID/stat; NaN if it is gone)."""
    try:
        fields = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    except OSError:
        return float("nan")
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


@contextlib.contextmanager
def cpu_hog(machine: Machine) -> Iterator[subprocess.Popen]:
    """A busy process on ``machine``'s core for the duration of the block; always stopped (SIGINT, then kill)."""
    hog = machine.popen([sys.executable, "-c", HOG_CODE], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                        stderr=subprocess.DEVNULL)
    try:
        yield hog
    finally:
        if hog.poll() is None:
            hog.send_signal(signal.SIGINT)
        try:
            hog.wait(HOG_STOP_S)
        except subprocess.TimeoutExpired:
            hog.kill()
            hog.wait(HOG_STOP_S)


@contextlib.contextmanager
def on_machine(machine: Machine) -> Iterator[Machine]:
    """Run the block as ``machine``: pinned (this process too) beside a hog, or as it is.  Prints what
    the hog took of the core, the figure that says the machine was loaded."""
    if not machine.pinned:
        yield machine
        return
    if machine.core not in os.sched_getaffinity(0):
        raise RuntimeError(f"core {machine.core} is not available to this process: {os.sched_getaffinity(0)}")
    saved = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {machine.core})  # the ground station and the checks in this process as well
    try:
        with cpu_hog(machine) as hog:
            t0 = time.monotonic()
            yield machine
            busy, wall = cpu_seconds(hog.pid), time.monotonic() - t0
            print(f"\nmachine {machine.name}: everything on core {machine.core} "
                  f"({' '.join(machine.prefix) or 'sched_setaffinity'}); the hog took {busy:.1f} s of CPU in "
                  f"{wall:.1f} s ({100 * busy / wall:.0f} % of the core)")
            assert hog.poll() is None, "the CPU hog died during the test"
    finally:
        os.sched_setaffinity(0, saved)
