import csv

import pytest

from zoo import seed_table


def test_seed_table_writes_every_evaluation_beside_the_floors(tmp_path, capsys):
    out = tmp_path / "seeds.csv"
    argv = ["--seeds", "0", "1", "--chunk", "200", "--chunks", "2", "--episodes", "2", "--out", str(out)]
    assert seed_table.main(argv) == 0
    with open(out) as f:
        rows = list(csv.DictReader(f))
    assert [(r["seed"], r["steps"], r["policy"]) for r in rows] == [
        (s, steps, policy)
        for s in ("0", "1")
        for steps, policy in (("0", "no-op"), ("0", "random"), ("200", "maddpgk_k2"), ("400", "maddpgk_k2"))
    ]
    assert {r["episodes"] for r in rows} == {"2"}
    table = capsys.readouterr().out
    assert "| seed | no-op | random | 200 steps | 400 steps |" in table and "| mean |" in table


def test_the_table_means_are_over_seeds():
    rows = [
        {"seed": s, "steps": steps, "policy": p, "return_mean": v}
        for s, noop, rand, trained in ((0, -70.0, -80.0, -60.0), (1, -76.0, -84.0, -50.0))
        for steps, p, v in ((0, "no-op", noop), (0, "random", rand), (1000, "maddpgk_k2", trained))
    ]
    assert seed_table.markdown(rows, k=2).splitlines()[-1] == "| mean | -73.0 | -82.0 | -55.0 |"


def test_bad_arguments_are_named(capsys):
    with pytest.raises(SystemExit):
        seed_table.main(["--chunk", "0"])
    assert "--chunk must be >= 1, got 0" in capsys.readouterr().err
