"""argparse types shared by the subcommands (a bad value is argparse's one-line usage error, exit 2)."""

from __future__ import annotations

import argparse
import math


def positive_int(text: str) -> int:
    """An integer >= 1."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {v}")
    return v


def tolerances_nm(text: str) -> list[float]:
    """Comma-separated positive numbers (settling bands in nanometres)."""
    try:
        vals = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers in nm (e.g. 3,5,10), got {text!r}") from None
    if not vals or any(not (v > 0 and math.isfinite(v)) for v in vals):
        raise argparse.ArgumentTypeError(f"tolerances must be positive numbers in nm, got {text!r}")
    return vals


def positive_number(text: str) -> float:
    """A finite number > 0."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not (v > 0 and math.isfinite(v)):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return v


def nonzero_number(text: str) -> float:
    """A finite number other than 0 (a scale factor of either sign)."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a finite non-zero number, got {text!r}") from None
    if not (math.isfinite(v) and v != 0):
        raise argparse.ArgumentTypeError(f"expected a finite non-zero number, got {text!r}")
    return v


def number_list(text: str) -> list[float]:
    """Comma-separated finite numbers (grid axes), e.g. ``-0.5,0,1``."""
    try:
        vals = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None
    if not vals or any(not math.isfinite(v) for v in vals):
        raise argparse.ArgumentTypeError(f"expected comma-separated finite numbers, got {text!r}")
    return vals
