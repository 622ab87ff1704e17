"""Argument types and the parser class of every subcommand: an option error is one line that names the
option and what it expects, never the whole usage (``--help`` has that)."""

from __future__ import annotations

import argparse
import sys
from typing import NoReturn

#: SUMO's ``--seed`` is a C int: 0 .. 2**31 - 1.
SEED_MAX = 2**31 - 1


class OneLineParser(argparse.ArgumentParser):
    """``error`` prints ``attnimp CMD: error: argument --opt: ... (see attnimp CMD --help)`` and exits 2."""

    def error(self, message: str) -> NoReturn:
        print(f"{self.prog}: error: {message} (see {self.prog} --help)", file=sys.stderr)
        sys.exit(2)


def seed(text: str) -> int:
    """A simulation seed: an integer SUMO accepts (0 .. 2**31 - 1)."""
    try:
        v = int(str(text), 10)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer seed in 0..{SEED_MAX}, got {text!r}") from None
    if not 0 <= v <= SEED_MAX:
        raise argparse.ArgumentTypeError(f"expected an integer seed in 0..{SEED_MAX} (SUMO's range), got {v}")
    return v


def share(text: str) -> float:
    """A share in [0, 1]."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a share in [0, 1], got {text!r}") from None
    if not 0.0 <= v <= 1.0:
        raise argparse.ArgumentTypeError(f"expected a share in [0, 1], got {v:g}")
    return v


def _int_at_least(text: str, low: int, what: str) -> int:
    try:
        v = int(str(text), 10)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a {what} integer, got {text!r}") from None
    if v < low:
        raise argparse.ArgumentTypeError(f"expected a {what} integer, got {v}")
    return v


def positive_int(text: str) -> int:
    """An integer >= 1."""
    return _int_at_least(text, 1, "positive")


def non_negative_int(text: str) -> int:
    """An integer >= 0."""
    return _int_at_least(text, 0, "non-negative")
