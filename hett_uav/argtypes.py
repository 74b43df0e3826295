"""argparse types that refuse a bad number with a message naming what was expected (no torch import)."""

from __future__ import annotations

import argparse
import math


def checked(cast, ok, what: str):
    """An argparse type: `cast` the text, then refuse it unless `ok(value)`, naming `what` it expects."""
    def convert(text: str):
        try:
            value = cast(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if not ok(value):
            raise argparse.ArgumentTypeError(f"expected {what}, got {value}")
        return value

    return convert


positive_int = checked(int, lambda v: v >= 1, "a positive integer")
non_negative_int = checked(int, lambda v: v >= 0, "an integer >= 0")
positive_float = checked(float, lambda v: v > 0 and math.isfinite(v), "a positive number")
non_negative_float = checked(float, lambda v: v >= 0 and math.isfinite(v), "a number >= 0")
share = checked(float, lambda v: 0 <= v < 1, "a fraction in [0, 1)")
