"""What every ``hyplan`` subcommand's parser shares: the one-line error and the integer
argument types (so that the subcommands' own modules, e.g. :mod:`hyplan.calibrate`, need
not import :mod:`hyplan.cli`, which imports them)."""

from __future__ import annotations

import argparse

__all__ = ["CliError", "bounded_int", "non_negative_int", "positive_int"]


class CliError(Exception):
    """A bad input, reported as one line with exit status ``status``."""

    def __init__(self, message: str, status: int = 2) -> None:
        super().__init__(message)
        self.status = status


def bounded_int(text: str, low: int) -> int:
    """``text`` as an integer >= ``low``; argparse's error naming it otherwise."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < low:
        kind = "a positive integer" if low == 1 else f"an integer >= {low}"
        raise argparse.ArgumentTypeError(f"must be {kind}, got {value}")
    return value


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    return bounded_int(text, 1)


def non_negative_int(text: str) -> int:
    """argparse type: an integer >= 0."""
    return bounded_int(text, 0)
