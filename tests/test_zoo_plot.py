import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
from stable_baselines3.common.monitor import LoadMonitorResultsError

from zoo.plots import drawing, load, plot, statistics
from zoo.runs import load_monitor

# 2 algorithms x 3 seeds on simple_spread_v4 N=3: 40 episodes of 25 steps (1000 steps), episode i
# returning -100 + slope * i + (seed - 1), slope 2 for maddpgk and 0.5 for maddpg. maddpgk's runs have a
# config.yml (k=2); maddpg's are known by their names only.
FIXTURES = Path(__file__).parent / "fixtures" / "monitor_logs"


@pytest.fixture(scope="module")
def runs():
    return load.find_runs(FIXTURES, ["maddpgk", "maddpg"])


@pytest.fixture(scope="module")
def curves(runs):
    # Ten bins of 100 steps: bin b holds episodes 4b .. 4b+3.
    return {curve.algo: curve for curve in statistics.learning_curves(runs, bins=10, n_resamples=500)}


def write_monitor(path, rows, t_start=0.0):
    lines = ["#" + json.dumps({"t_start": t_start, "env_id": "simple_spread_v4"}), "r,l,t"]
    path.write_text("\n".join([*lines, *(",".join(map(str, row)) for row in rows)]) + "\n")


def test_load_monitor_reads_the_sb3_format():
    data = load_monitor(FIXTURES / "maddpgk" / "simple_spread_v4_N3_s0" / "monitor.csv")
    assert set(data) == {"r", "l", "t"}
    assert data["r"][:3].tolist() == [-101.0, -99.0, -97.0]
    assert data["l"].sum() == 1000 and data["t"][0] == pytest.approx(0.1)


def test_load_monitor_orders_the_files_of_a_folder_by_time(tmp_path):
    write_monitor(tmp_path / "0.monitor.csv", [(1, 25, 1.0), (3, 25, 3.0)], t_start=100.0)
    write_monitor(tmp_path / "1.monitor.csv", [(2, 25, 1.0)], t_start=101.0)
    data = load_monitor(tmp_path)
    assert data["r"].tolist() == [1, 2, 3]
    assert data["t"].tolist() == [1.0, 2.0, 3.0]


def test_load_monitor_drops_a_half_written_last_line(tmp_path):
    path = tmp_path / "monitor.csv"
    write_monitor(path, [(1, 25, 1.0)])
    with open(path, "a") as f:
        f.write("2,2")
    assert load_monitor(path)["r"].tolist() == [1.0]


def test_load_monitor_rejects_what_is_not_a_monitor_file(tmp_path):
    with pytest.raises(LoadMonitorResultsError, match="No monitor file"):
        load_monitor(tmp_path)
    (tmp_path / "monitor.csv").write_text("r,l,t\n1,2,3\n")
    with pytest.raises(LoadMonitorResultsError, match="first line must be"):
        load_monitor(tmp_path)
    (tmp_path / "monitor.csv").write_text('#{"t_start": 0}\nr,t\n1,3\n')
    with pytest.raises(LoadMonitorResultsError, match=r"lacks the columns \['l'\]"):
        load_monitor(tmp_path)


def test_runs_are_known_by_config_or_name(runs):
    assert [(run.label, run.env_id, run.group, run.seed) for run in runs] == [
        ("maddpgk (k=2)", "simple_spread_v4", "N3", 0),
        ("maddpgk (k=2)", "simple_spread_v4", "N3", 1),
        ("maddpgk (k=2)", "simple_spread_v4", "N3", 2),
        ("maddpg", "simple_spread_v4", "N3", 0),
        ("maddpg", "simple_spread_v4", "N3", 1),
        ("maddpg", "simple_spread_v4", "N3", 2),
    ]
    assert runs[0].x[-1] == 1000
    assert load.find_runs(FIXTURES, ["maddpg"], envs=["simple_tag_v4"]) == []


