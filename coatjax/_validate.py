"""Input checks shared by the public entry points.

Each check raises a ValueError that names the parameter and the range it must lie in, at the
call, before anything reaches JAX. Traced values (inside ``jax.grad``/``jit``) cannot be checked
on the host and are let through untouched, so validation never breaks tracing.
"""
from __future__ import annotations

import math

import jax
import numpy as np


def _concrete(name, value):
    """The value as a NumPy array, or None if it is traced.

    Text and Python containers are refused here, by name: NumPy would turn ``"5"`` into 5.0 and
    ``[1, 2]`` into an array that fails far from the call."""
    if isinstance(value, jax.core.Tracer):
        return None
    if isinstance(value, (str, bytes, list, tuple, dict, set)):
        raise ValueError(f"{name} must be a number, got {type(value).__name__} {value!r}")
    try:
        return np.asarray(value, dtype=float)
    except (TypeError, ValueError):  # placeholders that JAX puts in a PyTree while transforming it
        return None


def positive(name: str, value, *, upper: float = math.inf, inclusive_upper: bool = True):
    """Check ``0 < value <= upper`` (finite) for a scalar or array."""
    v = _concrete(name, value)
    if v is None:
        return value
    bad = ~np.isfinite(v) | (v <= 0) | ((v > upper) if inclusive_upper else (v >= upper))
    if np.any(bad):
        bracket = "]" if inclusive_upper else ")"
        raise ValueError(f"{name} must be a finite number in (0, {upper:g}{bracket}, got {value!r}")
    return value


def in_range(name: str, value, low: float, high: float):
    """Check ``low <= value <= high`` (finite) for a scalar or array."""
    v = _concrete(name, value)
    if v is None:
        return value
    if np.any(~np.isfinite(v) | (v < low) | (v > high)):
        raise ValueError(f"{name} must be a finite number in [{low:g}, {high:g}], got {value!r}")
    return value


def number(name: str, value) -> float:
    """``value`` as a float, or a ValueError naming the parameter (for text read from files and
    dataclass fields that must be plain numbers)."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating, np.ndarray, str)):
        raise ValueError(f"{name} must be a number, got {type(value).__name__} {value!r}")
    try:
        return float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None


def scalar(name: str, value) -> float:
    """``value`` as a float, or a ValueError naming the parameter (before any range check):
    one number, not a bool, an array or text."""
    if isinstance(value, (bool, np.bool_, str, bytes)) or np.ndim(value) != 0:
        raise ValueError(f"{name} must be a single number, got {value!r}")
    try:
        return float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a single number, got {value!r}") from None


def float_array(name: str, value) -> np.ndarray:
    """``value`` as a new float64 array, or a ValueError naming the parameter. A copy, so that
    freezing it (read-only flag) never touches the caller's array."""
    try:
        return np.array(value, dtype=np.float64, copy=True)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name} must be an array of numbers, got {type(value).__name__}: {err}") from None


def choice(name: str, value, allowed):
    if value not in allowed:
        raise ValueError(f"{name} must be one of {sorted(allowed)!r}, got {value!r}")
    return value


def boolean(name: str, value):
    """Check that ``value`` is a bool (NumPy's too): a string such as ``"no"`` is not."""
    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{name} must be True or False, got {value!r}")
    return value
