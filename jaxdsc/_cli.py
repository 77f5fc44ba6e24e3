"""Helpers shared by the command-line tools: argparse ``type=`` checks (clear messages, finite
values) and the machine facts a run records."""

from __future__ import annotations

import argparse
import math
import platform


def cpu_model() -> str:
    """The CPU's model name (from /proc/cpuinfo where there is one, else what ``platform`` knows):
    wall times mean little without it."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _number(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None


def positive_float(text: str) -> float:
    """A finite float > 0."""
    x = _number(text)
    if not math.isfinite(x) or x <= 0:
        raise argparse.ArgumentTypeError(f"must be a finite number > 0 (got {text!r})")
    return x


def nonneg_float(text: str) -> float:
    """A finite float >= 0."""
    x = _number(text)
    if not math.isfinite(x) or x < 0:
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0 (got {text!r})")
    return x


def int_at_least(lo: int):  # noqa: ANN201
    """An argparse type: an integer >= ``lo``."""
    def parse(text: str) -> int:
        try:
            x = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
        if x < lo:
            raise argparse.ArgumentTypeError(f"must be an integer >= {lo} (got {text!r})")
        return x

    return parse


positive_int = int_at_least(1)  # an integer >= 1