def test_curve_is_the_seed_mean_on_the_grid_inside_its_interval(curves):
    curve = curves["maddpgk"]
    assert curve.n_seeds == 3 and curve.seeds == [0, 1, 2]
    assert curve.steps.tolist() == [100.0 * (b + 1) for b in range(10)]
    # bin b: the mean of episodes 4b .. 4b+3 over seeds, -100 + 2 (4b + 1.5)
    np.testing.assert_allclose(curve.mean, [-97.0 + 8 * b for b in range(10)])
    np.testing.assert_allclose(curve.per_seed[0], curve.mean - 1)
    assert np.all(curve.low <= curve.mean) and np.all(curve.mean <= curve.high)
    assert np.all(curve.high - curve.low > 0) and np.all(curve.low >= curve.mean - 1)
    assert np.all(curve.high <= curve.mean + 1)


def test_final_table_by_hand(curves):
    rows = {row["algo"]: row for row in statistics.final_table(list(curves.values()), threshold=-60, n_resamples=500)}
    # the last 10%: episodes 36 .. 39, mean -100 + slope * 37.5 (+ seed - 1)
    assert rows["maddpgk"]["final_mean"] == pytest.approx(-25.0)
    assert -26.0 <= rows["maddpgk"]["final_low"] <= -25.0 <= rows["maddpgk"]["final_high"] <= -24.0
    assert rows["maddpg"]["final_mean"] == pytest.approx(-81.25)
    # -97 + 8b >= -60 first at b = 5, whose bin ends at step 600; maddpg tops out at -81.25
    assert rows["maddpgk"]["steps_to_threshold"] == 600.0
    assert rows["maddpg"]["steps_to_threshold"] is None
    table = statistics.final_markdown(list(rows.values()))
    assert "| simple_spread_v4 | N3 | maddpgk (k=2) | 3 | -25.00 [" in table
    assert "steps to -60" in table and "not reached" in table


def test_empty_bins_keep_the_last_mean_and_the_grid_ends_at_the_shortest_seed():
    long = load.RunCurve("maddpgk", "simple_spread_v4", "", 0, [10, 50, 100], [1.0, 2.0, 3.0])
    short = load.RunCurve("maddpgk", "simple_spread_v4", "", 1, [10, 80], [5.0, 7.0])
    (curve,) = statistics.learning_curves([long, short], bins=8)
    assert curve.steps.tolist() == [10.0 * (b + 1) for b in range(8)]
    assert curve.per_seed[0].tolist() == [1, 1, 1, 1, 2, 2, 2, 2]
    assert curve.per_seed[1].tolist() == [5, 5, 5, 5, 5, 5, 5, 7]


def test_one_seed_has_a_band_of_no_width():
    run = load.RunCurve("maddpg", "simple_spread_v4", "", 0, [25, 50], [-3.0, -1.0])
    (curve,) = statistics.learning_curves([run], bins=2)
    assert curve.low.tolist() == curve.mean.tolist() == curve.high.tolist() == [-3.0, -1.0]


def test_cli_writes_png_and_csvs(tmp_path, capsys):
    out, csv_path = tmp_path / "results" / "spread.png", tmp_path / "results" / "spread.csv"
    argv = ["-f", str(FIXTURES), "--algos", "maddpgk", "maddpg", "--envs", "simple_spread_v4", "--bins", "10"]
    argv += ["--out", str(out), "--csv", str(csv_path), "--threshold", "-60", "--n-resamples", "200"]
    assert plot.main(argv) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with open(csv_path) as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == list(statistics.CURVE_COLUMNS)
    assert len(rows) == 2 * 10
    first = next(row for row in rows if row["algo"] == "maddpgk")
    assert (first["group"], float(first["step"]), float(first["mean"]), first["n_seeds"]) == ("N3", 100.0, -97.0, "3")
    with open(tmp_path / "results" / "spread_final.csv") as f:
        table = {row["algo"]: row for row in csv.DictReader(f)}
    assert float(table["maddpgk"]["steps_to_threshold"]) == 600 and table["maddpg"]["steps_to_threshold"] == ""
    assert "not reached" in capsys.readouterr().out


def test_runs_of_an_older_mpe2_still_plot(tmp_path):
    # A run folder named by mpe2 1.1.1's id, without a config.yml: known by its name.
    old = tmp_path / "maddpg" / "simple_spread_v3_N3_s0"
    old.mkdir(parents=True)
    write_monitor(old / "monitor.csv", [(-90.0 + i, 25, i) for i in range(8)])
    (run,) = load.find_runs(tmp_path, ["maddpg"], envs=[plot.env_filter("mpe/simple_spread-v3")])
    assert (run.env_id, run.group, run.seed) == ("simple_spread_v3", "N3", 0)
    assert plot.env_filter("mpe/simple_spread-v4") == "simple_spread_v4"
    with pytest.raises(Exception, match="Unknown environment 'simple_nothing_v1'"):
        plot.env_filter("simple_nothing_v1")


