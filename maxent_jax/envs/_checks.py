"""Argument checks shared by the grid environments (NumPy only, as they are)."""

from __future__ import annotations

import numpy as np


def check_int(name, value, lo):
    """``value`` as an int, which must be >= ``lo`` (a bool is not an int here)."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < lo:
        raise ValueError(f"{name} must be an int >= {lo}, got {value!r}")
    return int(value)


def check_prob(name, value):
    """``value`` as a float in [0, 1]."""
    if not isinstance(value, (int, float, np.floating)) or not 0.0 <= float(value) <= 1.0:
        raise ValueError(f"{name} must be a probability in [0, 1], got {value!r}")
    return float(value)
