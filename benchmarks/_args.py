"""argparse types shared by the benchmark scripts.  This module imports nothing heavy: several scripts
set XLA or JAX options in the environment after parsing their flags and before they import jax."""

from __future__ import annotations

import argparse


def int_list(text: str) -> list[int]:
    """The integers of ``A,B,...`` ([] if any is not one); callers check their own ranges."""
    try:
        return [int(x) for x in text.split(",")]
    except ValueError:
        return []


def positive_ints(text: str) -> list[int]:
    """Comma-separated integers >= 1 ("256,1024"), at least one; refused with a message otherwise."""
    vals = int_list(text)
    if not vals or min(vals) < 1:
        raise argparse.ArgumentTypeError(f"takes integers >= 1, comma-separated (got {text!r})")
    return vals
