"""Argument checks shared by the library and the zoo: one rule per kind of value, one wording per error."""

from __future__ import annotations

from typing import Any

import numpy as np


def one_line(message: BaseException | str) -> str:
    """A message (an error's) on one line: line breaks and other unprintable characters escaped as ``repr``
    writes them (other libraries' messages quote names raw; a usage error is one line)."""
    return repr(str(message))[1:-1]


def check_int(name: str, value: Any, minimum: int = 1, *, allow_none: bool = False) -> int | None:
    """``value`` as an ``int`` if it is an integer (not a bool) ``>= minimum`` (or None where allowed).

    :raises ValueError: naming ``name``, the value and what was expected
    """
    if value is None and allow_none:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}{' or None' if allow_none else ''}, got {value!r}")
    return int(value)
