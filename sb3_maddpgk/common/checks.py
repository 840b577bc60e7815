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


def non_finite_message(what: str, values: np.ndarray, agents: Any = None) -> str | None:
    """None if ``values`` is all finite, else what is wrong, naming ``what``, how many values are NaN or inf and
    the first one's place: its env copy and agent for arrays laid out ``[n_envs, n_agents, ...]`` (``agents``:
    their names), its index otherwise."""
    values = np.asarray(values)
    if values.dtype.kind not in "fc":
        return None
    finite = np.isfinite(values)
    if finite.all():
        return None
    bad = np.argwhere(~finite)
    first = tuple(int(i) for i in bad[0])
    place = f"at index {first}"
    if agents is not None and values.ndim >= 2:
        place = f"in env copy {first[0]}, agent {agents[first[1]]!r}" + (
            f", column {first[2]}" if len(first) > 2 else ""
        )
    n_nan = int(np.isnan(values).sum())
    return f"{what} holds {n_nan} NaN and {len(bad) - n_nan} inf of {values.size} values, the first {place}"


def check_fraction(name: str, value: Any, low_open: bool = False) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (0 <= value <= 1):
        raise ValueError(f"{name} must be a number in [0, 1], got {value!r}")
    if low_open and value == 0:
        raise ValueError(f"{name} must be in (0, 1], got {value!r}")


def check_train_freq(train_freq: Any) -> int | tuple[int, str]:
    """SB3's forms: ``n`` (steps) or ``(n, "step" | "episode")`` (a list too, as YAML writes it)."""
    if isinstance(train_freq, (tuple, list)):
        if len(train_freq) != 2 or train_freq[1] not in ("step", "episode"):
            raise ValueError(f'train_freq must be an int or (n, "step" | "episode"), got {train_freq!r}')
        return check_int("train_freq[0]", train_freq[0]), train_freq[1]
    return check_int("train_freq", train_freq)


def check_number(name: str, value: Any, *, positive: bool = False, allow_none: bool = False) -> Any:
    """``value`` if it is a number ``>= 0`` (``> 0`` where ``positive``), or None where allowed.

    :raises ValueError: naming ``name``, the value and what was expected
    """
    if value is None and allow_none:
        return None
    if not isinstance(value, (int, float)) or (value <= 0 if positive else value < 0):
        what = "a positive number" if positive else "a non-negative number"
        raise ValueError(f"{name} must be {what}{' or None' if allow_none else ''}, got {value!r}")
    return value


def check_flag(name: str, value: Any) -> bool:
    """``value`` as a ``bool`` if it is one (NumPy's included).

    :raises TypeError: naming ``name`` and the value
    """
    if not isinstance(value, (bool, np.bool_)):
        raise TypeError(f"{name} must be True or False, got {value!r}")
    return bool(value)