def test_x_must_be_known():
    with pytest.raises(ValueError, match=r"x must be one of \['steps', 'episodes', 'time'\]"):
        load.load_run(FIXTURES / "maddpg" / "simple_spread_v4_N3_s0", "maddpg", x="updates")


def test_panels_come_in_the_order_asked_with_the_columns_asked():
    runs = [
        load.RunCurve("maddpgk", "simple_spread_v4", group, 0, [25, 50], [-3.0, -1.0])
        for group in ("N3", "N5", "N3 bounded obs", "N5 bounded obs")
    ]
    curves = statistics.learning_curves(runs, bins=2)
    order = [("simple_spread_v4", "N3"), ("simple_spread_v4", "N5"), ("simple_spread_v4", "N3 bounded obs")]
    figure = drawing.curves_figure(curves, panels=order, ncols=2)
    axes = [ax for ax in figure.axes if ax.get_visible()]
    assert [ax.get_title() for ax in axes] == [
        "simple_spread_v4 N3",
        "simple_spread_v4 N5",
        "simple_spread_v4 N3 bounded obs",
        "simple_spread_v4 N5 bounded obs",  # not asked for: after the others
    ]
    assert axes[1].get_subplotspec().colspan.start == 1 and axes[2].get_subplotspec().rowspan.start == 1
    assert [ax.get_title() for ax in drawing.curves_figure(curves).axes[:2]] == [
        "simple_spread_v4 N3",
        "simple_spread_v4 N3 bounded obs",
    ]
    with pytest.raises(ValueError, match="ncols must be an integer >= 1 or None, got 0"):
        drawing.curves_figure(curves, ncols=0)


def write_run(folder, algo, seed, timesteps=None, results=None, k=2):
    """A run of 8 training episodes of 25 steps returning -90 + i + seed, and evaluations when given."""
    path = folder / algo / f"simple_spread_v4_N3_s{seed}"
    path.mkdir(parents=True)
    write_monitor(path / "monitor.csv", [(-90.0 + i + seed, 25, i) for i in range(8)])
    (path / "config.yml").write_text(
        f"env: simple_spread_v4\nseed: {seed}\nenv_kwargs:\n  N: 3\nhyperparams:\n  k: {k}\n"
    )
    if timesteps is not None:
        np.savez(path / "evaluations.npz", timesteps=np.asarray(timesteps), results=np.asarray(results))
    return path


# Two seeds evaluated at 50, 100, 150 steps on two episodes each.
EVALUATIONS = {
    0: [[-60.0, -58.0], [-40.0, -44.0], [-30.0, -20.0]],
    1: [[-62.0, -64.0], [-50.0, -46.0], [-24.0, -22.0]],
}


@pytest.fixture
def evaluated(tmp_path):
    for seed, results in EVALUATIONS.items():
        write_run(tmp_path, "maddpgk", seed, [50, 100, 150], results)
    return tmp_path


def test_evaluation_curve_is_the_mean_of_each_evaluations_episodes(evaluated):
    runs = [load.load_evaluations(run.path, run.algo) for run in load.find_runs(evaluated, ["maddpgk"])]
    assert runs[0].x.tolist() == [50.0, 100.0, 150.0] and runs[0].returns.tolist() == [-59.0, -42.0, -25.0]
    (curve,) = statistics.evaluation_curves(runs, n_resamples=200)
    assert (curve.source, curve.label, curve.group, curve.seeds) == ("evaluations", "maddpgk (k=2)", "N3", [0, 1])
    assert curve.steps.tolist() == [50.0, 100.0, 150.0]
    np.testing.assert_allclose(curve.per_seed, [[-59.0, -42.0, -25.0], [-63.0, -48.0, -23.0]])
    np.testing.assert_allclose(curve.mean, [-61.0, -45.0, -24.0])
    assert np.all(curve.low <= curve.mean) and np.all(curve.mean <= curve.high)
    assert np.all(curve.low >= curve.per_seed.min(axis=0)) and np.all(curve.high <= curve.per_seed.max(axis=0))


