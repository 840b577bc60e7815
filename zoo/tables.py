"""The zoo's tables: one CSV writer and one Markdown table, for every script that writes or prints rows.

A row is a mapping column -> value. :func:`write_csv` writes rows atomically (a reader sees the old file or
the whole new one); :func:`markdown_table` formats them for ``docs/`` and the terminal.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from sb3_maddpgk.common.save_util import atomic_write_text


def columns_of(rows: Sequence[Mapping[str, Any]]) -> list[str]:
    """Every key of the rows, in the order they first appear."""
    return list(dict.fromkeys(key for row in rows for key in row))


def write_csv(path: str | Path, rows: Sequence[Mapping[str, Any]], columns: Sequence[str] | None = None) -> Path:
    """Write ``rows`` as CSV to ``path`` atomically, creating its folder.

    :param columns: the columns, in order (default: :func:`columns_of` the rows); a row's other keys are left
        out, a missing or None value is an empty cell
    """
    columns = list(columns) if columns is not None else columns_of(rows)
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=columns, lineterminator="\n")
    writer.writeheader()
    writer.writerows({key: "" if row.get(key) is None else row[key] for key in columns} for row in rows)
    return atomic_write_text(path, text.getvalue())


def format_cell(value: Any) -> str:
    """A float to three significant digits (two decimals from 10 on), anything else as ``str``."""
    if isinstance(value, float):
        return "nan" if math.isnan(value) else f"{value:.3g}" if abs(value) < 10 else f"{value:.2f}"
    return str(value)


def dims_label(dims: Any) -> str:
    """A run's ``critic_input_dims`` (each group's critic input width) as a table cell: ``"adversary:40 agent:69"``."""
    if isinstance(dims, Mapping):
        return " ".join(f"{group}:{width}" for group, width in dims.items())
    return "" if dims is None else str(dims)


def markdown_table(
    rows: Sequence[Mapping[str, Any]], columns: Sequence[str] | None = None, headers: Sequence[str] | None = None
) -> str:
    """``rows`` as a Markdown table, cells by :func:`format_cell` (a missing value is an empty cell, ``|`` is
    escaped, a line break becomes a space).

    :param columns: the columns, in order (default: :func:`columns_of` the rows)
    :param headers: the header line's names of the columns (default: the columns)
    """
    columns = list(columns) if columns is not None else columns_of(rows)
    headers = list(headers) if headers is not None else columns
    if len(headers) != len(columns):
        raise ValueError(f"headers {headers} must name the {len(columns)} columns {columns}")
    lines = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in columns) + "|"]
    # A "|" would end its cell and a line break its row: an error message in a cell may hold either.
    cells = [
        [format_cell(row.get(column, "")).replace("|", "\\|").replace("\n", " ") for column in columns] for row in rows
    ]
    lines += ["| " + " | ".join(row) + " |" for row in cells]
    return "\n".join(lines)
