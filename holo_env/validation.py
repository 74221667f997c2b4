"""The number checks every config (and the action wrappers) share: one wording for every message.

A config field fails with ``ValueError`` naming ``Owner.field``, the valid range and the value, so
that a bad value stops at ``gym.make`` instead of deep in a reset or a step.
"""

from __future__ import annotations

import math
import numbers

import numpy as np


def is_real(value) -> bool:
    """A real number (Python or numpy), not a bool (``True`` is an int to Python, not a quantity)."""
    return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))


def is_finite_real(value) -> bool:
    """``is_real`` and finite."""
    return is_real(value) and math.isfinite(value)


def _bound(value: float, label: str | None) -> str:
    return label if label is not None else f"{value:g}"


def check_real(owner: str, name: str, value, low: float = -math.inf, high: float = math.inf, *,
               low_open: bool = False, high_open: bool = False, unit: str = "", hint: str = "",
               low_label: str | None = None, high_label: str | None = None) -> None:
    """Raise ``ValueError`` naming ``owner.name``, the value and the valid range unless ``value`` is a
    finite real number in it (``[low, high]``, ends open where asked; an infinite end is open)."""
    ok = is_finite_real(value) and (value > low if low_open else value >= low) \
        and (value < high if high_open else value <= high)
    if not ok:
        interval = (f"{'(' if low_open or math.isinf(low) else '['}{_bound(low, low_label)}, "
                    f"{_bound(high, high_label)}{')' if high_open or math.isinf(high) else ']'}")
        raise ValueError(f"{owner}.{name} must be a finite number in {interval}{' ' + unit if unit else ''}, "
                         f"got {value!r}{'; ' + hint if hint else ''}")


def check_int(owner: str, name: str, value, low: int, high: int, unit: str = "") -> None:
    """Like ``check_real`` for an integer field (a Python or numpy int, not a bool or a float)."""
    if not (isinstance(value, numbers.Integral) and not isinstance(value, (bool, np.bool_)) and low <= value <= high):
        raise ValueError(f"{owner}.{name} must be an int in [{low}, {high}]{' ' + unit if unit else ''}, "
                         f"got {value!r}")


def check_choice(owner: str, name: str, value, choices) -> None:
    """Raise ``ValueError`` naming ``owner.name``, the choices and the value unless ``value`` is one of ``choices``."""
    if value not in choices:
        raise ValueError(f"{owner}.{name} must be one of {choices}, got {value!r}")
