"""``minmpc bench``: RTI step times on the helix-novice closed loop.

The closed loop runs in process with no log and no overrun deadline (the
benchmark must measure slow steps, not replace them).  Times are wall-clock
``time.perf_counter`` around the preparation and feedback phases as Python
sees them, so they include CasADi's call overhead.  On shared machines quote
medians and p99 and compare ratios measured in one run.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from minmpc.model import NU, NX
from minmpc.sim.scenario import builtin_scenario, load_scenario


def _stats(ms: np.ndarray) -> dict[str, float]:
    return {"median": float(np.median(ms)), "p90": float(np.percentile(ms, 90)),
            "p99": float(np.percentile(ms, 99)), "max": float(np.max(ms))}


def run_bench(steps: int = 1333, scenario: Path | None = None) -> dict:
    """Fly ``steps`` RTI steps (>= 1) and return the figures ``minmpc bench --json`` prints."""
    from minmpc.cli import cpu_name
    from minmpc.inproc import ClosedLoop, RunOptions

    sc = load_scenario(scenario or builtin_scenario("helix-novice"))
    # the scenario's duration bounds nothing here: the reference is defined for all t
    loop = ClosedLoop(sc, RunOptions(steps=steps, deadline_s=math.inf, write_log=False, stop_on_collision=False))
    result = loop.run(None)
    prep = np.array([r.prep_s for r in result.records]) * 1e3
    fb = np.array([r.feedback_s for r in result.records]) * 1e3
    it = np.array([r.qp_iter for r in result.records])
    return {
        "rti_ms": _stats(prep + fb),
        "prep_ms": _stats(prep),
        "feedback_ms": _stats(fb),
        "qp_iter": {"mean": float(it.mean()), "max": int(it.max())},
        "N": loop.mi_settings.ocp.horizon_steps,
        "nx": NX,
        "nu": NU,
        "steps": len(result.records),
        "cpu": cpu_name(),
        "cpu_count": os.cpu_count(),
        "scenario": sc.name,
        "solver_failures": result.summary["solver_failures"],
    }
