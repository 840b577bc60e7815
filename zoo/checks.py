"""Checks of the values the zoo's scripts are given, beyond :mod:`sb3_maddpgk.common.checks`."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from sb3_maddpgk.common.checks import check_int


def check_ints(name: str, values: Any, minimum: int = 0) -> list[int]:
    """``values`` as a list if it is a non-empty list of distinct integers ``>= minimum`` (seeds, sizes).

    :raises ValueError: naming ``name``, the offending value and what was expected
    """
    if isinstance(values, (str, bytes)) or not isinstance(values, Sequence) or not values:
        raise ValueError(f"{name} must be a non-empty list of integers, got {values!r}")
    for value in values:
        try:
            check_int(name, value, minimum)
        except ValueError:
            raise ValueError(f"{name} must be integers >= {minimum}, got {value!r} in {list(values)}") from None
    if len(set(values)) != len(values):
        raise ValueError(f"{name} repeats a value: {list(values)}")
    return [int(value) for value in values]
