import csv
import shlex

import pytest

from zoo import reproduce
from zoo.utils import load_run_config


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


def test_dry_run_prints_the_commands_and_trains_nothing(tmp_path, capsys):
    assert reproduce.main(["spread", "--sizes", "3", "--seeds", "0", "-f", str(tmp_path), "--dry-run"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 4
    assert all("-m zoo.train" in line for line in lines)
    assert not any(tmp_path.iterdir())


def test_bad_command_line_exits_2_before_any_run(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        reproduce.main(["spread", "--sizes", "1", "-f", str(tmp_path)])
    assert exit_info.value.code == 2
    assert "sizes must be >= 2 agents" in capsys.readouterr().err
    assert not tmp_path.exists() or not any(tmp_path.iterdir())


def test_reproduction_trains_plots_and_records_the_critic_input_width(tmp_path, capsys):
    """A tiny spread reproduction: MADDPG-K's critic input is the same at N=3 and N=5 with bounded
    observations, MADDPG's grows; every file of the figure is written; a second call skips the runs."""
    out = tmp_path / "figures"
    argv = ["spread", "--sizes", "3", "5", "--seeds", "0", "--episodes", "4", "--observations", "bounded"]
    argv += ["-f", str(tmp_path / "logs"), "--out", str(out), "--jobs", "2"]
    assert reproduce.main(argv) == 0
    for name in ("spread.png", "spread.csv", "spread_final.csv", "spread_runs.csv", "spread.md"):
        assert (out / name).stat().st_size > 0, name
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
        config = load_run_config(row["run_dir"])
        assert config["env_kwargs"]["num_agent_neighbors"] == 2
        assert config["n_agents"] == int(row["N"])
    text = (out / "spread.md").read_text()
    assert "## Critic input width" in text and "agent:115" in text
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


def test_runtime_times_each_algorithm_and_mpe2_and_writes_its_figure(tmp_path):
    # A small batch so the warm-up past it is short; the timed part still includes updates.
    rows = reproduce.runtime([3], episodes=4, repeats=1, verbose=False, overrides={"batch_size": 64})
    assert [row["algo"] for row in rows] == ["maddpgk", "maddpg", "mpe2"]
    for row in rows:
        assert row["n_agents"] == 3
        assert 0 < row["min"] <= row["seconds_per_100_episodes"] <= row["max"]
    assert rows[0]["critic_input_dims"] == "agent:69"
    files = reproduce.write_runtime(rows, tmp_path, "quick")
    assert files["png"].stat().st_size > 0
    with open(files["csv"]) as f:
        assert len(list(csv.DictReader(f))) == 3
    assert "| 3 | maddpgk |" in files["md"].read_text()
    with pytest.raises(ValueError, match="episodes must be an integer >= 1, got 0"):
        reproduce.runtime([3], episodes=0, repeats=1)
