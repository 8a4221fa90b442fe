"""The conventions every ``minmpc`` command line shares: exit codes, output paths, plain help text.

Standard library only, so that a command's ``--help`` and its argument errors cost no numerics, and
so that every floor's command line may use it (the simulator's and the service's too: it is core, not
an application, in ``tests/test_layers.py``).

Exit codes, the same for every subcommand: :data:`EXIT_OK` 0 success; :data:`EXIT_RUN_FAILED` 1 a run
that ended badly (a failed process, an interrupt, a recorder that failed); :data:`EXIT_BAD_INPUT` 2 bad
input (an option, a scenario, an output path), always reported as one line on stderr;
:data:`EXIT_COLLIDED` 3 the vehicle collided (``minmpc sim``, ``minmpc service --exit-with-sim``,
``minmpc scenario run``); :data:`EXIT_TIMEOUT` 4 a peer never came or fell silent (``minmpc sim``).
Each command's ``--help`` ends with the codes it can return (:func:`exit_codes_epilog`).

Common options, the same words on every subcommand (:func:`add_common_options`, :func:`configure_logging`):
``-v/--verbose`` (count: one level more log output each, at most two) and ``-q/--quiet`` (warnings and
errors only, no progress lines).  Progress lines (the first JIT compile, a soak's minute) are INFO records
of the loggers in :data:`PROGRESS_LOGGERS`, shown by default and hidden by ``-q``.
"""

from __future__ import annotations

import argparse
import logging
import os
import re
import textwrap
from pathlib import Path
from typing import Any

__all__ = ["EXIT_BAD_INPUT", "EXIT_COLLIDED", "EXIT_OK", "EXIT_RUN_FAILED", "EXIT_TIMEOUT", "PROGRESS_LOGGERS",
           "OutputPathError", "add_common_options", "configure_logging", "exit_codes_epilog", "log_level",
           "output_dir", "output_file", "plain_text"]

EXIT_OK = 0
EXIT_RUN_FAILED = 1
EXIT_BAD_INPUT = 2
EXIT_COLLIDED = 3
EXIT_TIMEOUT = 4

EXIT_MEANINGS = {
    EXIT_OK: "success",
    EXIT_RUN_FAILED: "the run failed (a process died, interrupted)",
    EXIT_BAD_INPUT: "bad input (an option, a scenario, a path), one line on stderr",
    EXIT_COLLIDED: "the vehicle collided",
    EXIT_TIMEOUT: "timeout (no peer, or it fell silent)",
}
"""The default words for each exit code in ``--help``; a command may say more of its own case."""

PROGRESS_LOGGERS = ("minmpc.jitcache", "minmpc.soak")
"""Loggers whose INFO records are progress lines: shown at the default level, hidden by ``-q``."""

LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"


def exit_codes_epilog(*codes: int, say: dict[int, str] | None = None, extra: str = "") -> str:
    """``--help``'s last paragraph: "Exit codes: 0 success, 2 bad input (...)" for ``codes`` (default 0, 1,
    2), each in :data:`EXIT_MEANINGS`' words unless ``say`` has the command's own; ``extra`` follows."""
    words = {**EXIT_MEANINGS, **(say or {})}
    text = "Exit codes: " + ", ".join(f"{c} {words[c]}" for c in (codes or (EXIT_OK, EXIT_RUN_FAILED,
                                                                             EXIT_BAD_INPUT))) + "."
    # wrapped here too, for the parsers whose RawDescriptionHelpFormatter prints the epilog as it is
    return textwrap.fill(f"{text}  {extra}" if extra else text, width=78)


def add_common_options(parser: argparse.ArgumentParser, *, inherit: bool = False, base: int = logging.WARNING) -> None:
    """``-v/--verbose`` and ``-q/--quiet`` on ``parser``, the same words on every command.  ``inherit``: a
    subcommand's copy that leaves a value given before the subcommand alone (``minmpc -v scenario run``
    and ``minmpc scenario run ... -v`` both count).  ``base``: the command's default log level, for the help."""
    default: dict[str, Any] = {"default": argparse.SUPPRESS} if inherit else {}
    more = {logging.INFO: "DEBUG", logging.WARNING: "INFO, -vv DEBUG"}.get(base, "DEBUG")
    group = parser.add_argument_group("common options")
    group.add_argument("-v", "--verbose", action="count", **({"default": 0} | default),
                       help=f"more log output on stderr (-v {more})")
    group.add_argument("-q", "--quiet", action="store_true", **({"default": False} | default),
                       help="warnings and errors only, no progress lines")


def log_level(args: argparse.Namespace, base: int = logging.WARNING) -> int:
    """The root log level ``-v``/``-q`` ask for: ``base`` one level lower per ``-v`` (at most DEBUG), at
    least WARNING with ``-q``."""
    if getattr(args, "quiet", False):
        return max(base, logging.WARNING)
    return max(logging.DEBUG, base - 10 * int(getattr(args, "verbose", 0) or 0))


