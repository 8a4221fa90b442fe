"""The outputs of a sweep: ``sweep.csv`` and ``sweep.json`` (one row per point), Fig. 7 and the grid figure,
with the columns and the targets they are judged against.

It works on the results of :mod:`minmpc.sweep` (a ``SweepResult``, ``PointResult``'s) by their attributes
and imports nothing of it: :func:`minmpc.sweep.run_sweep` writes these outputs at the end of every sweep,
so the engine imports this module and not the other way round (no import cycle, tests/test_layers.py).
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["CSV_COLUMNS", "TARGET_DEVIATION_OVER_R", "TARGET_FRACTION_OUTSIDE", "fig_grid", "fig_solve_times",
           "write_outputs"]

CSV_COLUMNS: tuple[str, ...] = (
    "pilot", "nb", "outcome", "steps", "max_deviation_m", "fraction_outside_tube", "lambda_mean",
    "min_obstacle_clearance_m", "collided", "overruns", "solver_failures",
    "rti_median_ms", "rti_p99_ms", "rti_mean_ms", "wall_s", "error",
    "arena", "delay_ms", "mode", "rotor_factor", "deadline", "max_deviation_over_r", "tube_radius_m",
    "safety_mode", "tube_steps", "tube_slack_max_m")
"""Columns of ``sweep.csv`` (and keys of each row of ``sweep.json``); empty/null when a point failed."""


TARGET_DEVIATION_OVER_R = 1.1
"""Issue 15's target over the whole grid: max deviation ≤ 1.1 r (and no collision, ≤ 1 % of steps outside B)."""
TARGET_FRACTION_OUTSIDE = 0.01


def _csv_value(v: object) -> object:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)  # full precision: the CSV is compared against summary.json
    return v


def _json_value(v: object) -> object:
    return None if isinstance(v, float) and not math.isfinite(v) else v