def test_final_table_of_evaluations_is_the_last_evaluation(evaluated):
    runs = [load.load_evaluations(run.path, run.algo) for run in load.find_runs(evaluated, ["maddpgk"])]
    curves = statistics.evaluation_curves(runs, n_resamples=200)
    (row,) = statistics.final_table(curves, threshold=-50, n_resamples=200)
    assert row["final_mean"] == pytest.approx(-24.0)
    assert -25.0 <= row["final_low"] <= -24.0 <= row["final_high"] <= -23.0
    # the mean crosses -50 first at the second evaluation
    assert row["steps_to_threshold"] == 100.0
    table = statistics.final_markdown([row], source="evaluations")
    assert "last evaluation (95% CI)" in table and "| maddpgk (k=2) | 2 | -24.00 [" in table
    with pytest.raises(ValueError, match=r"source must be one of \['evaluations', 'training'\], got 'eval'"):
        statistics.final_markdown([row], source="eval")


def test_evaluations_are_aligned_on_the_shared_timesteps_or_refused(tmp_path):
    early = write_run(tmp_path, "maddpgk", 0, [50, 100, 150], EVALUATIONS[0])
    late = write_run(tmp_path, "maddpgk", 1, [100, 150, 200], [[-1.0, -3.0], [-5.0, -7.0], [0.0, 0.0]])
    (curve,) = statistics.evaluation_curves(
        [load.load_evaluations(early, "maddpgk"), load.load_evaluations(late, "maddpgk")]
    )
    assert curve.steps.tolist() == [100.0, 150.0]
    np.testing.assert_allclose(curve.per_seed, [[-42.0, -25.0], [-2.0, -6.0]])
    np.testing.assert_allclose(curve.finals, [-25.0, -6.0])
    apart = write_run(tmp_path, "maddpgk", 2, [300], [[0.0, 1.0]])
    with pytest.raises(
        ValueError, match=r"the run .*simple_spread_v4_N3_s2 of maddpgk \(k=2\) .* shares no evaluation"
    ):
        statistics.evaluation_curves([load.load_evaluations(path, "maddpgk") for path in (early, late, apart)])


def test_evaluations_of_a_wrong_shape_or_missing_are_refused(tmp_path):
    bare = write_run(tmp_path, "maddpgk", 0)
    with pytest.raises(ValueError, match=r"simple_spread_v4_N3_s0 has no evaluations.npz"):
        load.load_evaluations(bare, "maddpgk")
    np.savez(bare / "evaluations.npz", timesteps=np.array([50, 100]), results=np.zeros((3, 2)))
    with pytest.raises(ValueError, match=r"got timesteps \(2,\) and results \(3, 2\)"):
        load.load_evaluations(bare, "maddpgk")
    np.savez(bare / "evaluations.npz", timesteps=np.array([100, 50]), results=np.zeros((2, 2)))
    with pytest.raises(ValueError, match=r"timesteps must increase, got \[100.0, 50.0\]"):
        load.load_evaluations(bare, "maddpgk")


def test_the_default_source_is_evaluations_where_every_run_has_them(tmp_path, evaluated, capsys):
    runs = load.find_runs(evaluated, ["maddpgk"])
    assert load.default_source(runs) == "evaluations"
    assert load.default_source(runs, x="episodes") == "training"
    argv = ["-f", str(evaluated), "--algos", "maddpgk", "--out", str(tmp_path / "e.png"), "--n-resamples", "100"]
    assert plot.main([*argv, "--csv", str(tmp_path / "e.csv")]) == 0
    assert "last evaluation" in capsys.readouterr().out
    with open(tmp_path / "e.csv") as f:
        assert [float(row["mean"]) for row in csv.DictReader(f)] == [-61.0, -45.0, -24.0]
    write_run(evaluated, "maddpgk", 2)  # no evaluations.npz
    assert load.default_source(load.find_runs(evaluated, ["maddpgk"])) == "training"
    assert plot.main([*argv, "--bins", "2"]) == 0
    assert "final return (95% CI)" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        plot.main([*argv, "--source", "evaluations"])
    assert "simple_spread_v4_N3_s2 has no evaluations.npz" in capsys.readouterr().err


