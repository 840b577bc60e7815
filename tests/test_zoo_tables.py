import csv

import pytest

from zoo import tables


def test_write_csv_takes_every_column_in_order_and_writes_none_as_empty(tmp_path):
    rows = [{"algo": "maddpgk", "seed": 0, "return": -1.5}, {"algo": "maddpg", "error": "diverged", "seed": None}]
    path = tables.write_csv(tmp_path / "results" / "runs.csv", rows)
    assert path == tmp_path / "results" / "runs.csv"
    with open(path, newline="") as f:
        assert list(csv.reader(f)) == [
            ["algo", "seed", "return", "error"],
            ["maddpgk", "0", "-1.5", ""],
            ["maddpg", "", "", "diverged"],
        ]
    # Atomic: no temporary file is left beside it.
    assert [p.name for p in path.parent.iterdir()] == ["runs.csv"]


def test_write_csv_with_columns_keeps_only_those(tmp_path):
    path = tables.write_csv(tmp_path / "t.csv", [{"a": 1, "b": 2, "c": 3}], columns=["c", "a"])
    assert path.read_text() == "c,a\n3,1\n"


def test_markdown_table_formats_floats_and_leaves_missing_cells_empty():
    rows = [{"n": 3, "seconds": 0.012345, "return": -25.004}, {"n": 5, "seconds": float("nan")}]
    assert tables.markdown_table(rows).splitlines() == [
        "| n | seconds | return |",
        "|---|---|---|",
        "| 3 | 0.0123 | -25.00 |",
        "| 5 | nan |  |",
    ]
    assert tables.markdown_table(rows, ["n"], ["agents"]).splitlines()[0] == "| agents |"
    with pytest.raises(ValueError, match=r"headers \['a', 'b'\] must name the 1 columns \['n'\]"):
        tables.markdown_table(rows, ["n"], ["a", "b"])


def test_markdown_table_escapes_pipes_and_line_breaks_in_cells():
    rows = [{"error": "TypeError: expected int | None\nhint", "n": 3}]
    assert tables.markdown_table(rows).splitlines() == [
        "| error | n |",
        "|---|---|",
        "| TypeError: expected int \\| None hint | 3 |",
    ]
