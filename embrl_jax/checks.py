"""Argument and config validation, written once: every config, filter, buffer and task checks through here.

Each check raises ``ValueError`` with a message that names the argument or
field (``where``) and the value it got, and returns the value normalized
(``int`` for counts, ``float`` for numbers). Integers are Python or NumPy
integers, never ``bool``; numbers are Python or NumPy reals, never ``bool``.
Public, because the task package (``envs``) checks its constants with it too.

>>> positive_int("TrainConfig.batch_size", 16)
16
>>> positive_int("num_particles", 0)
Traceback (most recent call last):
    ...
ValueError: num_particles must be a positive int, got 0
"""

from __future__ import annotations

import math

import jax
import numpy as np


def is_int(value) -> bool:
    """Whether ``value`` is a Python or NumPy integer (``bool`` is not)."""
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool)


def is_number(value) -> bool:
    """Whether ``value`` is a Python or NumPy real number (``bool`` is not)."""
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)


def is_concrete(x) -> bool:
    """Whether ``x`` has a value now (not a tracer inside ``jit``/``vmap``/``grad``)."""
    return not isinstance(x, jax.core.Tracer)


def int_at_least(where: str, value, minimum: int) -> int:
    """``value`` as an ``int``; ``ValueError`` unless it is an integer ``>= minimum``."""
    if not is_int(value) or value < minimum:
        kind = {0: "a non-negative int", 1: "a positive int"}.get(minimum, f"an int >= {minimum}")
        raise ValueError(f"{where} must be {kind}, got {value!r}")
    return int(value)


def positive_int(where: str, value) -> int:
    """``int_at_least(where, value, 1)``."""
    return int_at_least(where, value, 1)


def boolean(where: str, value) -> bool:
    """``value``; ``ValueError`` unless it is a Python ``bool`` (a static switch: not a NumPy or traced one)."""
    if not isinstance(value, bool):
        raise ValueError(f"{where} must be a bool, got {value!r}")
    return value


def choice(where: str, value, allowed) -> None:
    """``ValueError`` unless ``value`` is one of ``allowed``."""
    if value not in allowed:
        raise ValueError(f"{where} must be one of {tuple(allowed)}, got {value!r}")


def number_in(where: str, value, low: float, high: float, low_open: bool = False, high_open: bool = False,
              finite: bool = True) -> float:
    """``value`` as a ``float``; ``ValueError`` unless it is a (finite) number in the interval."""
    ok = is_number(value) and not math.isnan(float(value)) and (not finite or math.isfinite(float(value)))
    if ok:
        x = float(value)
        ok = (x > low if low_open else x >= low) and (x < high if high_open else x <= high)
    if not ok:
        kind = "a finite number" if finite else "a number"
        interval = f"{'(' if low_open else '['}{low}, {high}{')' if high_open else ']'}"
        raise ValueError(f"{where} must be {kind} in {interval}, got {value!r}")
    return float(value)


def optional_positive_number(where: str, value) -> float | None:
    """``None``, or ``value`` as a ``float``; ``ValueError`` unless it is a finite number ``> 0``.

    >>> optional_positive_number("outlier_threshold", 25)
    25.0
    >>> optional_positive_number("outlier_threshold", 0.0)
    Traceback (most recent call last):
        ...
    ValueError: outlier_threshold must be None or a finite number > 0 (a Python float: it is static), got 0.0
    """
    if value is None:
        return None
    if not (is_number(value) and math.isfinite(float(value)) and float(value) > 0.0):
        raise ValueError(f"{where} must be None or a finite number > 0 (a Python float: it is static), got {value!r}")
    return float(value)