def configure_logging(args: argparse.Namespace, base: int = logging.WARNING) -> int:
    """Log to stderr at :func:`log_level`; progress lines (:data:`PROGRESS_LOGGERS`) at INFO unless
    ``-q``.  Returns the root level."""
    level = log_level(args, base)
    logging.basicConfig(level=level, format=LOG_FORMAT)
    for name in PROGRESS_LOGGERS:
        logging.getLogger(name).setLevel(logging.WARNING if getattr(args, "quiet", False) else min(level,
                                                                                                    logging.INFO))
    return level


class OutputPathError(OSError):
    """An ``--out`` path that cannot be written (exists as a file, under a file, not permitted)."""


def output_dir(arg: str, option: str = "--out") -> Path:
    """The directory ``arg``, created if needed; :class:`OutputPathError` saying why not in one line."""
    path = Path(arg)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise OutputPathError(f"{option} {arg}: exists and is not a directory") from None
    except OSError as exc:
        raise OutputPathError(f"{option} {arg}: cannot create the directory ({exc.strerror})") from None
    if not path.is_dir():
        raise OutputPathError(f"{option} {arg}: not a directory")
    if not os.access(path, os.W_OK):
        raise OutputPathError(f"{option} {arg}: not writable")
    return path


def output_file(arg: str, option: str = "--out") -> Path:
    """The file ``arg`` to be written: its directory made (:func:`output_dir`), itself not a directory."""
    path = Path(arg)
    output_dir(str(path.parent), option)
    if path.is_dir():
        raise OutputPathError(f"{option} {arg}: is a directory")
    return path


_ROLE = re.compile(r":(?:py:)?(?:func|meth|class|mod|data|attr|obj|exc|const):`~?([^`]+)`")


def plain_text(doc: str | None, paragraphs: int | None = None) -> str:
    """A module docstring as ``--help`` shows it: Sphinx roles (``:func:`x```) and literals (````x````)
    as plain words, at most ``paragraphs`` paragraphs (None: all)."""
    text = _ROLE.sub(lambda m: m.group(1).rsplit(".", 1)[-1] if m.group(0).find("~") >= 0 else m.group(1),
                     doc or "")
    text = text.replace("``", "")
    if paragraphs is not None:
        text = "\n\n".join(re.split(r"\n\s*\n", text.strip())[:paragraphs])
    return text.strip() + "\n"


SCENARIO_HELP = "scenario TOML file, or a built-in name (see 'minmpc scenario list')"


def add_scenario_arguments(parser: argparse.ArgumentParser, default: str | None = None) -> None:
    """The scenario as every command that flies one takes it: positional or ``--scenario``, the same
    value (:func:`scenario_argument` reads it and refuses two that differ)."""
    tail = f"; default {default}" if default else ""
    parser.add_argument("scenario", nargs="?", default=None, metavar="SCENARIO", help=SCENARIO_HELP + tail)
    parser.add_argument("--scenario", dest="scenario_option", default=None, metavar="SCENARIO",
                        help="the same as the positional SCENARIO (either spelling)")
    parser.set_defaults(scenario_default=default)


def scenario_argument(parser: argparse.ArgumentParser, args: argparse.Namespace) -> str:
    """The scenario given positionally or by ``--scenario`` (else the default); exits 2 through
    ``parser.error`` when both are given and differ, or when none is given and there is no default."""
    pos, opt = args.scenario, args.scenario_option
    if pos is not None and opt is not None and pos != opt:
        parser.error(f"the scenario is given twice and differs: {pos!r} and --scenario {opt!r}")
    chosen = pos if pos is not None else opt if opt is not None else args.scenario_default
    if chosen is None:
        parser.error("a scenario is needed: SCENARIO or --scenario SCENARIO (see 'minmpc scenario list')")
    args.scenario = chosen
    return chosen


_PY_NAME = re.compile(r"^(?:[A-Z]\w*|run_\w+)\.?(\w*):?\s")


def in_option_terms(parser: argparse.ArgumentParser, message: str, rename: dict[str, str] | None = None) -> str:
    """``message`` with a leading Python name (``SimSettings.steps must be ...``, ``SweepSpec.nb: ...``) put
    as the command line's option (``--steps must be ...``) when ``parser`` has it: the field's name with
    dashes, or ``rename[field]``.  Other messages are returned as they are."""
    m = _PY_NAME.match(message)
    if m is None or not m.group(1):
        return message
    option = (rename or {}).get(m.group(1), "--" + m.group(1).replace("_", "-"))
    if option not in parser._option_string_actions:
        return message
    return option + message[m.end(1):]


def delay_ms(text: str) -> float:
    """argparse type of ``--inject-solver-delay-ms``: a number of ms in [0, 1000] (OcpSettings.inject_delay_s's
    [0, 1] s, said in the option's unit before any setting is built)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number of ms: {text!r}") from None
    if not (value == value and 0.0 <= value <= 1000.0):
        raise argparse.ArgumentTypeError(f"must be in [0, 1000] ms, got {text}")
    return value
