"""The command line ``minmpc sweep``: its options, the table it prints and :func:`main`, on the engine of
:mod:`minmpc.sweep` (which writes the outputs of :mod:`minmpc.sweepout`); its help is :data:`DESCRIPTION`.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path

from minmpc.adversary import ADVERSARY_GRID
from minmpc.cliconv import (EXIT_BAD_INPUT, EXIT_OK, EXIT_RUN_FAILED, add_common_options, configure_logging,
                            exit_codes_epilog, in_option_terms, plain_text)
from minmpc.pilot import PILOT_PROFILES
from minmpc.safety import SAFETY_MODES
from minmpc.sim.scenario import add_rotor_factor_option
from minmpc.sweep import (DEFAULT_NB, DEFAULT_PILOTS, DEFAULT_SCENARIO, HORIZON_N, MAX_INJECTED_DELAY_MS,
                          TARGET_DEVIATION_OVER_R, TARGET_FRACTION_OUTSIDE, SweepError, SweepResult, SweepSpec,
                          _import_distributed, run_sweep)

__all__ = ["DESCRIPTION", "build_parser", "main"]

DESCRIPTION = """\
``minmpc sweep`` — a grid of runs over arenas, pilots, N_b and solver delays, with Fig. 7 and the grid figure.

The grid is arenas × pilots × N_b × injected solver delays (default: the
``helix-novice`` arena, pilots novice and experienced, N_b ∈ {1, 5, 10, 20,
30, 40, 50}, no delay).  A pilot is an emulated profile (novice, experienced)
or an adversarial pilot of :mod:`minmpc.adversary` by name (``bang-bang@3``:
kind and seed; ``input-loss``).  Each grid point is its arena's scenario with
``[blender].virtual_horizon = N_b`` and that pilot (everything else
unchanged), flown by :func:`minmpc.inproc.run_scenario_inproc` with
``inject_solver_delay_s`` = the delay (fault injection: every RTI feedback
that much slower) into ``DIR/[<arena>/]<pilot>-nb<N_b>[-delay<ms>ms]/``
(the arena folder only with several arenas; ``summary.json``, ``log.mcap``, and
``solve_times_ms.npy``: the per-step RTI solution time prep + feedback, ms,
shape (steps,)).

``--safety-modes M,...`` adds the safety layer as an axis (:mod:`minmpc.safety`:
``blend-only`` = the paper, ``tube``, ``taper``; folder suffix ``-<mode>``).

