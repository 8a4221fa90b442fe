"""Run the timing-sensitive tests once more on a slower machine: pytest and everything it starts pinned to one
core beside a CPU hog that this command starts and always stops (tests/helpers/load.py).

    python tests/helpers/slow_machine.py            # the timing-sensitive files below
    python tests/helpers/slow_machine.py -rfE       # options only: still those files
    python tests/helpers/slow_machine.py tests/test_fuzz.py   # or the tests named

The real-time tests that take the ``machine`` fixture already run a ``one-core-hog`` variant of their own;
here they run ``idle`` only (``-k "not one-core-hog"``), since the whole run is pinned beside the hog (a ``-k``
of your own replaces that one: pytest keeps the last).
Exit status: pytest's (0 all passed, 1 some failed, 2..5 pytest's own), 2 if core 0 is not available.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

TESTS = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(TESTS))

from helpers.load import CORE, cpu_hog, pinned_machine  # noqa: E402

TIMING_SENSITIVE = ("test_linkloss.py", "test_simproc.py", "test_proto.py", "test_joystick.py", "test_telemetry.py",
                    "test_thirdparty.py", "test_fuzz.py", "test_dashboard.py", "test_rerun.py", "test_restart.py",
                    "test_daemon.py", "test_watch.py", "test_soak.py")


def main(argv: list[str]) -> int:
    if CORE not in os.sched_getaffinity(0):
        print(f"slow_machine: core {CORE} is not available to this process", file=sys.stderr)
        return 2
    machine = pinned_machine()
    # without a test path among the arguments (options only), the timing-sensitive files
    named = [a for a in argv if not a.startswith("-") and Path(a.split("::")[0]).exists()]
    args = argv if named else [*argv, *(str(TESTS / f) for f in TIMING_SENSITIVE)]
    with cpu_hog(machine):
        return machine.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-k",
                            "not one-core-hog", *args], cwd=TESTS.parent).returncode


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
