import csv
import shlex
from pathlib import Path

import pytest

from zoo import estimate, figure_plan, report, reproduce, sweep
from zoo.config import load_hyperparams
from zoo.references import load_references
from zoo.runs import load_run_config


def _arg(command, flag):
    return command[command.index(flag) + 1]


def test_quick_spread_plan_is_both_algorithms_sizes_observations_and_seeds(tmp_path):
    planned = reproduce.plan("spread", "quick", tmp_path)
    # 2 algorithms x N in {3, 5} x {full, bounded} x 3 seeds.
    assert len(planned.runs) == 24
    assert {run.algo for run in planned.runs} == {"maddpgk", "maddpg"}
    assert {run.env_kwargs.get("N") for run in planned.runs} == {3, 5}
    assert {run.seed for run in planned.runs} == {0, 1, 2}
    bounded = [run for run in planned.runs if planned.observations[run.path] == "bounded"]
    assert len(bounded) == 12
    for run in planned.runs:
        is_bounded = run in bounded
        assert ("num_agent_neighbors" in run.env_kwargs) == is_bounded
        assert _arg(run.command, "-n") == str(2000 * reproduce.MAX_CYCLES)
        assert _arg(run.command, "--hyperparams") == "learning_starts:1024"
        assert _arg(run.command, "--eval-freq") == "10000"
        assert run.path.parent.parent == tmp_path.resolve()
    assert len({run.path for run in planned.runs}) == 24


def test_paper_budget_is_the_papers_episodes_seeds_and_sizes(tmp_path):
    planned = reproduce.plan("adversary", "paper", tmp_path, observations=["full"])
    assert len(planned.runs) == 2 * 4 * 10
    assert {run.env_kwargs["N"] for run in planned.runs} == {3, 5, 7, 9}
    command = planned.runs[0].command
    assert _arg(command, "-n") == str(50_000 * 25)
    assert "--hyperparams" not in command  # the YAML's settings, the paper's warm-up included


def test_long_budget_is_ten_seeds_of_250k_steps_evaluated_on_50_episodes_every_10k(tmp_path):
    planned = reproduce.plan("spread", "long", tmp_path, observations=["full"])
    assert len(planned.runs) == 2 * 2 * 10
    assert {run.env_kwargs["N"] for run in planned.runs} == {3, 5}
    for run in planned.runs:
        assert _arg(run.command, "-n") == "250000"
        assert (_arg(run.command, "--eval-freq"), _arg(run.command, "--eval-episodes")) == ("10000", "50")
        assert "--hyperparams" not in run.command
    # A run shorter than the evaluation interval is evaluated at its end.
    short = reproduce.plan("spread", "long", tmp_path, sizes=[3], seeds=[0], episodes=100)
    assert _arg(short.runs[0].command, "--eval-freq") == "2500"


def test_tag_plan_has_ddpg_maddpg_and_maddpgk_on_one_size(tmp_path):
    planned = reproduce.plan("tag", "quick", tmp_path)
    assert [run.algo for run in planned.runs[::3]] == ["iddpg", "maddpg", "maddpgk"]
    assert all(run.env_kwargs == {} for run in planned.runs)
    assert len(planned.runs) == 9


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"figure": "spreads"}, "unknown figure 'spreads'"),
        ({"budget": "huge"}, "unknown budget 'huge'"),
        ({"sizes": [3, 1]}, "sizes must be >= 2 agents"),
        ({"sizes": [3, 3]}, "sizes repeats a value"),
        ({"seeds": [-1]}, "seeds must be integers >= 0, got -1"),
        ({"observations": ["partial"]}, "observations must be a non-empty list from"),
        ({"episodes": 0}, "episodes must be an integer >= 1, got 0"),
        ({"figure": "tag", "sizes": [3]}, "the tag figure has one size"),
    ],
)
def test_plan_rejects_bad_input_naming_it(tmp_path, kwargs, match):
    arguments = {"figure": "spread", "budget": "quick", "log_folder": tmp_path, **kwargs}
    with pytest.raises(ValueError, match=match):
        reproduce.plan(**arguments)


PAPER_STEPS = 50_000 * 25
PAPER_WARMUP = 25_600


def _tiny_rates(path, updates):
    """A rates CSV with the rates of simple_spread N=3 (full observations) of each algorithm in ``updates``:
    warm-up at 1000 steps/s, updates at ``updates[algo]`` steps/s."""
    rates = []
    for algo, update in updates.items():
        key = estimate.rate_key(algo, "simple_spread_v4", load_hyperparams(algo, "simple_spread_v4", {"N": 3}))
        rates.append(estimate.StepRate(key, 1000.0, update, 1100, 2000, "2024-01-02T03:04:05+00:00", "machine: test"))
    return estimate.write_rates(path, rates)


