"""What a setting accepts as a number: the predicates every settings dataclass shares.

A bool is never a number here (``True`` is an ``int`` in Python, but
``horizon = true`` in a scenario is a mistake, not 1).
"""

from __future__ import annotations

import numpy as np

__all__ = ["is_real", "is_integer", "is_integral"]

_BOOLS = (bool, np.bool_)


def is_real(v) -> bool:
    """Whether ``v`` is a finite real number (a bool is not).

    Parameters
    ----------
    v : object
        The value.

    Returns
    -------
    bool
    """
    return (isinstance(v, (int, float, np.integer, np.floating))
            and not isinstance(v, _BOOLS) and bool(np.isfinite(v)))


def is_integer(v) -> bool:
    """Whether ``v`` is of an integer type (a bool is not; ``3.0`` is not either).

    Parameters
    ----------
    v : object
        The value.

    Returns
    -------
    bool
    """
    return isinstance(v, (int, np.integer)) and not isinstance(v, _BOOLS)


def is_integral(v) -> bool:
    """Whether ``v`` is a real number with an integer value (``3`` and ``3.0``; a bool is not).

    Parameters
    ----------
    v : object
        The value.

    Returns
    -------
    bool
    """
    return is_real(v) and float(v).is_integer()
