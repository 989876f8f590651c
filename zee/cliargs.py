"""argparse types for the numbers zee's commands take: a bad value is a usage error that names it."""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable

__all__ = ["integer_between", "non_negative", "positive"]


def _finite(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    return value if math.isfinite(value) else math.nan


def positive(text: str) -> float:
    """A finite number > 0 (a rate, a period, a size)."""
    value = _finite(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return value


def non_negative(text: str) -> float:
    """A finite number >= 0."""
    value = _finite(text)
    if not value >= 0:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}")
    return value


def integer_between(low: int, high: int, what: str) -> Callable[[str], int]:
    """An integer in [low, high]; ``what`` names it in the error (e.g. "a TCP port")."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = low - 1
        if not low <= value <= high:
            raise argparse.ArgumentTypeError(f"expected {what} {low}-{high}, got {text!r}")
        return value

    return parse
