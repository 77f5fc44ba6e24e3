"""Small input checks shared by the validators (NumPy, outside jit)."""

from __future__ import annotations

from typing import Any

import jax
import numpy as np


def np_value(x: Any) -> np.ndarray:
    return np.asarray(jax.device_get(x))


def check_shape(name: str, x: Any, shape: tuple[int, ...], batch: tuple[int, ...]) -> None:
    got = tuple(np.shape(x))
    want = batch + shape
    if got != want:
        raise ValueError(f"{name} has shape {got}, expected {want}" + (" (batch axis first)" if batch else ""))


def check_finite(name: str, x: Any) -> None:
    if not np.all(np.isfinite(np_value(x))):
        raise ValueError(f"{name} must be finite (contains NaN or inf)")
