"""Logging set-up shared by every ``minmpc`` command-line entry point."""

import logging

FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"


def configure(verbose: int = 0, base: int = logging.WARNING) -> None:
    """Log at ``base`` (default WARNING), one level more per ``-v`` (at most two)."""
    logging.basicConfig(level=base - 10 * min(max(verbose, 0), 2), format=FORMAT)