def test_panels_both_draws_evaluations_above_training_episodes(evaluated):
    runs = load.find_runs(evaluated, ["maddpgk"])
    evaluations = statistics.evaluation_curves([load.load_evaluations(run.path, run.algo) for run in runs])
    training = statistics.learning_curves(runs, bins=4)
    references = {("simple_spread_v4", "N3"): {"no-op": {"return_mean": -70.0}, "reference": {"return_mean": -10.0}}}
    figure = drawing.curves_figure(evaluations, panels=None, references=references, below=training)
    top, bottom = figure.axes
    assert top.get_subplotspec().rowspan.start == 0 and bottom.get_subplotspec().rowspan.start == 1
    assert (top.get_ylabel(), bottom.get_ylabel()) == ("evaluation return", "training episode return")
    assert top.lines[0].get_ydata().tolist() == [-61.0, -45.0, -24.0]
    for ax in (top, bottom):
        assert sorted(line.get_label() for line in ax.lines[1:]) == ["no-op (eval)", "reference (eval)"]
    assert len(drawing.curves_figure(evaluations).axes) == 1


def test_cli_panels_both_writes_a_figure(tmp_path, evaluated, capsys):
    out = tmp_path / "both.png"
    argv = ["-f", str(evaluated), "--algos", "maddpgk", "--out", str(out), "--panels", "both", "--n-resamples", "100"]
    assert plot.main(argv) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(SystemExit):
        plot.main([*argv, "--x", "episodes"])
    assert "--panels both need --x steps" in capsys.readouterr().err


def _curve(label, per_seed, steps=(10.0, 20.0, 30.0), group="N3"):
    per_seed = np.asarray(per_seed, dtype=np.float64)
    mean = per_seed.mean(axis=0)
    return statistics.Curve(
        label.split(" ")[0], label, "simple_spread_v4", group, np.asarray(steps), mean, mean, mean, per_seed,
        per_seed[:, -1].copy(), list(range(len(per_seed))), "evaluations",
    )


def test_the_interval_of_a_difference_of_median_steps_resamples_each_sides_seeds():
    a = _curve("maddpgk", [[-90, -50, -40], [-90, -50, -40], [-90, -90, -40]])  # reach -55 at 20, 20, 30
    b = _curve("maddpg", [[-90, -90, -40], [-90, -90, -40], [-90, -90, -40]])  # at 30, 30, 30
    (row,) = statistics.comparisons([a, b], thresholds=-55.0, n_resamples=400)
    assert row["median_steps_difference"] == -10.0
    # a's resampled medians are 20 or 30, b's always 30.
    assert -10.0 <= row["median_steps_difference_low"] <= row["median_steps_difference_high"] <= 0.0


def test_each_seeds_steps_to_threshold_is_its_first_crossing_or_never():
    curve = _curve("maddpgk", [[-80, -50, -40], [-60, -70, -65], [-90, -90, -45]])
    np.testing.assert_array_equal(statistics.seed_steps_to_threshold(curve, -50), [20.0, np.inf, 30.0])
    np.testing.assert_array_equal(statistics.seed_steps_to_threshold(curve, -100), [10.0, 10.0, 10.0])


def test_comparison_is_the_difference_of_finals_with_its_interval_and_the_seeds_steps():
    # a's seeds end at -40, -42, -44, -46; b's at -60, -62, -64, -66: a is 20 higher, with no overlap.
    a = _curve("maddpgk (k=2)", [[-70, -50, -40 - 2 * i] for i in range(4)])
    b = _curve("maddpg", [[-70, -70 + i, -60 - 2 * i] for i in range(4)])
    (row,) = statistics.comparisons([a, b], thresholds=-55.0, n_resamples=500)
    assert (row["a"], row["b"], row["n_seeds_a"], row["n_seeds_b"]) == ("maddpgk (k=2)", "maddpg", 4, 4)
    assert row["difference"] == pytest.approx(20.0)
    # Every resample of a's finals lies in [-46, -40] and b's in [-66, -60]: the interval is inside [14, 26].
    assert 14.0 <= row["difference_low"] < 20.0 < row["difference_high"] <= 26.0
    assert row["verdict"] == "maddpgk (k=2) higher"
    # a reaches -55 at step 20 on every seed; b never does.
    assert (row["reached_a"], row["reached_b"], row["median_steps_a"]) == (4, 0, 20.0)
    assert row["median_steps_b"] == np.inf and row["mean_curve_steps_b"] is None
    # A side with seeds that never reach the threshold has no difference of medians to give an interval for.
    assert math.isnan(row["median_steps_difference"]) and math.isnan(row["median_steps_difference_low"])
    swapped = statistics.comparisons([a, b], pairs=[("maddpg", "maddpgk (k=2)")], n_resamples=500)[0]
    assert swapped["difference"] == pytest.approx(-20.0) and swapped["verdict"] == "maddpgk (k=2) higher"
    assert "threshold" not in swapped
    table = statistics.comparisons_markdown([row])
    assert "| maddpgk (k=2) − maddpg | 4 / 4 | -43.00 / -63.00 | +20.00 [" in table
    assert "| 4/4 / 0/4 | 20 / not reached |" in table


