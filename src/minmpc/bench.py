"""``minmpc bench``: RTI step times on a closed loop, bounded and unbounded steps apart.

The closed loop runs in process with no log and no overrun deadline (the
benchmark must measure slow steps, not replace them).  Times are wall-clock
``time.perf_counter`` around the preparation and feedback phases as Python
sees them, so they include every call overhead.  On shared machines quote
medians and p99 and compare ratios measured in one run.

Steps are reported in two groups: *unbounded* (the Riccati fast path's
solution met every bound) and *bounded* (it did not: the compiled active-set
method or interior point, or HPIPM, solved the QP with its bounds), each with
counts, times and iterations, and their median ratio.  By default (``compare``)
the same loop flies again with HPIPM taking the bounded steps (the reference
solver, for the ratio on those steps) and once more with HPIPM on every step;
the three flights are the same flight (within 5e-9 m, tests/test_boxqp.py),
so their steps correspond.  acados' figures are not measured here: they are
reported only as a past measurement, labelled so.
"""

from __future__ import annotations

import math
import os
import platform
from pathlib import Path

import numpy as np

from minmpc.model import NU, NX
from minmpc.sim.scenario import builtin_scenario, open_scenario


def cpu_name() -> str:
    """The CPU model as /proc/cpuinfo names it (platform.processor() elsewhere)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def percentile_stats(ms: np.ndarray) -> dict[str, float]:
    """Median, p90, p99 and max of a sample (same unit in and out)."""
    return {"median": float(np.median(ms)), "p90": float(np.percentile(ms, 90)),
            "p99": float(np.percentile(ms, 99)), "max": float(np.max(ms))}


def _fly(sc, steps: int, fast: bool, qp_solver: str = "ipm") -> tuple[dict, list]:
    """One closed loop; returns (summary of the run and the counters, the MI controller's RtiResults)."""
    import dataclasses

    from minmpc.inproc import ClosedLoop, RunOptions
    from minmpc.ocp import OcpSettings
    from minmpc.service.controller import MiSettings

    mi = MiSettings(ocp=dataclasses.replace(OcpSettings(), deadline_s=math.inf, qp_fast_path=fast,
                                            qp_solver=qp_solver))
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
    return {"summary": run.summary, "fallbacks": ocp.counters.fast_path_fallbacks,
            "counters": dataclasses.asdict(ocp.counters)}, results


def _group(res: list, dt_ms: float) -> dict:
    """Counts, times (ms) and iterations of a group of RtiResults (``None`` stats when empty)."""
    from minmpc.ocp import QpPath

    rti = np.array([r.prep_s + r.feedback_s for r in res]) * 1e3
    it = np.array([r.qp_iter for r in res])
    out = {"steps": len(res),
           "by_path": {p.value: sum(r.qp_path is p for r in res) for p in QpPath if any(r.qp_path is p for r in res)},
           "with_active_bounds": sum(r.active_bounds > 0 for r in res),
           "rti_ms": percentile_stats(rti) if len(res) else None,
           "qp_ms": percentile_stats(np.array([r.qp_s for r in res]) * 1e3) if len(res) else None,
           "iterations": {"mean": float(it.mean()), "median": float(np.median(it)), "max": int(it.max())}
           if len(res) else None,
           "over_dt": int(np.sum(rti > dt_ms))}
    return out


def _ratio(a: dict | None, b: dict | None) -> float | None:
    return float(a["median"] / b["median"]) if a and b and b["median"] > 0 else None


ACADOS_PAST_MEASUREMENT = {
    "note": "past measurements, another day, not this run: acados (PARTIAL_CONDENSING_HPIPM) on the same OCP on "
            "a machine of this kind, from the performance issue (unbounded) and issue 13 (bounded); compare only "
            "figures measured in one run",
    "unbounded_c_ms": [0.50, 0.61],
    "unbounded_python_user_ms": [1.1, 1.9],
    "issue13_bounded_c_ms": 2.37,
    "issue13_unbounded_c_ms": 2.21,
}
"""acados is not installed here; its figures are kept only as a labelled past measurement."""


def run_bench(steps: int = 1333, scenario: Path | None = None, compare: bool = True,
              rotor_factor: str | None = None, safety_mode: str | None = None) -> dict:
    """Fly ``steps`` RTI steps (>= 1) and return the figures ``minmpc bench --json`` prints.

    The MI controller's steps are timed as Python sees them (``prep`` = all of the preparation: the
    linearization, the reference horizon, the blender and the Riccati factorization for its λ;
    ``feedback`` = newest state in -> command out) and split into
    those, the QP solver calls and the Python around them; then apart for the ``unbounded`` and
    ``bounded`` steps (module docstring), with ``bounded_to_unbounded_median``.  With ``compare``
    the same loop flies again with HPIPM on the bounded steps (``hpipm_bounded``,
    ``hpipm_to_ours_bounded_median``) and with HPIPM on every step (``hpipm_every_step``,
    ``speedup_vs_hpipm_median``), so that the ratios are measured in one run.  ``targets`` checks
    issue 13's: bounded median ≤ 2× unbounded, bounded p99 ≤ 3 ms, no bounded step over Δt.
    """
    from minmpc.ocp import OcpSettings, QpPath

    dt_ms = OcpSettings().dt_s * 1e3
    sc = open_scenario(str(scenario or builtin_scenario("helix-novice")), rotor_factor, safety_mode)
    info, res = _fly(sc, steps, fast=True)
    prep = np.array([r.prep_s for r in res]) * 1e3
    fb = np.array([r.feedback_s for r in res]) * 1e3
    qp = np.array([r.qp_s for r in res]) * 1e3
    fac = np.array([r.factor_s for r in res]) * 1e3
    hp = np.array([r.qp_path is QpPath.HPIPM for r in res])
    it = np.array([r.qp_iter for r in res])
    bounded = [r for r in res if r.qp_path is not QpPath.RICCATI]
    unbounded = [r for r in res if r.qp_path is QpPath.RICCATI]
    gb, gu = _group(bounded, dt_ms), _group(unbounded, dt_ms)
    out = {
        "rti_ms": percentile_stats(prep + fb),
        "prep_ms": percentile_stats(prep),
        "feedback_ms": percentile_stats(fb),
        "split_ms": {
            "linearization_reference_blender": percentile_stats(prep - fac),
            "factorization": percentile_stats(fac),
            "qp": percentile_stats(qp),
            "python_in_feedback": percentile_stats(fb - qp),
        },
        "fast_path_share": float(1.0 - len(bounded) / len(res)),
        "hpipm_steps": int(hp.sum()),
        "qp_iter": {"mean_hpipm_steps": float(it[hp].mean()) if hp.any() else 0.0, "max": int(it.max())},
        "unbounded": gu,
        "bounded": gb,
        "bounded_to_unbounded_median": _ratio(gb["rti_ms"], gu["rti_ms"]),
        "counters": info["counters"],
        "N": len(res[0].u_pred) if res else 0,
        "nx": NX,
        "nu": NU,
        "steps": len(res),
        "cpu": cpu_name(),
        "cpu_count": os.cpu_count(),
        "scenario": sc.name,
        "solver_failures": info["summary"]["solver_failures"],
        "acados_past_measurement": ACADOS_PAST_MEASUREMENT,
    }
    if compare and bounded:
        _, ref_b = _fly(sc, steps, fast=True, qp_solver="hpipm")
        hb = [r for r in ref_b if r.qp_path is not QpPath.RICCATI]
        out["hpipm_bounded"] = _group(hb, dt_ms)
        out["hpipm_to_ours_bounded_median"] = _ratio(out["hpipm_bounded"]["rti_ms"], gb["rti_ms"])
    if compare:
        _, ref = _fly(sc, steps, fast=False)
        rti_h = np.array([r.prep_s + r.feedback_s for r in ref]) * 1e3
        # (not under the key the command line's text report reads: it would print acados beside it as if
        # measured here)
        out["hpipm_only"] = {"rti_ms": percentile_stats(rti_h),
                             "qp_iter_mean": float(np.mean([r.qp_iter for r in ref]))}
        out["speedup_vs_hpipm_median"] = float(np.median(rti_h) / np.median(prep + fb))
    if bounded:
        out["targets"] = {
            "bounded_median_le_2x_unbounded": bool(out["bounded_to_unbounded_median"] is not None
                                                   and out["bounded_to_unbounded_median"] <= 2.0),
            "bounded_p99_le_3ms": bool(gb["rti_ms"]["p99"] <= 3.0),
            "no_bounded_step_over_dt": gb["over_dt"] == 0,
        }
    return out


def format_report(r: dict) -> str:
    """The text form of :func:`run_bench`'s figures (ms)."""
    lines = [f"CPU: {r['cpu']}  (N={r['N']}, nx={r['nx']}, nu={r['nu']}, {r['steps']} RTI steps, "
             f"scenario {r['scenario']}, ms)"]

    def row(name: str, v: dict | None) -> None:
        if v is None:
            lines.append(f"  {name:26s} (no steps)")
        else:
            lines.append(f"  {name:26s} median {v['median']:.3f}  p90 {v['p90']:.3f}  p99 {v['p99']:.3f}  "
                         f"max {v['max']:.3f}")

    for key in ("rti_ms", "prep_ms", "feedback_ms"):
        row(key, r[key])
    for key, v in r["split_ms"].items():
        row(f"  {key}", v)
    for name in ("unbounded", "bounded"):
        g = r[name]
        paths = ", ".join(f"{k} {v}" for k, v in g["by_path"].items())
        it = g["iterations"]
        lines.append(f"  {name}: {g['steps']} steps ({paths}); {g['with_active_bounds']} with a bound active; "
                     f"{g['over_dt']} over dt" + (f"; iterations mean {it['mean']:.2f} max {it['max']}" if it else ""))
        row(f"  {name} rti", g["rti_ms"])
    if r["bounded_to_unbounded_median"] is not None:
        lines.append(f"  bounded / unbounded median: {r['bounded_to_unbounded_median']:.2f}x")
    if "hpipm_bounded" in r:
        g = r["hpipm_bounded"]
        row("HPIPM bounded rti", g["rti_ms"])
        lines.append(f"  HPIPM / ours on bounded steps (median): {r['hpipm_to_ours_bounded_median']:.2f}x "
                     f"(HPIPM iterations mean {g['iterations']['mean']:.2f})")
    if "hpipm_only" in r:
        row("HPIPM every step rti", r["hpipm_only"]["rti_ms"])
        lines.append(f"  speed-up of the median vs HPIPM every step: {r['speedup_vs_hpipm_median']:.2f}x")
    if "targets" in r:
        lines.append("  targets: " + ", ".join(f"{k} {'yes' if v else 'NO'}" for k, v in r["targets"].items()))
    a = r["acados_past_measurement"]
    lines.append(f"  acados, {a['note']}: unbounded {a['unbounded_c_ms'][0]}-{a['unbounded_c_ms'][1]} ms in C; "
                 f"bounded {a['issue13_bounded_c_ms']} vs unbounded {a['issue13_unbounded_c_ms']} ms")
    return "\n".join(lines)
