"""``minmpc bench``: RTI step times on the helix-novice closed loop.

The closed loop runs in process with no log and no overrun deadline (the
benchmark must measure slow steps, not replace them).  Times are wall-clock
``time.perf_counter`` around the preparation and feedback phases as Python
sees them, so they include every call overhead.  On shared machines quote
medians and p99 and compare ratios measured in one run: by default the same
loop flies a second time with HPIPM on every step (``--no-compare`` skips
it), and the acados figures measured on this machine are reported beside.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from minmpc.model import NU, NX
from minmpc.sim.scenario import builtin_scenario, open_scenario


def percentile_stats(ms: np.ndarray) -> dict[str, float]:
    """Median, p90, p99 and max of a sample (same unit in and out)."""
    return {"median": float(np.median(ms)), "p90": float(np.percentile(ms, 90)),
            "p99": float(np.percentile(ms, 99)), "max": float(np.max(ms))}


def _fly(sc, steps: int, fast: bool) -> tuple[dict, list]:
    """One closed loop; returns (summary of the run, the MI controller's RtiResults)."""
    import dataclasses

    from minmpc.inproc import ClosedLoop, RunOptions
    from minmpc.ocp import OcpSettings
    from minmpc.service.controller import MiSettings

    mi = MiSettings(ocp=dataclasses.replace(OcpSettings(), deadline_s=math.inf, qp_fast_path=fast))
    # the scenario's duration bounds nothing here: the reference is defined for all t
    loop = ClosedLoop(sc, RunOptions(steps=steps, deadline_s=math.inf, write_log=False, stop_on_collision=False),
                      mi_settings=mi)
    ocp = loop.controller.ocp
    results = []
    inner = ocp.feedback

    def feedback(*args, **kwargs):
        r = inner(*args, **kwargs)
        results.append(r)
        return r

    ocp.feedback = feedback  # instance attribute: this loop's controller only
    run = loop.run(None)
    return {"summary": run.summary, "fallbacks": ocp.counters.fast_path_fallbacks}, results


ACADOS_C_MS = (0.50, 0.61)
"""acados + HPIPM, partial condensing to 10 blocks, same OCP, this machine: median per RTI step inside C."""
ACADOS_PYTHON_MS = (1.1, 1.9)
"""The same as a Python user of acados sees it (feeding references and weights costs 0.5-1.3 ms)."""


def run_bench(steps: int = 1333, scenario: Path | None = None, compare: bool = True,
              rotor_factor: str | None = None) -> dict:
    """Fly ``steps`` RTI steps (>= 1) and return the figures ``minmpc bench --json`` prints.

    The MI controller's steps are timed as Python sees them (``prep`` = linearization and the Riccati
    factorization for the blender's λ, ``feedback`` = newest state in -> command out) and split into
    those, the QP solver calls and the Python around them.  With
    ``compare`` the same loop flies again with HPIPM on every step (the fast path off), so that the
    speed-up is a ratio measured in one run.
    """
    from minmpc.cli import cpu_name
    from minmpc.ocp import QpPath

    sc = open_scenario(str(scenario or builtin_scenario("helix-novice")), rotor_factor)
    info, res = _fly(sc, steps, fast=True)
    prep = np.array([r.prep_s for r in res]) * 1e3
    fb = np.array([r.feedback_s for r in res]) * 1e3
    qp = np.array([r.qp_s for r in res]) * 1e3
    fac = np.array([r.factor_s for r in res]) * 1e3
    hp = np.array([r.qp_path is QpPath.HPIPM for r in res])
    it = np.array([r.qp_iter for r in res])
    out = {
        "rti_ms": percentile_stats(prep + fb),
        "prep_ms": percentile_stats(prep),
        "feedback_ms": percentile_stats(fb),
        "split_ms": {
            "linearization": percentile_stats(prep - fac),
            "factorization": percentile_stats(fac),
            "qp": percentile_stats(qp),
            "python_in_feedback": percentile_stats(fb - qp),
        },
        "fast_path_share": float(1.0 - hp.mean()),
        "hpipm_steps": int(hp.sum()),
        "qp_iter": {"mean_hpipm_steps": float(it[hp].mean()) if hp.any() else 0.0, "max": int(it.max())},
        "N": len(res[0].u_pred) if res else 0,
        "nx": NX,
        "nu": NU,
        "steps": len(res),
        "cpu": cpu_name(),
        "cpu_count": os.cpu_count(),
        "scenario": sc.name,
        "solver_failures": info["summary"]["solver_failures"],
        "acados_ms": {"c": list(ACADOS_C_MS), "python_user": list(ACADOS_PYTHON_MS)},
    }
    if compare:
        _, ref = _fly(sc, steps, fast=False)
        rti_h = np.array([r.prep_s + r.feedback_s for r in ref]) * 1e3
        out["hpipm_every_step"] = {"rti_ms": percentile_stats(rti_h),
                                   "qp_iter_mean": float(np.mean([r.qp_iter for r in ref]))}
        out["speedup_vs_hpipm_median"] = float(np.median(rti_h) / np.median(prep + fb))
    return out
