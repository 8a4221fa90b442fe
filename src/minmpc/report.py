"""``minmpc report``: the paper's Figs 3-6 and a summary table from run directories.

A *run directory* is what ``minmpc scenario run NAME --out DIR`` writes (in
process or ``--sitl``): ``DIR/log.mcap`` (per-step MCAP log, see
:mod:`minmpc.service.runlog`) and ``DIR/summary.json``.  From one or more runs
this module draws, overlaying every run on the same axes (as the paper overlays
its novice and experienced pilots):

* **Fig 3** (:func:`fig_trajectories`): 3-D trajectories among the obstacles,
  the reference dashed, a translucent tube B of radius r around it, the start
  and the goal (the reference's end point at the scenario's ``duration_s``, a
  star); beside it the x-y plan view of the same with tube B's and the
  obstacles' footprints, equal aspect;
* **Fig 4** (:func:`fig_inputs`): the pilot's inputs νʳ (dashed) against the MI
  controller's stage-1 commands (solid): roll φ and pitch θ in degrees, the
  mean of the four rotor speeds less the hover speed, Ω − Ω_hov, in kHz;
* **Fig 5** (:func:`fig_distance_lambda`): left, the distance ‖p − pʳ‖ to the
  reference with r dashed; right, the healthiness index λ;
* **Fig 6** (:func:`fig_rotor_speeds`): the four rotor speeds with the bounds
  Ω̲ and Ω̄ and the four applied torques with ±τ̄ (Table II, from
  :class:`minmpc.model.QuadrotorParams`) dashed;
* a **pilot trend** (:func:`fig_trend`) of per-run skill metrics over the run
  order, drawn when several runs of the same pilot are given;
* a table of the summary figures (:func:`summary_table`).

Frames and units: positions are in the inertial frame {I} of
:mod:`minmpc.model` (z up, "ENU"-like), metres; time in seconds; angles are
logged in radians; rotor speeds in kHz; torques in N·m.

Output (:func:`write_report`): the PNGs ``fig3_trajectories.png``,
``fig4_inputs.png``, ``fig5_distance_lambda.png``, ``fig6_rotor_speeds.png``
(and ``trend.png`` when drawn) and ``report.html`` or ``report.md`` in the
output directory, by default ``FIRST_DIR/report`` (a subfolder, so that a run
directory keeps only what the run wrote at its top level).  ``report.html`` is
self-contained: the PNGs are embedded as base64 ``data:`` URIs (the files are
written as well); ``report.md`` references the PNGs by relative file name.

Figures are plain :class:`matplotlib.figure.Figure` objects drawn on an Agg
canvas: no pyplot, no global backend switch, no display needed.

Where the data come from: the steps from the log; the summary from the log's
summary record, updated with ``summary.json`` (which may carry figures added
after the run, e.g. the SITL run's ``realtime_factor`` or a ``skill`` section);
the scenario (obstacles, full reference, start, goal) from the path the run
recorded (metadata or summary ``scenario_path``), else the logged scenario name
as a built-in scenario, a path, or a TOML file of that name beside the run or in
the working directory, and accepted only if its reference and obstacle
clearances reproduce the logged ones (otherwise a warning naming where it
looked, and the figures show the logged reference without obstacles and say so).
"""

from __future__ import annotations

import argparse
import base64
import html
import logging
import sys
from collections.abc import Callable, Mapping, Sequence
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from matplotlib.figure import Figure

from minmpc.cliconv import EXIT_BAD_INPUT, EXIT_OK, add_common_options, configure_logging, exit_codes_epilog
from minmpc.proto.logschema import NO_OBSTACLES_CLEARANCE_M

from minmpc.figures import (_DPI, _lookup, _number, fig_distance_lambda, fig_inputs, fig_rotor_speeds,
                            fig_trajectories, fig_trend, has_trend, trend_metrics)
from minmpc.rundata import ReportError, RunData, _default_labels, load_run

log = logging.getLogger(__name__)

__all__ = [
    "FIGURE_FILES", "ReportError", "RunData",
    "fig_distance_lambda", "fig_inputs", "fig_rotor_speeds", "fig_trajectories", "fig_trend",
    "has_trend", "load_run", "main", "report_after_run", "summary_table", "trend_metrics", "write_report",
]