def test_overlapping_seeds_are_not_told_apart_and_one_seed_is_too_few():
    a = _curve("maddpgk", [[-60, -50, v] for v in (-40, -50, -60)])
    b = _curve("maddpg", [[-60, -50, v] for v in (-45, -55, -41)])
    (row,) = statistics.comparisons([a, b], n_resamples=500)
    assert row["difference_low"] < 0 < row["difference_high"] and row["verdict"] == "not told apart"
    (row,) = statistics.comparisons([_curve("maddpgk", [[-1, -2, -3]]), _curve("maddpg", [[-1, -2, -9]])])
    assert row["difference"] == pytest.approx(6.0) and row["verdict"] == "too few seeds"
    # Lines of other panels are not compared.
    assert statistics.comparisons([a, _curve("maddpg", [[-1, -2, -3]], group="N5")]) == []


def test_gap_thresholds_and_a_threshold_per_panel():
    references = {
        ("simple_spread_v4", "N3"): {"no-op": {"return_mean": -70.0}, "reference": {"return_mean": -30.0}},
        ("simple_spread_v4", "N5"): {"no-op": {"return_mean": -160.0}},
    }
    assert statistics.gap_thresholds(references, 0.25) == {("simple_spread_v4", "N3"): -60.0}
    with pytest.raises(ValueError, match="the gap fraction must be in \\(0, 1\\], got 1.5"):
        statistics.gap_thresholds(references, 1.5)
    three, five = _curve("maddpgk", [[-80, -55, -50]]), _curve("maddpgk", [[-80, -55, -50]], group="N5")
    rows = statistics.final_table([three, five], {("simple_spread_v4", "N3"): -60.0}, n_resamples=100)
    assert rows[0]["threshold"] == -60.0 and rows[0]["steps_to_threshold"] == 20.0
    assert "threshold" not in rows[1]
    table = statistics.final_markdown(rows, source="evaluations")
    assert "steps to the threshold" in table and "| 20 (to -60.00) |" in table
    assert "| N5 | maddpgk | 1 | -50.00 [-50.00, -50.00] | - |" in table


def test_cli_compares_the_lines_of_a_panel_at_a_threshold_of_the_gap(tmp_path, evaluated, capsys):
    for seed, results in EVALUATIONS.items():
        write_run(evaluated, "maddpg", seed, [50, 100, 150], [[value - 10 for value in row] for row in results])
    references = tmp_path / "references.csv"
    references.write_text(
        "env,env_kwargs,policy,episodes,seed,return_mean,return_std,return_sem\n"
        "simple_spread_v4,{N: 3},no-op,10,1000,-70.0,1.0,0.3\n"
        "simple_spread_v4,{N: 3},reference,10,1000,-30.0,1.0,0.3\n"
    )
    argv = ["-f", str(evaluated), "--algos", "maddpgk", "maddpg", "--out", str(tmp_path / "c.png")]
    argv += ["--n-resamples", "100", "--references", str(references), "--csv", str(tmp_path / "c.csv")]
    assert plot.main([*argv, "--compare", "--threshold-gap", "0.5"]) == 0
    out = capsys.readouterr().out
    assert "| maddpg − maddpgk (k=2) | 2 / 2 | -34.00 / -24.00 | -10.00 [" in out
    with open(tmp_path / "c_compare.csv") as f:
        (row,) = list(csv.DictReader(f))
    # Halfway from -70 to -30 is -50: maddpgk's seeds reach it at 100, maddpg's at 150.
    assert float(row["threshold"]) == -50.0
    assert (float(row["median_steps_a"]), float(row["median_steps_b"])) == (150.0, 100.0)
    # Every seed of a side reaches it at the same step: the difference of medians, 50, has no spread.
    assert [float(row[f"median_steps_difference{end}"]) for end in ("", "_low", "_high")] == [50.0, 50.0, 50.0]
    assert "| 150 / 100 | +50 [+50, +50] |" in out
    with pytest.raises(SystemExit):
        plot.main([*argv, "--threshold-gap", "0.5", "--threshold", "-50"])
    assert "give --threshold or --threshold-gap, not both" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        plot.main([a for a in argv if a != str(references) and a != "--references"] + ["--threshold-gap", "0.5"])
    assert "--threshold-gap needs --references" in capsys.readouterr().err


