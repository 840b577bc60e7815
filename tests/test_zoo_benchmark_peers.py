import csv
import sys

import pytest

from zoo.benchmark import peers

RESULTS = {
    "bare": [1000.0, 900.0, 1100.0],
    "maddpgk": [300.0, 100.0, 200.0],
    "maddpg": [150.0, 150.0, 150.0],
    "agilerl": [100.0, 100.0, 50.0],
}


def by_method(rows):
    return {row["method"]: row for row in rows}


def test_missing_agilerl_exits_with_the_install_command(monkeypatch):
    monkeypatch.setitem(sys.modules, "agilerl", None)  # import agilerl... raises ImportError
    monkeypatch.setitem(sys.modules, "agilerl.algorithms", None)
    with pytest.raises(SystemExit) as exit_info:
        peers.main(["--agents", "3", "--repeats", "1"])
    message = str(exit_info.value.code)
    assert 'pip install "sb3-maddpgk[peers]"' in message
    assert "pip install torch==2.13.0 first" in message
    assert "constraints-peers.txt" in message


@pytest.mark.parametrize(
    "argv, named",
    [(["--agents", "1"], "--agents"), (["--agents", "3", "3"], "--agents"), (["--repeats", "0"], "--repeats")],
)
def test_bad_arguments_exit_before_anything_runs(argv, named, monkeypatch, capsys):
    monkeypatch.setattr(peers, "require_agilerl", lambda: pytest.fail("ran past the argument checks"))
    with pytest.raises(SystemExit) as exit_info:
        peers.main(argv)
    assert exit_info.value.code == 2
    assert named in capsys.readouterr().err


def test_ratios_to_agilerl_are_taken_per_round():
    rows = by_method(peers.rows_for(3, RESULTS))
    # per round 3, 1, 4: median 3 (the ratio of the medians would be 200 / 100 = 2)
    assert rows["maddpgk"]["ratio_to_agilerl"] == 3.0
    assert (rows["maddpgk"]["ratio_min"], rows["maddpgk"]["ratio_max"]) == (1.0, 4.0)
    assert rows["maddpg"]["ratio_to_agilerl"] == 1.5
    assert (rows["agilerl"]["steps_per_s"], rows["agilerl"]["min"], rows["agilerl"]["max"]) == (100.0, 50.0, 100.0)


def test_verdict_is_pass_from_twice_agilerl_on():
    rows = by_method(peers.rows_for(9, RESULTS))
    assert (rows["maddpgk"]["verdict"], rows["maddpg"]["verdict"]) == ("PASS", "FAIL")
    assert peers.verdict(2.0) == "PASS" and peers.verdict(1.99) == "FAIL"
    assert "ratio_to_agilerl" not in rows["bare"] and "verdict" not in rows["agilerl"]


def test_rows_refuse_missing_methods_and_unequal_rounds():
    with pytest.raises(ValueError, match="agilerl"):
        peers.rows_for(3, {key: value for key, value in RESULTS.items() if key != "agilerl"})
    with pytest.raises(ValueError, match="same non-zero number of rounds"):
        peers.rows_for(3, {**RESULTS, "bare": [1000.0]})


def test_printed_line_names_ratio_and_verdict():
    rows = by_method(peers.rows_for(3, RESULTS))
    line = peers.format_row(rows["maddpgk"])
    assert line.startswith("N=  3  ours, MADDPG-K k=2")
    assert "200 steps/s (100-300)" in line
    assert "ours/AgileRL 3.00 (min 1.00, max 4.00)  goal >= 2x: PASS" in line
    assert "ours/AgileRL" not in peers.format_row(rows["bare"])


def test_csv_and_png_hold_every_method_at_every_n(tmp_path):
    rows = peers.rows_for(3, RESULTS) + peers.rows_for(9, RESULTS)
    path = tmp_path / "peers.csv"
    peers.write_csv(path, rows)
    with open(path) as f:
        read = list(csv.DictReader(f))
    assert [(row["n_agents"], row["method"]) for row in read] == [
        (n, method) for n in ("3", "9") for method in ("bare", "maddpgk", "maddpg", "agilerl")
    ]
    assert read[1]["verdict"] == "PASS" and read[0]["verdict"] == ""
    png = peers.plot(rows, str(tmp_path / "peers.png"), "machine: test")
    with open(png, "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"


def test_one_tiny_round_of_each_side(monkeypatch):
    pytest.importorskip("agilerl.algorithms")
    small = {**peers.SETTINGS, "batch_size": 32, "buffer_size": 1000, "learning_starts": 40, "train_freq": 10}
    monkeypatch.setattr(peers, "SETTINGS", small)
    peer = peers.warmed_up_agilerl(3)
    assert peer.steps == 240 and len(peer.memory) == 240
    results = peers.measure(3, steps=20, repeats=1)
    assert set(results) == {"bare", *peers.METHODS}
    assert all(len(values) == 1 and values[0] > 0 for values in results.values())