FIGURE_FILES = {
    "trajectories": "fig3_trajectories.png",
    "inputs": "fig4_inputs.png",
    "distance_lambda": "fig5_distance_lambda.png",
    "rotor_speeds": "fig6_rotor_speeds.png",
    "trend": "trend.png",
}
"""File name of each figure in the output directory."""

CAPTIONS = {
    "trajectories": "Fig. 3. Trajectories among the obstacles (purple); the reference is dashed, the translucent "
                    "tube is B (radius r) around it, the circle marks the start, the star the goal (reference end "
                    "point). Right: the same from above; hatched obstacles lie wholly above or below the "
                    "reference (their z range is written on them).",
    "inputs": "Fig. 4. Pilot inputs (dashed) and mixed-initiative NMPC stage-1 commands (solid) as a result of "
              "the blending mechanism: roll φ, pitch θ, mean rotor speed less the hover speed, Ω − Ω_hov.",
    "distance_lambda": "Fig. 5. Left: distance between the trajectories and the reference; r is dashed. "
                       "Right: healthiness index λ (the pilot's share of control authority).",
    "rotor_speeds": "Fig. 6. Rotor speeds (left) with the bounds Ω̲ and Ω̄ dashed, applied rotor torques (right) "
                    "with ±τ̄ dashed.",
    "trend": "Pilot trend: per-run skill metrics over the run order (as given on the command line).",
}

_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


# ----------------------------------------------------------------------------- table


def _fmt(v: Any, spec: str) -> str:
    x = _number(v)
    return "–" if x is None else format(x, spec)


def summary_table(runs: Sequence[RunData]) -> list[tuple[str, list[str]]]:
    """Rows (name with unit, one formatted cell per run) of the summary figures.

    Formats: deviations and clearances ``.3f`` m, fractions as percent ``.1f``,
    λ ``.3f``, rotor speeds ``.4f`` kHz, torques ``.4f`` N·m, RTI times ``.2f`` ms.
    """
    def row(name: str, get: Callable[[Mapping[str, Any]], str]) -> tuple[str, list[str]]:
        return name, [get(r.summary) for r in runs]

    def clearance(s: Mapping[str, Any]) -> str:
        v = _number(s.get("min_obstacle_clearance_m"))
        if v is None:
            return "–"
        return "no obstacles" if v >= NO_OBSTACLES_CLEARANCE_M else f"{v:.3f}"

    return [
        ("run", [r.label for r in runs]),
        ("directory", [str(r.run_dir) for r in runs]),
        row("scenario", lambda s: str(s.get("scenario", "–"))),
        row("pilot", lambda s: str(s.get("pilot", "–"))),
        row("mode", lambda s: str(s.get("mode", "–"))),
        row("blend", lambda s: "yes" if s.get("blend") else "no"),
        row("steps", lambda s: str(s.get("steps", "–"))),
        row("duration [s]", lambda s: _fmt(s.get("duration_s"), ".2f")),
        row("tube radius r [m]", lambda s: _fmt(s.get("tube_radius_m"), ".3f")),
        row("max deviation [m]", lambda s: _fmt(s.get("max_deviation_m"), ".3f")),
        row("outside tube [%]", lambda s: _fmt(100.0 * s["fraction_outside_tube"], ".1f")
            if _number(s.get("fraction_outside_tube")) is not None else "–"),
        row("λ mean [-]", lambda s: _fmt(s.get("lambda_mean"), ".3f")),
        row("λ min [-]", lambda s: _fmt(s.get("lambda_min"), ".3f")),
        row("rotor speed max [kHz]", lambda s: _fmt(s.get("rotor_speed_max_khz"), ".4f")),
        row("|τ| max [N·m]", lambda s: _fmt(s.get("torque_abs_max_nm"), ".4f")),
        row("RTI median [ms]", lambda s: _fmt(_lookup(s, "rti_ms.median"), ".2f")),
        row("RTI p99 [ms]", lambda s: _fmt(_lookup(s, "rti_ms.p99"), ".2f")),
        row("min obstacle clearance [m]", clearance),
        row("collided", lambda s: "yes" if s.get("collided") else "no"),
        row("outcome", lambda s: str(s.get("outcome", "–"))),
    ]


# ----------------------------------------------------------------------------- report