``--sitl-pilots P,...``: those pilots' points on every arena (every delay) also run
as real-time SITL (``minmpc.sitl``: simulator, service and pilot processes,
wall clock, the service's 15 ms deadline whatever ``--no-deadline`` says) into
``...-sitl/``, one at a time after the in-process points (each needs the
machine's cores to itself).  The SITL pilot process reads the variant's
scenario file, written beside the run as ``scenario.toml``.

The points run in parallel on a local process pool (default: one worker per
CPU) or, with ``--scheduler ADDRESS``, on a running Dask cluster.  At the end
``DIR/sweep.csv`` and ``DIR/sweep.json`` hold one row per point,
``DIR/fig7_solve_times.png`` is the paper's Fig. 7 (violin plots of the
solution times per N_b, one panel per pilot, central bars at the means) and
``DIR/grid_deviation_clearance.png`` shows max deviation / r and minimum
obstacle clearance per pilot, one column per arena, against the targets
(deviation ≤ 1.1 r, clearance > 0).

Reproducibility: with ``--no-deadline`` (deadline ∞) a run does not depend on
the machine's speed, so the local pool, a Dask cluster and a direct
``minmpc scenario run`` give the same summary numbers except the wall-clock
timings (:data:`TIMING_KEYS`).  With the default deadline (the scenario's,
else Δt = 15 ms) a slow step applies the previous stage-1 input (paper IV.D),
so results then depend on how loaded the machine is — note that parallel
points compete for the same cores and their solution times include that.

Exit codes: 0 when every point ran (collisions and missed targets are
results, shown in the table and listed under it), 1 if any point failed or
the sweep was interrupted, 2 on bad arguments.
"""
"""``minmpc sweep --help`` (Sphinx roles as plain words): the grid, its folders, back ends and outputs as
the user sees them (until issue 16 the docstring of :mod:`minmpc.sweep`)."""


def _int_list(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None


def _str_list(text: str) -> tuple[str, ...]:
    return tuple(v.strip() for v in text.split(",") if v.strip())


def _pilot_list(text: str) -> tuple[str, ...]:
    """``--pilots``: names, the word ``adversaries`` standing for :data:`minmpc.adversary.ADVERSARY_GRID`."""
    out: list[str] = []
    for v in _str_list(text):
        out += ADVERSARY_GRID if v == "adversaries" else [v]
    return tuple(dict.fromkeys(out))


def _float_list(text: str) -> tuple[float, ...]:
    try:
        return tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="minmpc sweep", description=plain_text(DESCRIPTION), formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=exit_codes_epilog(EXIT_OK, EXIT_RUN_FAILED, EXIT_BAD_INPUT, say={
            EXIT_OK: "every point ran (collisions and missed targets are in the table, not the code)",
            EXIT_RUN_FAILED: "a point failed, the sweep failed, or Ctrl-C"}))
    p.add_argument("--scenario", type=_str_list, default=(DEFAULT_SCENARIO,),
                   help=f"base scenarios (the arena axis), comma-separated TOML files or built-in names "
                        f"(default {DEFAULT_SCENARIO}; e.g. helix-novice,eight-climb,helix-cw-shaft); "
                        "their pilot and [blender].virtual_horizon are replaced per point")
    p.add_argument("--nb", type=_int_list, default=DEFAULT_NB,
                   help=f"virtual horizons N_b, comma-separated intervals of Δt = 15 ms, each in 1..N={HORIZON_N} "
                        f"(default {','.join(map(str, DEFAULT_NB))})")
    p.add_argument("--pilots", type=_pilot_list, default=DEFAULT_PILOTS,
                   help=f"pilots, comma-separated: emulated ({','.join(PILOT_PROFILES)}) or adversarial "
                        f"(<kind>[@<seed>], kinds toward-obstacles, bang-bang, random, thrust-swing, thrust-cut, "
                        f"frozen; or input-loss); 'adversaries' = the issue-15 set {','.join(ADVERSARY_GRID)} "
                        f"(default {','.join(DEFAULT_PILOTS)})")
    p.add_argument("--delays-ms", type=_float_list, default=(0.0,),
                   help="solver fault injection: every RTI feedback this many ms slower, comma-separated, "
                        f"each in [0, {MAX_INJECTED_DELAY_MS:g}] (default 0 = none)")
    p.add_argument("--sitl-pilots", type=_pilot_list, default=(),
                   help="pilots (from --pilots) whose points also run as real-time SITL, one at a "
                        "time after the in-process points (default none)")
    p.add_argument("--latency-compensation", action="store_true",
                   help="the real-time SITL points' service with --latency-compensation (see minmpc service "
                        "--help; default off)")
    p.add_argument("--safety-modes", type=_str_list, default=(),
                   help=f"safety layers to fly every point with, comma-separated, from {','.join(SAFETY_MODES)} "
                        "(blend-only = the paper's blending alone; default: each scenario's [safety], itself "
                        "blend-only by default)")
    p.add_argument("--steps", type=int, default=None,
                   help="15 ms controller steps per run (default: the scenario's duration, 1333 = 20 s)")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                   help=f"local process-pool size (default os.cpu_count() = {os.cpu_count()}; "
                        "ignored with --scheduler)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="run on a Dask cluster, e.g. tcp://127.0.0.1:8786 (needs minmpc[cluster]; default: "
                        "local pool); only 127.0.0.1/localhost unless --allow-remote")
    p.add_argument("--allow-remote", action="store_true",
                   help="accept a non-loopback scheduler (its workers must see --out and the scenario "
                        "at the same paths)")
    p.add_argument("--no-deadline", action="store_true",
                   help="deadline ∞: no RTI step counts as an overrun, so runs are reproducible "
                        "(default: the scenario's deadline, else Δt = 15 ms)")
    add_rotor_factor_option(p)
    add_common_options(p)  # -q: also no progress bar (it is off anyway when stderr is not a TTY)
    p.add_argument("--out", required=True, metavar="DIR",
                   help="sweep directory: DIR/[<arena>/]<pilot>-nb<N_b>[-delay<ms>ms][-sitl]/ (the arena folder "
                        "with several arenas), sweep.csv, sweep.json, fig7_solve_times.png, "
                        "grid_deviation_clearance.png")
    return p


def _fmt(v: object, spec: str) -> str:
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, spec)


def _print_table(result: SweepResult) -> None:
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    arenas = ", ".join(a.stem for a in result.spec.all_arenas)
    table = Table(title=f"minmpc sweep: {arenas}, {len(result.points)} points, {result.wall_s:.1f} s wall")
    for name in ("arena", "pilot", "N_b", "safety", "delay [ms]", "mode", "outcome", "max dev [m]", "dev / r",
                 "outside tube [%]", "min clearance [m]", "λ mean", "RTI median [ms]", "RTI p99 [ms]", "collided",
                 "wall [s]"):
        # escape: rich would read "[m]" or "[ms]" as markup tags and drop the units
        text = name in ("arena", "pilot", "outcome", "mode", "safety")
        # names and outcomes stay whole on a narrow terminal; the numeric headers may wrap instead
        table.add_column(escape(name), justify="left" if text else "right", no_wrap=text,
                         min_width=11 if text else None)
    for p in result.points:
        r = p.row()
        frac = r["fraction_outside_tube"]
        table.add_row(p.arena, p.pilot, str(p.nb), r["safety_mode"] or "-", f"{p.delay_ms:g}", p.mode, p.outcome.value,
                      _fmt(r["max_deviation_m"], ".3f"), _fmt(r["max_deviation_over_r"], ".2f"),
                      _fmt(None if frac is None else 100 * frac, ".1f"), _fmt(r["min_obstacle_clearance_m"], ".3f"),
                      _fmt(r["lambda_mean"], ".3f"),
                      _fmt(r["rti_median_ms"], ".2f"), _fmt(r["rti_p99_ms"], ".2f"),
                      "-" if r["collided"] is None else ("yes" if r["collided"] else "no"), _fmt(p.wall_s, ".1f"))
    console = Console()
    if not console.is_terminal:
        console = Console(width=210)  # a pipe gets 80 columns by default, too narrow for sixteen columns
    console.print(table)
    for p in result.failed:
        console.print(f"failed: pilot={p.pilot} N_b={p.nb}: {p.error}", markup=False, highlight=False)
    console.print(_targets_line(result), markup=False, highlight=False)


def _targets_line(result: SweepResult) -> str:
    """The grid's verdict in one line: met by every point, missed by some (named), and how many points did
    not run (failed, interrupted: no verdict of theirs; a grid whose points all failed met nothing)."""
    misses = result.misses
    ran = sum(1 for p in result.points if p.summary)
    head = (f"targets (0 collisions, max deviation <= {TARGET_DEVIATION_OVER_R} r, <= "
            f"{100 * TARGET_FRACTION_OUTSIDE:g} % outside B): ")
    not_ran = len(result.points) - ran
    if not ran:
        return head + f"no point ran ({not_ran} did not)"
    tail = f"; {not_ran} of {len(result.points)} points did not run" if not_ran else ""
    if misses:
        return head + f"missed by {len(misses)} of {ran}: " + ", ".join(p.label for p in misses) + tail
    return head + ("met by every point" if not not_ran else f"met by the {ran} points that ran") + tail


SPEC_OPTIONS = {"arenas": "--scenario", "out_dir": "--out", "deadline": "--no-deadline"}
"""SweepSpec's fields whose option is not the field's name with dashes (bad input is said in the option's name)."""


def main(argv: list[str] | None = None) -> int:
    """``minmpc sweep``: 0 if every point ran, 1 if any failed or Ctrl-C, 2 on bad arguments."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse exits 2 on bad arguments and 0 for --help
        return int(exc.code or 0)
    from minmpc.sim.scenario import resolve_scenario

    configure_logging(args)
    try:
        if not args.scenario:
            raise ValueError("--scenario must name at least one scenario")
        arenas = [resolve_scenario(a) for a in args.scenario]
        spec = SweepSpec(scenario=arenas[0], arenas=tuple(arenas[1:]), out_dir=Path(args.out), nb=args.nb,
                         pilots=args.pilots, steps=args.steps, deadline=not args.no_deadline,
                         workers=args.workers, scheduler=args.scheduler, allow_remote=args.allow_remote,
                         rotor_factor=args.rotor_factor, delays_ms=args.delays_ms, sitl_pilots=args.sitl_pilots,
                         safety_modes=args.safety_modes, latency_compensation=args.latency_compensation)
    except ValueError as exc:
        print(f"minmpc sweep: {in_option_terms(parser, str(exc), SPEC_OPTIONS)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if spec.scheduler:
        try:
            _import_distributed()  # lazily: the cluster extra is optional
        except SweepError as exc:
            print(f"minmpc sweep: {exc}", file=sys.stderr)
            return 2
    try:
        result = run_sweep(spec, progress=not args.quiet)
    except SweepError as exc:
        print(f"minmpc sweep: {exc}", file=sys.stderr)
        return 1
    _print_table(result)
    return 0 if result.ok else 1


if __name__ == "__main__":
    sys.exit(main())