@pytest.fixture
def nothing_runs(monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("a dry run started runs or a calibration")

    monkeypatch.setattr(sweep, "run_local", refuse)
    monkeypatch.setattr(sweep, "run_ray", refuse)
    monkeypatch.setattr(estimate, "calibrate", refuse)


def _dry_run_argv(tmp_path, *extra):
    argv = ["spread", "--budget", "paper", "--sizes", "3", "--seeds", "0", "1", "--observations", "full"]
    return [*argv, "-f", str(tmp_path / "logs"), "--rates", str(tmp_path / "rates.csv"), "--dry-run", *extra]


def test_dry_run_prints_every_run_and_its_cpu_hours_from_the_rates(tmp_path, capsys, nothing_runs):
    _tiny_rates(tmp_path / "rates.csv", {"maddpgk": 250.0, "maddpg": 400.0})
    argv = _dry_run_argv(tmp_path, "--backend", "ray", "--cpus", "3", "--out", str(tmp_path / "out"))
    assert reproduce.main(argv) == 0
    out = capsys.readouterr().out
    runs = [line for line in out.splitlines() if "| simple_spread_v4 |" in line]
    assert len(runs) == 4
    for algo in ("maddpgk", "maddpg"):
        for seed in (0, 1):
            assert (
                sum(
                    line.startswith(f"| {algo} | simple_spread_v4 | {{N: 3}} | {seed} | {PAPER_STEPS} |")
                    for line in runs
                )
                == 1
            )
    hours = {
        algo: (PAPER_WARMUP / 1000 + (PAPER_STEPS - PAPER_WARMUP) / update) / 3600
        for algo, update in (("maddpgk", 250.0), ("maddpg", 400.0))
    }
    with open(tmp_path / "out" / "spread_estimate.csv") as f:
        rows = list(csv.DictReader(f))
    assert [(row["algo"], row["seed"]) for row in rows] == [
        ("maddpgk", "0"),
        ("maddpgk", "1"),
        ("maddpg", "0"),
        ("maddpg", "1"),
    ]
    for row in rows:
        assert float(row["cpu_hours"]) == pytest.approx(hours[row["algo"]], rel=1e-12)
        assert "-m zoo.train" in row["command"] and row["status"] == "to run"
    total = 2 * hours["maddpgk"] + 2 * hours["maddpg"]
    # 3 slots: both MADDPG-K runs and the first MADDPG one at once, the second MADDPG one after the first.
    wall = max(hours["maddpgk"], 2 * hours["maddpg"])
    assert (
        f"spread: {total:.1f} CPU-hours (one core each); {wall:.1f} hours of wall clock on a Ray cluster of 3 CPUs"
        in out
    )
    assert "2 measured from 2024-01-02T03:04:05+00:00" in out and "machine: test" in out
    assert not (tmp_path / "logs").exists()


def test_dry_run_names_the_runs_without_a_rate_and_calibrates_only_those(tmp_path, capsys, nothing_runs, monkeypatch):
    _tiny_rates(tmp_path / "rates.csv", {"maddpgk": 250.0})
    assert reproduce.main(_dry_run_argv(tmp_path, "--out", str(tmp_path / "out"))) == 0
    out = capsys.readouterr().out
    assert "spread: no estimate: no measured rate for maddpg {N: 3}" in out
    with open(tmp_path / "out" / "spread_estimate.csv") as f:
        assert {(row["algo"], row["status"], row["cpu_hours"]) for row in csv.DictReader(f)} >= {
            ("maddpg", "no rate", "")
        }

    calibrated = []

    def calibrate(algo, env_id, hyperparams):
        calibrated.append(algo)
        key = estimate.rate_key(algo, env_id, hyperparams)
        return estimate.StepRate(key, 2000.0, 500.0, 1100, 2000, "2024-05-06T07:08:09+00:00", "machine: here")

    monkeypatch.setattr(estimate, "calibrate", calibrate)
    assert reproduce.main(_dry_run_argv(tmp_path, "--calibrate", "--cpus", "1")) == 0
    assert calibrated == ["maddpg"]
    rates = estimate.read_rates(tmp_path / "rates.csv")
    assert sorted((rate.key.algo, rate.update) for rate in rates.values()) == [("maddpg", 500.0), ("maddpgk", 250.0)]
    hours = (PAPER_WARMUP / 1000 + (PAPER_STEPS - PAPER_WARMUP) / 250) / 1800
    hours += (PAPER_WARMUP / 2000 + (PAPER_STEPS - PAPER_WARMUP) / 500) / 1800
    assert f"spread: {hours:.1f} CPU-hours" in capsys.readouterr().out


def test_calibration_times_both_phases_and_its_rates_read_back(tmp_path):
    hyperparams = load_hyperparams(
        "maddpgk", "simple_spread_v4", {"N": 3}, ["batch_size:32", "train_freq:25", "policy_kwargs:{net_arch: [16]}"]
    )
    rate = estimate.calibrate("maddpgk", "simple_spread_v4", hyperparams, warmup_steps=40, update_steps=60)
    # Both phases rounded up to whole rollouts of train_freq steps.
    assert (rate.warmup_steps, rate.update_steps) == (50, 75)
    assert rate.warmup > 0 and rate.update > 0
    assert rate.key == estimate.rate_key("maddpgk", "simple_spread_v4", hyperparams)
    assert "batch_size: 32" in rate.key.settings and "N: 3" in rate.key.env_kwargs
    estimate.write_rates(tmp_path / "rates.csv", [rate])
    (read,) = estimate.read_rates(tmp_path / "rates.csv").values()
    assert read.key == rate.key and read.update == pytest.approx(rate.update, abs=0.05)
    assert read.measured == rate.measured and read.machine.startswith("machine: ")


def test_read_rates_rejects_a_bad_rate_naming_its_line(tmp_path):
    path = _tiny_rates(tmp_path / "rates.csv", {"maddpgk": 250.0, "maddpg": 400.0})
    lines = path.read_text().splitlines()
    line = next(i for i, text in enumerate(lines) if ",400.0," in text)
    lines[line] = lines[line].replace(",400.0,", ",0,")
    path.write_text("\n".join(lines) + "\n")
    message = rf"rates.csv, line {line + 1}: update_steps_per_s must be a number > 0, got '0'"
    with pytest.raises(ValueError, match=message):
        estimate.read_rates(path)
    path.write_text("algo,env\n")
    with pytest.raises(ValueError, match=r"lacks the columns \['env_kwargs'"):
        estimate.read_rates(path)
    assert estimate.read_rates(tmp_path / "none.csv") == {}


def test_wall_hours_starts_each_run_on_the_first_free_slot():
    assert estimate.wall_hours([3.0, 1.0, 1.0, 1.0], 2) == 3.0
    assert estimate.wall_hours([1.0, 1.0, 1.0, 3.0], 2) == 4.0
    assert estimate.wall_hours([2.0, 2.0], 8) == 2.0
    with pytest.raises(ValueError, match="slots must be an integer >= 1, got 0"):
        estimate.wall_hours([1.0], 0)


def test_all_figures_is_only_for_a_dry_run(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        reproduce.main(["all", "-f", str(tmp_path)])
    assert exit_info.value.code == 2
    assert "'all' is for --dry-run or --calibrate" in capsys.readouterr().err


def test_bad_command_line_exits_2_before_any_run(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        reproduce.main(["spread", "--sizes", "1", "-f", str(tmp_path)])
    assert exit_info.value.code == 2
    assert "sizes must be >= 2 agents" in capsys.readouterr().err
    assert not tmp_path.exists() or not any(tmp_path.iterdir())
    bad_references = tmp_path.parent / f"{tmp_path.name}_references.csv"
    bad_references.write_text("env,policy\nsimple_spread_v4,no-op\n")
    for extra, message in (
        (["--threshold-gap", "0"], "--threshold-gap must be a fraction in (0, 1], got 0.0"),
        (["--threshold-gap", "1.5"], "--threshold-gap must be a fraction in (0, 1], got 1.5"),
        (["--references", str(bad_references)], "--references: "),
        (["ablations"], "'ablations' is for --dry-run or --calibrate"),
    ):
        figure = [] if extra == ["ablations"] else ["spread"]
        with pytest.raises(SystemExit) as exit_info:
            reproduce.main([*figure, *extra, "-f", str(tmp_path)])
        assert exit_info.value.code == 2
        assert message in capsys.readouterr().err
        assert not tmp_path.exists() or not any(tmp_path.iterdir())


def test_a_committed_table_names_runs_from_the_log_folder_also_through_a_linked_line(tmp_path):
    logs, kept = tmp_path / "logs", tmp_path / "kept"
    (kept / "k0" / "maddpgk" / "run_s0").mkdir(parents=True)
    (logs / "maddpgk" / "run_s1").mkdir(parents=True)
    (logs / "k0").symlink_to(kept / "k0")
    cwd = tmp_path / "elsewhere"
    shown = figure_plan.shown_run_dir
    assert shown(logs / "maddpgk" / "run_s1", logs, cwd) == "<log folder>/maddpgk/run_s1"
    # A sweep resolves its log folder, so a linked line's runs come with the link's target.
    assert shown(kept / "k0" / "maddpgk" / "run_s0", logs, cwd) == "<log folder>/k0/maddpgk/run_s0"
    assert shown(logs / "maddpgk" / "run_s1", logs, tmp_path) == "logs/maddpgk/run_s1"
    assert shown(tmp_path / "other" / "run", logs, cwd) == str(tmp_path / "other" / "run")
    assert shown(tmp_path / "other" / "run", None, cwd) == str(tmp_path / "other" / "run")


def test_reproduction_trains_plots_and_records_the_critic_input_width(tmp_path, capsys):
    """A tiny spread reproduction: MADDPG-K's critic input is the same at N=3 and N=5 with bounded
    observations, MADDPG's grows; every file of the figure is written; a second call skips the runs."""
    out = tmp_path / "figures"
    argv = ["spread", "--sizes", "3", "5", "--seeds", "0", "--episodes", "4", "--observations", "bounded"]
    argv += ["-f", str(tmp_path / "logs"), "--out", str(out), "--jobs", "2"]
    assert reproduce.main(argv) == 0
    for name in ("spread.png", "spread.csv", "spread_final.csv", "spread_compare.csv", "spread_runs.csv", "spread.md"):
        assert (out / name).stat().st_size > 0, name
    # The curves and tables follow the evaluations (one, at the end of these short runs), beside the references.
    with open(out / "spread_final.csv") as f:
        finals = {(row["group"], row["algo"]): row for row in csv.DictReader(f)}
    assert set(finals) == {(f"N{n} bounded obs", algo) for n in (3, 5) for algo in ("maddpgk", "maddpg")}
    references = load_references(reproduce.REFERENCES_CSV)
    for (group, _algo), row in finals.items():
        noop = references[("simple_spread_v4", group.split(" ")[0])]["no-op"]["return_mean"]
        assert float(row["noop_return"]) == pytest.approx(noop)
        assert float(row["threshold"]) == pytest.approx(noop + 0.25 * (float(row["reference_return"]) - noop))
    with open(out / "spread_compare.csv") as f:
        compared = list(csv.DictReader(f))
    assert [(row["group"], row["a"], row["b"], row["verdict"]) for row in compared] == [
        (f"N{n} bounded obs", "maddpgk (k=2)", "maddpg", "too few seeds") for n in (3, 5)
    ]
    with open(out / "spread_runs.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 4
    widths = {(row["algo"], int(row["N"])): row["critic_input_dims"] for row in rows}
    # Bounded observations: 2 other agents and 3 landmarks, obs dim 18 at every N; 5 actions.
    assert widths[("maddpgk", 3)] == widths[("maddpgk", 5)] == "agent:69"  # 3 x (18 + 5)
    assert widths[("maddpg", 3)] == "agent:69"
    assert widths[("maddpg", 5)] == "agent:115"  # 5 x (18 + 5)
    for row in rows:
        assert row["observations"] == "bounded"
        assert row["finished"] == "True"
        assert float(row["eval_return"]) < 0
        # Outside the working directory a run is named from its log folder, never by a local path.
        assert row["run_dir"].startswith("<log folder>/")
        config = load_run_config(tmp_path / "logs" / row["run_dir"].removeprefix("<log folder>/"))
        assert config["env_kwargs"]["num_agent_neighbors"] == 2
        assert config["n_agents"] == int(row["N"])
    text = (out / "spread.md").read_text()
    assert "## Critic input width" in text and "agent:115" in text
    assert "## Last evaluation" in text and "## maddpgk (k=2) against the others" in text
    assert shlex.join(["python", "-m", "zoo.reproduce", *argv]) in text

    capsys.readouterr()
    assert reproduce.main(argv) == 0
    assert capsys.readouterr().out.count("skipped") == 4
    # --plot-only redraws from the runs there are, starting none; with none there is nothing to draw.
    (out / "spread.png").unlink()
    assert reproduce.main([*argv, "--plot-only"]) == 0
    assert "skipped" not in capsys.readouterr().out and (out / "spread.png").is_file()
    empty = ["spread", "--sizes", "3", "-f", str(tmp_path / "none"), "--out", str(out), "--plot-only"]
    assert reproduce.main(empty) == 1
    assert "no run of the spread figure has episodes yet" in capsys.readouterr().err


def test_a_competitive_figure_scores_each_run_against_the_reference(tmp_path, monkeypatch):
    """Tag: every finished run's final model, and the reference policies, in cross-play on the same episodes;
    the lines compared by their cross-play returns and score."""
    from zoo import crossplay

    monkeypatch.setattr(crossplay, "CROSS_PLAY_EPISODES", 2)
    out = tmp_path / "figures"
    argv = ["tag", "--seeds", "0", "1", "--episodes", "4", "-f", str(tmp_path / "logs"), "--out", str(out)]
    assert reproduce.main([*argv, "--jobs", "2"]) == 0
    with open(out / "tag_crossplay.csv") as f:
        rows = list(csv.DictReader(f))
    assert [row["line"] for row in rows[:3]] == ["no-op", "random", "reference"]
    assert sorted((row["algo"], row["seed"]) for row in rows[3:]) == [
        (algo, seed) for algo in ("iddpg", "maddpg", "maddpgk") for seed in ("0", "1")
    ]
    for row in rows:
        assert float(row["score"]) == pytest.approx(float(row["adversary"]) + float(row["agent"]), abs=1e-9)
        assert not row["run"].startswith("/")
    # A run's row is what zoo.crossplay gives its model on the same episodes.
    run = next(row for row in rows if row["algo"] == "maddpg" and row["seed"] == "1")
    path = tmp_path / "logs" / run["run"].removeprefix("<log folder>/")
    assert float(run["score"]) == pytest.approx(crossplay.run_row(path, 2, crossplay.CROSS_PLAY_SEED)["score"])
    with open(out / "tag_crossplay_compare.csv") as f:
        compared = list(csv.DictReader(f))
    assert [(row["measure"], row["n_seeds_a"]) for row in compared[:3]] == [("adversary", "2"), ("agent", "2"),
                                                                          ("score", "2")]
    assert {row["a"] for row in compared} == {"iddpg"} and len(compared) == 6
    for row in compared:
        assert float(row["difference"]) == pytest.approx(float(row["mean_a"]) - float(row["mean_b"]))
    text = (out / "tag.md").read_text()
    assert "## Cross-play: each side against the hand-coded reference" in text
    assert "| - | reference | - |" in text


def test_runtime_times_each_algorithm_and_mpe2_and_writes_its_figure(tmp_path):
    from zoo.benchmark.runtime import runtime, write_runtime

    # A small batch so the warm-up past it is short; the timed part still includes updates.
    rows = runtime([3], episodes=4, repeats=1, verbose=False, overrides={"batch_size": 64})
    assert [row["algo"] for row in rows] == ["maddpgk", "maddpg", "mpe2"]
    for row in rows:
        assert row["n_agents"] == 3
        assert 0 < row["min"] <= row["seconds_per_100_episodes"] <= row["max"]
    assert rows[0]["critic_input_dims"] == "agent:69"
    files = write_runtime(rows, tmp_path, "quick")
    assert files["png"].stat().st_size > 0
    with open(files["csv"]) as f:
        assert len(list(csv.DictReader(f))) == 3
    assert "| 3 | maddpgk |" in files["md"].read_text()
    with pytest.raises(ValueError, match="episodes must be an integer >= 1, got 0"):
        runtime([3], episodes=0, repeats=1)


def test_ablation_plans_are_their_variants_at_n5_with_five_seeds(tmp_path):
    planned = reproduce.plan("ablation-k", "long", tmp_path)
    assert len(planned.runs) == 4 * 5
    assert {run.env_kwargs["N"] for run in planned.runs} == {5} and {run.seed for run in planned.runs} == set(range(5))
    for run in planned.runs:
        k = run.path.parent.parent.name
        assert k in ("k0", "k1", "k2", "k4") and run.algo == "maddpgk"
        assert _arg(run.command, "--hyperparams") == f"k:{k[1:]}"
        assert planned.labels[run.path] == f"MADDPG-K k={k[1:]}"
        assert planned.hyperparams[run.path] == (f"k:{k[1:]}",)
    # The budget's overrides come first, the variant's after; --sizes and --seeds still choose.
    quick = reproduce.plan("ablation-width", "quick", tmp_path, sizes=[3], seeds=[7])
    assert len(quick.runs) == 6 and {run.env_kwargs["N"] for run in quick.runs} == {3}
    widths = {quick.labels[run.path]: quick.hyperparams[run.path] for run in quick.runs}
    assert widths["MADDPG critic 32x32"] == ("learning_starts:1024", "policy_kwargs:{net_arch:{pi:[64,64],qf:[32,32]}}")
    reproduce.check_plan(quick)
    hyperparams = load_hyperparams("maddpg", "simple_spread_v4", {"N": 3}, widths["MADDPG critic 32x32"])
    assert hyperparams["policy_kwargs"]["net_arch"] == {"pi": [64, 64], "qf": [32, 32]}
    metric = reproduce.plan("ablation-metric", "long", tmp_path)
    reproduce.check_plan(metric)
    assert sorted({metric.labels[run.path] for run in metric.runs}) == ["MADDPG-K Euclidean", "MADDPG-K lookahead 1 s"]
    lookahead = [run for run in metric.runs if metric.labels[run.path] == "MADDPG-K lookahead 1 s"]
    assert len(lookahead) == 5 and _arg(lookahead[0].command, "--hyperparams") == "metric:lookahead"
    settings = load_hyperparams("maddpgk", "simple_spread_v4", {"N": 5}, metric.hyperparams[lookahead[0].path])
    assert (settings["metric"], settings["lookahead_horizon"]) == ("lookahead", 1.0)


def test_an_ablation_figure_has_a_line_per_variant_and_compares_its_pairs(tmp_path):
    import numpy as np
    import yaml

    planned = reproduce.plan("ablation-width", "long", tmp_path, seeds=[0, 1, 2], episodes=8)
    # Each run: 8 training episodes and evaluations at 100 and 200 steps; MADDPG-K 3 points above MADDPG.
    for run in planned.runs:
        run.path.mkdir(parents=True)
        label = planned.labels[run.path]
        shift = 3.0 if run.algo == "maddpgk" else 0.0
        lines = ['#{"t_start": 0.0, "env_id": "simple_spread_v4"}', "r,l,t"]
        lines += [f"{-150.0 + i + shift + run.seed},25,{i}" for i in range(8)]
        (run.path / "monitor.csv").write_text("\n".join(lines) + "\n")
        config = {"env": "simple_spread_v4", "seed": run.seed, "env_kwargs": run.env_kwargs, "hyperparams": {"k": 2}}
        (run.path / "config.yml").write_text(yaml.safe_dump(config))
        final = -140.0 + shift + run.seed + (1.0 if "128" in label else 0.0)
        results = np.array([[-160.0] * 2, [final] * 2])
        np.savez(run.path / "evaluations.npz", timesteps=np.array([100, 200]), results=results)
    files = report.write_figure(planned, tmp_path / "out", references=None)
    with open(files["final"]) as f:
        finals = {row["label"]: float(row["final_mean"]) for row in csv.DictReader(f)}
    assert finals == {
        "MADDPG-K critic 32x32": -136.0, "MADDPG critic 32x32": -139.0,
        "MADDPG-K critic 64x64": -136.0, "MADDPG critic 64x64": -139.0,
        "MADDPG-K critic 128x128": -135.0, "MADDPG critic 128x128": -138.0,
    }
    with open(files["compare"]) as f:
        compared = [(row["a"], row["b"], float(row["difference"])) for row in csv.DictReader(f)]
    assert compared == [
        ("MADDPG-K critic 32x32", "MADDPG critic 32x32", 3.0),
        ("MADDPG-K critic 64x64", "MADDPG critic 64x64", 3.0),
        ("MADDPG-K critic 128x128", "MADDPG critic 128x128", 3.0),
        ("MADDPG-K critic 32x32", "MADDPG critic 64x64", 3.0),
    ]
    text = files["md"].read_text()
    assert "## The pairs compared" in text
    assert "| MADDPG critic 128x128 | maddpg | zoo/hyperparams/maddpg.yml | policy_kwargs:" in text
    with open(files["runs"]) as f:
        assert {row["line"] for row in csv.DictReader(f)} == set(finals)


def test_the_adversary_figure_tables_each_groups_return_and_the_success_rates(tmp_path):
    import numpy as np
    import yaml

    planned = reproduce.plan("adversary", "long", tmp_path, sizes=[3], seeds=[0, 1], observations=["full"], episodes=8)
    for run in planned.runs:
        run.path.mkdir(parents=True)
        lines = ['#{"t_start": 0.0, "env_id": "simple_adversary_v3"}', "r,l,t"] + [f"{i},25,{i}" for i in range(8)]
        (run.path / "monitor.csv").write_text("\n".join(lines) + "\n")
        config = {"env": "simple_adversary_v3", "seed": run.seed, "env_kwargs": run.env_kwargs, "hyperparams": {}}
        (run.path / "config.yml").write_text(yaml.safe_dump(config))
        agent = 30.0 + (5.0 if run.algo == "maddpgk" else 0.0) + run.seed
        np.savez(
            run.path / "evaluations.npz", timesteps=np.array([100, 200]), results=np.array([[0.0, 0.0], [10.0, 12.0]]),
            results_agent=np.array([[20.0, 20.0], [agent, agent]]),
            results_adversary=np.array([[-20.0, -20.0], [-25.0, -25.0]]),
            agent_success=np.array([[0.0, 0.0], [1.0, 0.0]]), adversary_success=np.array([[0.0, 0.0], [0.0, 0.0]]),
        )
    files = report.write_figure(planned, tmp_path / "out")
    with open(files["measures"]) as f:
        rows = {(row["measure"], row["algo"]): row for row in csv.DictReader(f)}
    measures = ("return_agent", "return_adversary", "agent_success", "adversary_success")
    assert set(rows) == {(measure, algo) for measure in measures for algo in ("maddpgk", "maddpg")}
    assert float(rows[("return_agent", "maddpgk")]["final_mean"]) == 35.5
    assert float(rows[("agent_success", "maddpg")]["final_mean"]) == 0.5
    # The references' own values of each measure: the agents' return under no-op, from references.csv.
    noop = load_references(reproduce.REFERENCES_CSV)[("simple_adversary_v3", "N3")]["no-op"]["return_agent_mean"]
    assert float(rows[("return_agent", "maddpg")]["noop_return"]) == pytest.approx(noop)
    with open(files["measures_compare"]) as f:
        compared = {row["measure"]: row for row in csv.DictReader(f)}
    assert float(compared["return_agent"]["difference"]) == 5.0
    for measure in measures:
        assert (tmp_path / "out" / f"adversary_{measure}.png").stat().st_size > 0
    assert "### agent_success" in files["md"].read_text()


def _with_tuned_file(monkeypatch, name, path):
    import dataclasses

    spec = reproduce.FIGURES[name]
    variants = tuple(
        dataclasses.replace(v, conf_file=path) if v.conf_file is not None else v for v in spec.variants
    )
    monkeypatch.setitem(reproduce.FIGURES, name, dataclasses.replace(spec, variants=variants))


def test_a_tuning_check_runs_both_settings_as_they_are_on_held_out_seeds(tmp_path, monkeypatch):
    tuned = tmp_path / "maddpgk.yml"
    _with_tuned_file(monkeypatch, "tuned-spread-n3", tuned)
    with pytest.raises(ValueError, match=r"needs .*maddpgk.yml, which does not exist: tune maddpgk first"):
        reproduce.check_plan(reproduce.plan("tuned-spread-n3", "quick", tmp_path))
    # A tuned file replaces zoo/hyperparams/maddpgk.yml whole: the paper's default, then the tuned entries.
    paper = (Path(reproduce.__file__).parent / "hyperparams" / "maddpgk.yml").read_text()
    default = paper[: paper.index("\nsimple_spread_v4:")] + "\n"
    tuned.write_text(default)
    missing = r"has no entry for simple_spread_v4 \{N: 3\} \(or it holds the paper's settings\): tune it first"
    with pytest.raises(ValueError, match=missing):
        reproduce.check_plan(reproduce.plan("tuned-spread-n3", "quick", tmp_path))
    # Nor do the paper's own entries, copied: an N=5 entry beside them leaves N=3 at the paper's settings.
    n5 = "simple_spread_v4_N5:\n  env_kwargs: {N: 5}\n"
    assert n5 in paper
    tuned.write_text(paper.replace(n5, n5 + "  batch_size: 256\n"))
    with pytest.raises(ValueError, match=r"has no entry for simple_spread_v4 \{N: 3\}"):
        reproduce.check_plan(reproduce.plan("tuned-spread-n3", "quick", tmp_path))
    _with_tuned_file(monkeypatch, "tuned-spread-n5", tuned)
    reproduce.check_plan(reproduce.plan("tuned-spread-n5", "quick", tmp_path))
    tuned.write_text(default + "simple_spread_v4:\n  env_kwargs: {N: 3, max_cycles: 25}\n  batch_size: 256\n  k: 1\n")
    planned = reproduce.plan("tuned-spread-n3", "quick", tmp_path)
    reproduce.check_plan(planned)
    assert len(planned.runs) == 2 * 5 and {run.seed for run in planned.runs} == set(reproduce.TUNING_SEEDS)
    for run in planned.runs:
        assert _arg(run.command, "-n") == "150000"
        assert "--hyperparams" not in run.command  # not even the quick budget's warm-up
        is_tuned = planned.labels[run.path] == "MADDPG-K tuned"
        assert ("--conf-file" in run.command) == is_tuned
        assert (_arg(run.command, "--conf-file") == str(tuned)) if is_tuned else True
    keys = estimate.rate_keys(planned)
    settings = {planned.labels[path]: hyperparams for path, (_, hyperparams) in keys.items()}
    assert (settings["MADDPG-K tuned"]["batch_size"], settings["MADDPG-K tuned"]["k"]) == (256, 1)
    assert (settings["MADDPG-K paper settings"]["batch_size"], settings["MADDPG-K paper settings"]["k"]) == (1024, 2)


def test_a_stopped_reproduction_exits_130_with_what_is_left_and_no_traceback(tmp_path, capsys, monkeypatch):
    def stopped(runs, jobs, timeout, on_result):
        on_result(sweep.RunResult(runs[0], "finished", 1.0))
        on_result(sweep.RunResult(runs[1], "stopped", 2.0))
        raise KeyboardInterrupt

    monkeypatch.setattr(sweep, "run_local", stopped)
    argv = ["tag", "--seeds", "0", "--episodes", "4", "-f", str(tmp_path / "logs"), "--out", str(tmp_path / "out")]
    assert reproduce.main(argv) == 130
    err = capsys.readouterr().err
    assert "interrupted: 2 runs not finished; the same command runs them again" in err
    assert "Traceback" not in err
    with open(tmp_path / "logs" / "tag_sweep.csv") as f:
        assert [row["status"] for row in csv.DictReader(f)] == ["finished", "stopped"]


def test_a_run_another_process_writes_fails_the_reproduction_naming_its_holder(tmp_path, capsys, monkeypatch):
    def one_busy(runs, jobs, timeout, on_result):
        for run in runs[:-1]:
            on_result(sweep.RunResult(run, "finished", 1.0))
        on_result(sweep.RunResult(runs[-1], "busy", 0.0, error="held by pid 4242"))

    page = tmp_path / "figure.md"
    page.write_text("the figure\n")
    monkeypatch.setattr(sweep, "run_local", one_busy)
    monkeypatch.setattr(reproduce, "write_figure", lambda *args: {"md": str(page)})
    argv = ["tag", "--seeds", "0", "--episodes", "4", "-f", str(tmp_path / "logs"), "--out", str(tmp_path / "out")]
    assert reproduce.main(argv) == 1
    err = capsys.readouterr().err
    assert "busy: maddpgk/" in err and "held by pid 4242" in err


def test_the_committed_tuned_file_holds_each_tuned_entry_and_the_papers_elsewhere(tmp_path):
    from zoo.config import load_hyperparams

    conf = reproduce.TUNED_DIR / "maddpgk.yml"
    tuned = load_hyperparams("maddpgk", "simple_spread_v4", {"N": 3}, None, conf)
    paper = load_hyperparams("maddpgk", "simple_spread_v4", {"N": 3})
    assert (tuned["k"], tuned["train_freq"], tuned["n_timesteps"]) == (1, 10, 150000)
    assert (paper["k"], paper["train_freq"]) == (2, 100)
    tuned = load_hyperparams("maddpgk", "simple_spread_v4", {"N": 5}, None, conf)
    assert (tuned["k"], tuned["train_freq"], tuned["gradient_steps"], tuned["n_timesteps"]) == (2, 50, 4, 300000)
    assert tuned["policy_kwargs"]["net_arch"] == [256, 256] and tuned["learning_starts"] == 1024
    # Elsewhere it holds the paper's settings.
    assert load_hyperparams("maddpgk", "simple_spread_v4", {"N": 7}, None, conf) == load_hyperparams(
        "maddpgk", "simple_spread_v4", {"N": 7}
    )
    for name in ("tuned-spread-n3", "tuned-spread-n5"):
        reproduce.check_plan(reproduce.plan(name, "long", tmp_path))
        settings = [report._settings_file(v) for v in reproduce.FIGURES[name].variants]
        assert settings == ["zoo/hyperparams/maddpgk.yml", "zoo/hyperparams/tuned/maddpgk.yml"]
    # The competitive entries, from the cross-play studies.
    tag = load_hyperparams("maddpgk", "simple_tag_v4", None, None, conf)
    assert (tag["k"], tag["train_freq"], tag["gradient_steps"], tag["learning_starts"]) == (2, 10, 1, 1024)
    assert tag["learning_rate"] == 1e-3
    adversary = load_hyperparams("maddpgk", "simple_adversary_v3", {"N": 3}, None, conf)
    assert (adversary["gamma"], adversary["batch_size"], adversary["learning_starts"]) == (0.9, 512, 1024)
    assert load_hyperparams("maddpgk", "simple_adversary_v3", {"N": 5}, None, conf) == load_hyperparams(
        "maddpgk", "simple_adversary_v3", {"N": 5}
    )
    for name in ("tuned-tag", "tuned-adversary"):
        reproduce.check_plan(reproduce.plan(name, "long", tmp_path))
    # Each check runs for its tuned entry's n_timesteps, so what it measures is what the entry trains.
    sizes = {"tuned-spread-n3": {"N": 3}, "tuned-spread-n5": {"N": 5}, "tuned-tag": None, "tuned-adversary": {"N": 3}}
    for name in reproduce.TUNING_CHECKS:
        env_id = reproduce.FIGURES[name].env_id
        entry = load_hyperparams("maddpgk", env_id, sizes[name], None, conf)
        planned = reproduce.plan(name, "long", tmp_path)
        assert planned.n_timesteps == entry["n_timesteps"], name
        assert {_arg(run.command, "-n") for run in planned.runs} == {str(entry["n_timesteps"])}, name