def _save_png(fig: Figure, path: Path) -> Path:
    fig.savefig(path, format="png", dpi=_DPI)
    data = path.read_bytes()[:8]
    if data != _PNG_MAGIC:  # pragma: no cover - would be a matplotlib bug
        raise RuntimeError(f"{path}: matplotlib wrote no PNG")
    return path


def _html(title: str, table: list[tuple[str, list[str]]], figures: list[tuple[str, Path]], notes: list[str]) -> str:
    e = html.escape
    head = "".join(f"<th>{e(c)}</th>" for c in table[0][1])
    body = "\n".join("<tr><th>{}</th>{}</tr>".format(e(name), "".join(f"<td>{e(c)}</td>" for c in cells))
                     for name, cells in table[1:])
    figs = []
    for key, path in figures:
        b64 = base64.b64encode(path.read_bytes()).decode("ascii")
        figs.append(f'<figure id="{e(key)}"><img src="data:image/png;base64,{b64}" alt="{e(path.name)}">'
                    f"<figcaption>{e(CAPTIONS[key])} <small>({e(path.name)})</small></figcaption></figure>")
    note_html = "".join(f"<li>{e(n)}</li>" for n in notes)
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>{e(title)}</title>
<style>
body {{ font-family: sans-serif; margin: 2em; max-width: 1200px; }}
table {{ border-collapse: collapse; margin: 1em 0; }}
th, td {{ border: 1px solid #bbb; padding: 0.25em 0.6em; text-align: right; }}
tr > th:first-child {{ text-align: left; }}
figure {{ margin: 2em 0; }} img {{ max-width: 100%; }}
figcaption {{ color: #333; }}
</style></head>
<body>
<h1>{e(title)}</h1>
<p>Frame {{I}}: z up, metres; time in s; rotor speeds in kHz; torques in N·m.</p>
<ul>{note_html}</ul>
<h2>Summary</h2>
<table>
<tr><th>run</th>{head}</tr>
{body}
</table>
<h2>Figures</h2>
{chr(10).join(figs)}
</body></html>
"""


def _markdown(title: str, table: list[tuple[str, list[str]]], figures: list[tuple[str, Path]],
              notes: list[str]) -> str:
    def cell(s: str) -> str:
        return s.replace("|", "\\|")

    lines = [f"# {title}", "", "Frame {I}: z up, metres; time in s; rotor speeds in kHz; torques in N·m.", ""]
    lines += [f"* {n}" for n in notes] + [""]
    lines += ["## Summary", "", "| run | " + " | ".join(cell(c) for c in table[0][1]) + " |",
              "|---|" + "---:|" * len(table[0][1])]
    lines += ["| " + cell(name) + " | " + " | ".join(cell(c) for c in cells) + " |" for name, cells in table[1:]]
    lines += ["", "## Figures", ""]
    for key, path in figures:
        lines += [f"![{path.stem}]({path.name})", "", f"*{CAPTIONS[key]}*", ""]
    return "\n".join(lines)


def write_report(run_dirs: Sequence[Path | str], out_dir: Path | str | None = None,
                 labels: Sequence[str] | None = None, fmt: str = "html",
                 scenario: str | Path | None = None) -> Path:
    """Draw the figures of ``run_dirs`` into ``out_dir`` and write ``report.html`` or ``report.md``.

    ``out_dir`` defaults to ``run_dirs[0]/report`` (created if missing).
    ``labels``: legend names, one per run (default: pilot names, made unique).
    ``fmt``: ``"html"`` (self-contained, PNGs embedded as base64) or ``"md"``
    (PNGs referenced by relative name).  ``scenario``: a built-in name or TOML path
    overriding every log's scenario name.  Returns the report file's path; raises
    :class:`ReportError` on bad input.
    """
    if fmt not in ("html", "md"):
        raise ReportError(f"unknown report format {fmt!r} (html or md)")
    dirs = [Path(d) for d in run_dirs]
    if not dirs:
        raise ReportError("no run directory given")
    if labels is not None and len(labels) != len(dirs):
        raise ReportError(f"{len(labels)} labels for {len(dirs)} run directories: give one --label per run")
    runs = [load_run(d, scenario=scenario) for d in dirs]
    names = list(labels) if labels is not None else _default_labels(runs)
    runs = [r.with_label(n) for r, n in zip(runs, names)]

    if out_dir is None:
        out = runs[0].run_dir / "report"
    else:
        out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ReportError(f"{out}: cannot create the output directory ({exc})") from exc

    builders: list[tuple[str, Callable[[Sequence[RunData]], Figure]]] = [
        ("trajectories", fig_trajectories), ("inputs", fig_inputs),
        ("distance_lambda", fig_distance_lambda), ("rotor_speeds", fig_rotor_speeds)]
    if has_trend(runs):
        builders.append(("trend", fig_trend))
    figures: list[tuple[str, Path]] = []
    for key, build in builders:
        fig = build(runs)
        figures.append((key, _save_png(fig, out / FIGURE_FILES[key])))

    notes = [f"{r.label}: {r.run_dir} ({r.n_steps} steps, scenario "
             f"{r.scenario_name or '?'}{'' if r.scenario is not None else ' - not resolved: no obstacles drawn'})"
             for r in runs]
    notes.append(f"generated {datetime.now(timezone.utc).isoformat(timespec='seconds')}")
    title = "minmpc report: " + ", ".join(r.label for r in runs)
    table = summary_table(runs)
    if fmt == "html":
        path = out / "report.html"
        path.write_text(_html(title, table, figures, notes), encoding="utf-8")
    else:
        path = out / "report.md"
        path.write_text(_markdown(title, table, figures, notes), encoding="utf-8")
    log.info("report of %d run(s) written to %s", len(runs), path)
    return path


def report_after_run(out_dir: Path) -> Path | None:
    """The report of one finished run, into ``out_dir/report``; None (and a warning) if it fails.

    Meant for the end of ``minmpc scenario run``: a plotting problem must not turn
    a successful run into a failed command, so every ``Exception`` is logged, not raised.
    """
    try:
        return write_report([Path(out_dir)], Path(out_dir) / "report")
    except Exception as exc:  # noqa: BLE001 - see docstring
        log.warning("no report for %s: %s: %s", out_dir, type(exc).__name__, exc)
        return None


# ----------------------------------------------------------------------------- CLI


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="minmpc report",
        description="Draw the paper's Figs 3-6 (trajectories among obstacles with the reference, tube B, start "
                    "and goal, in 3-D and from above; pilot inputs vs MI commands; distance to the reference with "
                    "r and λ; rotor speeds and torques with their bounds), a pilot trend when several runs of "
                    "one pilot are given, and a summary table, from run directories written by 'minmpc scenario "
                    "run NAME --out DIR'. Several runs are overlaid. Units: positions m (frame {I}, z up), time "
                    "s, angles deg in the plots (rad in the log), rotor speeds kHz, torques N·m, solver times ms.",
        epilog=exit_codes_epilog(
            EXIT_OK, EXIT_BAD_INPUT,
            say={EXIT_OK: "report written", EXIT_BAD_INPUT: "bad input (missing directory, no or unreadable "
                 "log.mcap, a cut run without summary, an --out that cannot be written), one line on stderr"},
            extra="Example: minmpc report runs/novice runs/experienced --label novice experienced --out "
                  "runs/compare"))
    p.add_argument("dirs", nargs="+", metavar="DIR",
                   help="run directory holding log.mcap (and summary.json), or a .mcap file")
    p.add_argument("--out", default=None,
                   help="output directory for the PNGs and the report (default: FIRST_DIR/report)")
    p.add_argument("--label", nargs="+", action="extend", default=None, metavar="NAME",
                   help="legend name of each run, one per DIR in order (default: the summary's pilot names, "
                        "made unique with scenario or directory names)")
    p.add_argument("--format", choices=("html", "md"), default="html",
                   help="html: one self-contained report.html with the PNGs embedded (default); "
                        "md: report.md referencing the PNGs by relative name")
    p.add_argument("--scenario", default=None,
                   help="scenario (built-in name or TOML file) to draw obstacles and reference from, instead of "
                        "the one each log records (its scenario_path, else its scenario name)")
    add_common_options(p)
    return p


def main(argv: list[str] | None = None) -> int:
    """``minmpc report DIR [DIR ...]``; returns the exit code (0 written, 2 bad input)."""
    args = build_parser().parse_args(argv)
    configure_logging(args)
    try:
        path = write_report(args.dirs, args.out, labels=args.label, fmt=args.format, scenario=args.scenario)
    except ReportError as exc:
        print(f"minmpc report: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    print(f"wrote {path}")
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
