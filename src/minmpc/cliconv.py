"""The conventions every ``minmpc`` command line shares: exit codes, output paths, plain help text.

Standard library only, so that a command's ``--help`` and its argument errors cost no numerics.

Exit codes, the same for every subcommand: :data:`EXIT_OK` 0 success; :data:`EXIT_RUN_FAILED` 1 a run
that ended badly (a collision, a failed process, an interrupt); :data:`EXIT_BAD_INPUT` 2 bad input (an
option, a scenario, an output path), always reported as one line on stderr.  ``minmpc sim`` adds 3
(collision) and 4 (timeout), which its ``--help`` states.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

__all__ = ["EXIT_BAD_INPUT", "EXIT_OK", "EXIT_RUN_FAILED", "OutputPathError", "output_dir", "output_file",
           "plain_text"]

EXIT_OK = 0
EXIT_RUN_FAILED = 1
EXIT_BAD_INPUT = 2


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