def test_evaluations_of_a_group_or_a_metric_and_their_references(tmp_path):
    path = write_run(tmp_path, "maddpgk", 0, [50, 100], [[-1.0, -3.0], [5.0, 7.0]])
    np.savez(
        path / "evaluations.npz", timesteps=np.array([50, 100]), results=np.array([[-1.0, -3.0], [5.0, 7.0]]),
        results_agent=np.array([[4.0, 2.0], [9.0, 11.0]]), agent_success=np.array([[np.nan, 0.0], [1.0, 1.0]]),
    )
    assert load.load_evaluations(path, "maddpgk").returns.tolist() == [-2.0, 6.0]
    agent = load.load_evaluations(path, "maddpgk", "return_agent")
    assert (agent.returns.tolist(), agent.measure) == ([3.0, 10.0], "return_agent")
    # An episode where the metric is undefined (NaN) is left out of its evaluation's mean.
    assert load.load_evaluations(path, "maddpgk", "agent_success").returns.tolist() == [0.0, 1.0]
    known = r"\['agent_success', 'return', 'return_agent'\]"
    with pytest.raises(ValueError, match=rf"has no 'touches' .* its measures are {known}"):
        load.load_evaluations(path, "maddpgk", "touches")
    (curve,) = statistics.evaluation_curves([agent])
    figure = drawing.curves_figure([curve])
    assert figure.axes[0].get_ylabel() == "evaluation return_agent"
    references = {
        ("simple_spread_v4", "N3"): {
            "no-op": {"return_mean": -70.0, "return_agent_mean": 20.0},
            "random": {"return_mean": -75.0, "return_agent_mean": math.nan},
        }
    }
    assert statistics.references_for(references, "return_agent") == {
        ("simple_spread_v4", "N3"): {"no-op": {"return_mean": 20.0, "return_agent_mean": 20.0}}
    }
    assert statistics.references_for(references, "return") == references


def test_late_slope_is_each_seeds_fit_over_the_tail_per_100k_steps():
    steps = np.arange(0, 250_001, 10_000, dtype=np.float64)
    # Seed 0 rises 4 per 100k steps throughout; seed 1 rises early and is flat over the last 40%.
    rising = -150 + 4 * steps / 100_000
    flat = np.where(steps < 150_000, -150 + steps / 10_000, -135.0)
    curve = _curve("maddpgk", [rising, flat], steps=steps)
    slope, low, high = statistics.late_slope(curve, n_resamples=200)
    assert slope == pytest.approx(2.0) and low == pytest.approx(0.0, abs=1e-9) and high == pytest.approx(4.0)
    (row,) = statistics.final_table([curve], n_resamples=200)
    assert row["late_slope"] == pytest.approx(2.0)
    assert "slope, last 40% (per 100k steps)" in statistics.final_markdown([row], source="evaluations")
    assert np.isnan(statistics.late_slope(_curve("maddpgk", [[-1.0, -2.0]], steps=(1.0, 2.0)))[0])
    with pytest.raises(ValueError, match="tail must be a fraction in \\(0, 1\\], got 0"):
        statistics.late_slope(curve, tail=0)


def test_a_steps_axis_reads_in_thousands():
    from zoo.plots.drawing import _thousands

    assert [_thousands(v, 0) for v in (0, 2500, 150_000, 1_250_000)] == ["0", "2.5k", "150k", "1250k"]