def write_outputs(result: Any) -> tuple[Path, Path, Path, Path]:
    """Write ``sweep.csv``, ``sweep.json``, ``fig7_solve_times.png`` (the first arena's undelayed
    in-process points of the first safety mode: Fig. 7 is one arena's solution times) and
    ``grid_deviation_clearance.png``."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    out = result.spec.out_dir
    rows = [p.row() for p in result.points]
    csv_path = out / "sweep.csv"
    with csv_path.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=CSV_COLUMNS)
        w.writeheader()
        for r in rows:
            w.writerow({k: _csv_value(r[k]) for k in CSV_COLUMNS})
    s = result.spec
    json_path = out / "sweep.json"
    json_path.write_text(json.dumps({
        "scenario": str(s.scenario), "nb": list(s.nb), "pilots": list(s.pilots), "steps": s.steps,
        "deadline": s.deadline, "backend": s.scheduler or "local", "wall_s": result.wall_s,
        "interrupted": result.interrupted, "arenas": [str(a) for a in s.all_arenas],
        "delays_ms": list(s.delays_ms), "sitl_pilots": list(s.sitl_pilots), "rotor_factor": s.rotor_factor,
        "safety_modes": list(s.safety_modes),
        "targets": {"max_deviation_over_r": TARGET_DEVIATION_OVER_R, "fraction_outside_tube": TARGET_FRACTION_OUTSIDE,
                    "collisions": 0},
        "misses": [p.label for p in result.misses],
        "points": [{k: _json_value(v) for k, v in r.items()} for r in rows],
    }, indent=2) + "\n")
    first = s.all_arenas[0].stem
    first_mode = s.safety_modes[0] if s.safety_modes else None
    fig = fig_solve_times([p for p in result.points if (p.arena or first) == first and p.delay_ms == 0
                           and p.mode == "inproc" and p.safety_mode == first_mode])
    FigureCanvasAgg(fig)
    fig_path = out / "fig7_solve_times.png"
    fig.savefig(fig_path, dpi=150)
    grid = fig_grid(result.points)
    FigureCanvasAgg(grid)
    grid_path = out / "grid_deviation_clearance.png"
    grid.savefig(grid_path, dpi=150)
    return csv_path, json_path, fig_path, grid_path


def _series_name(p: Any) -> str:
    """One marker series of the grid figure per N_b, safety mode, delay and mode."""
    name = f"N_b {p.nb}"
    if p.safety_mode:
        name += f", {p.safety_mode}"
    if p.delay_ms:
        name += f", +{p.delay_ms:g} ms solver"
    if p.mode != "inproc":
        name += ", real-time SITL"
    return name


def fig_grid(results: Any):
    """Max deviation / r (top row) and minimum obstacle clearance, m (bottom row) per pilot, one column
    per arena, one marker series per (N_b, delay, mode) with the targets drawn (1.1 r; clearance 0).

    Each series is a Line2D with gid ``"<arena>|dev|<series>"`` / ``"<arena>|clr|<series>"`` whose
    x are the pilots' indices (the axis' tick labels) and y the values; a point that collided is also
    marked by a red cross (gid ``"<arena>|collided"``).  Points without a summary are left out.
    ``results``: a :class:`minmpc.sweep.SweepResult` (its points) or :class:`~minmpc.sweep.PointResult`'s.
    Returns a :class:`matplotlib.figure.Figure` (no pyplot state).
    """
    from matplotlib.figure import Figure

    pts = [p for p in (getattr(results, "points", results)) if p.summary]
    arenas = list(dict.fromkeys(p.arena for p in pts)) or [""]
    pilots = list(dict.fromkeys(p.pilot for p in pts))
    series = list(dict.fromkeys(_series_name(p) for p in pts))
    xs = {pl: i for i, pl in enumerate(pilots)}
    fig = Figure(figsize=(max(4.0, 0.45 * len(pilots) + 1.5) * len(arenas), 6.5), layout="constrained")
    axes = fig.subplots(2, len(arenas), sharex="col", squeeze=False)
    offsets = {name: (i - (len(series) - 1) / 2) * min(0.6 / max(len(series), 1), 0.15)
               for i, name in enumerate(series)}
    for j, arena in enumerate(arenas):
        top, bottom = axes[0][j], axes[1][j]
        mine = [p for p in pts if p.arena == arena]
        for name in series:
            sel = [p for p in mine if _series_name(p) == name]
            if not sel:
                continue
            x = [xs[p.pilot] + offsets[name] for p in sel]
            dev = [p.row()["max_deviation_over_r"] for p in sel]
            clr = [p.summary["min_obstacle_clearance_m"] for p in sel]
            top.plot(x, dev, "o", label=name, gid=f"{arena}|dev|{name}")
            bottom.plot(x, clr, "o", label=name, gid=f"{arena}|clr|{name}")
        hit = [p for p in mine if p.row()["collided"]]
        if hit:
            bottom.plot([xs[p.pilot] + offsets[_series_name(p)] for p in hit],
                        [p.summary["min_obstacle_clearance_m"] for p in hit], "x", color="red", markersize=10,
                        gid=f"{arena}|collided")
        top.axhline(TARGET_DEVIATION_OVER_R, color="red", linestyle="--", linewidth=1)
        top.axhline(1.0, color="grey", linestyle=":", linewidth=1)
        bottom.axhline(0.0, color="red", linestyle="--", linewidth=1)
        top.set_title(arena or "arena")
        top.set_ylabel("max deviation / r")
        bottom.set_ylabel("min obstacle clearance [m]")
        bottom.set_xticks(range(len(pilots)), pilots, rotation=60, ha="right", fontsize="small")
        for ax in (top, bottom):
            ax.grid(True, axis="y", alpha=0.3)
            ax.set_xlim(-0.6, len(pilots) - 0.4)
    if series:
        axes[0][0].legend(fontsize="x-small", loc="best")
    fig.suptitle("adversarial grid: max deviation / r (target <= 1.1) and min clearance (target > 0)",
                 fontsize=10)
    return fig


# ----------------------------------------------------------------------------- Fig. 7


def fig_solve_times(results: Any):
    """Fig. 7: violin plots of the RTI solution times (ms) per N_b, one panel per pilot.

    One violin body per (pilot, N_b) point with solution times, gid
    ``"<pilot>-nb<N_b>"``, at x position = index of N_b in ascending order;
    the bars mark each point's mean (the paper's central bars; their
    LineCollection has gid ``"<pilot>-means"``) and extremes.
    Failed points are left out; a point with fewer than two distinct times
    (a KDE needs a spread) is drawn as a marker with the same gid.  ``results``: a
    :class:`minmpc.sweep.SweepResult` (its points) or :class:`~minmpc.sweep.PointResult`'s.  Returns a
    :class:`matplotlib.figure.Figure` (no pyplot state; attach a canvas to save).
    """
    from matplotlib.figure import Figure

    pts = list(getattr(results, "points", results))
    pilots = list(dict.fromkeys(p.pilot for p in pts))
    nbs = sorted({p.nb for p in pts})
    pos = {nb: i for i, nb in enumerate(nbs)}
    fig = Figure(figsize=(max(4.0, 0.6 * len(nbs) + 2.0) * max(1, len(pilots)), 4.0), layout="constrained")
    axes = fig.subplots(1, max(1, len(pilots)), sharey=True, squeeze=False)[0]
    for ax, pilot in zip(axes, pilots or ["(no points)"]):
        mine = [p for p in pts if p.pilot == pilot and p.solve_times_ms.size]
        violins = [p for p in mine if p.solve_times_ms.size >= 2 and np.ptp(p.solve_times_ms) > 0]
        if violins:
            parts = ax.violinplot([p.solve_times_ms for p in violins], positions=[pos[p.nb] for p in violins],
                                  widths=0.8, showmeans=True, showextrema=True)
            for body, p in zip(parts["bodies"], violins):
                body.set_gid(p.label)
            parts["cmeans"].set_gid(f"{pilot}-means")  # segments in the order of the bodies
        for p in mine:
            if p not in violins:
                ax.plot([pos[p.nb]], [float(np.mean(p.solve_times_ms))], "_", markersize=20, gid=p.label)
        if not mine:
            ax.text(0.5, 0.5, "no data", transform=ax.transAxes, ha="center", va="center")
        ax.set_xticks(range(len(nbs)), [str(nb) for nb in nbs])
        ax.set_xlim(-0.6, len(nbs) - 0.4)
        ax.set_xlabel("virtual horizon $N_b$")
        ax.set_title(f"{pilot} pilot")
        ax.grid(True, axis="y", alpha=0.3)
    axes[0].set_ylabel("solution time [ms]")
    # A few slow steps (a shared machine) would squash every violin to a line: the axis ends above the
    # 99.5th percentiles, and a maximum beyond it is written at the top of its column instead.
    timed = [p for p in pts if p.solve_times_ms.size]
    if timed:
        top = 1.25 * max(float(np.percentile(p.solve_times_ms, 99.5)) for p in timed)
        if any(float(p.solve_times_ms.max()) > top for p in timed):
            for ax, pilot in zip(axes, pilots):
                ax.set_ylim(0.0, top)
                for p in timed:
                    if p.pilot == pilot and float(p.solve_times_ms.max()) > top:
                        ax.text(pos[p.nb], 0.98 * top, f"max {float(p.solve_times_ms.max()):.1f}", ha="center",
                                va="top", fontsize="x-small", gid=f"{p.label}-max")
    # A one-pilot figure is as narrow as 4 in, narrower than the title: wrap it to the width (constrained
    # layout then makes room for every line) instead of letting it run off both edges.
    title_pt = 10.0
    fig.suptitle(_wrap_to_width(("RTI solution time (preparation + feedback) per virtual horizon",
                                 "bars: mean, min, max"), 0.92 * fig.get_figwidth() * 72.0, title_pt),
                 fontsize=title_pt)
    return fig


def _wrap_to_width(parts: Sequence[str], width_pt: float, fontsize_pt: float) -> str:
    """``parts`` joined with ``"; "`` on one line if that is at most ``width_pt`` (points) wide, else one
    part per line, each broken between words where it is still wider.

    Breaking between the parts first keeps a phrase together ("bars: mean, min,
    max" rather than an orphaned "max").  Widths are measured with matplotlib's own
    font metrics at ``fontsize_pt`` (the default font), so the result holds at any
    dpi; a single word wider than the width stays whole on its line.
    """
    from matplotlib.font_manager import FontProperties
    from matplotlib.textpath import text_to_path

    prop = FontProperties(size=fontsize_pt)

    def width(s: str) -> float:
        return text_to_path.get_text_width_height_descent(s, prop, ismath=False)[0]

    one = "; ".join(parts)
    if width(one) <= width_pt:
        return one
    lines: list[str] = []
    for part in parts:
        start = len(lines)
        for word in part.split():
            if len(lines) > start and width(f"{lines[-1]} {word}") <= width_pt:
                lines[-1] = f"{lines[-1]} {word}"
            else:
                lines.append(word)
    return "\n".join(lines)
