import csv

import numpy as np
import optuna
import pytest

from tests.zoo_fast import FAST_HYPERPARAMS
from wrappers.mpe import make_mpe_env
from zoo import crossplay, optimize, train
from zoo.crossplay import SCORE, GroupMixPolicy, cross_play
from zoo.references import NoOpPolicy, TagReference, evaluate_reference, make_policy

TAG = "simple_tag_v4"
ADVERSARY = "simple_adversary_v3"


class ConstantPolicy:
    """Every agent of every env copy takes ``action``."""

    def __init__(self, venv, action):
        self.venv, self.action = venv, action

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        return np.full((self.venv.num_envs, self.venv.n_agents), self.action, dtype=np.int64), state


@pytest.fixture
def tag_env():
    venv = make_mpe_env(TAG, n_envs=2, seed=0)
    yield venv
    venv.close()


def test_the_playing_group_takes_the_policy_actions_the_others_the_opponents(tag_env):
    agent = tag_env.agent_groups["agent"].indices
    mixed = GroupMixPolicy(ConstantPolicy(tag_env, 4), ConstantPolicy(tag_env, 1), agent)
    actions, _ = mixed.predict(tag_env.reset())
    assert actions.shape == (2, tag_env.n_agents)
    expected = np.ones_like(actions)
    expected[:, agent] = 4
    np.testing.assert_array_equal(actions, expected)


@pytest.mark.parametrize("env_id, env_kwargs", [(TAG, {}), (ADVERSARY, {"N": 3})])
def test_the_reference_against_itself_scores_its_own_group_returns(env_id, env_kwargs):
    # Cross-play of the reference is the reference playing every group: each group's return per agent is the
    # one zoo.references measures on the same episodes (episode i reset with seed + i).
    venv = make_mpe_env(env_id, n_envs=1, **env_kwargs)
    try:
        results = cross_play(make_policy("reference", env_id, venv), venv, env_id, episodes=4, seed=1000)
        groups = venv.agent_groups
    finally:
        venv.close()
    measured = evaluate_reference("reference", env_id, env_kwargs, episodes=4, seed=1000)
    assert set(results) == {*groups.names, SCORE}
    for group in groups:
        assert results[group.name] == pytest.approx(measured[f"return_{group.name}"].mean() / group.size)
    assert results[SCORE] == pytest.approx(sum(results[name] for name in groups.names))


def test_cross_play_tells_a_side_that_stands_still_from_one_that_plays():
    venv = make_mpe_env(TAG, n_envs=1)
    try:
        idle = cross_play(NoOpPolicy(venv), venv, TAG, episodes=4, seed=1000)
        chasing = cross_play(TagReference(venv), venv, TAG, episodes=4, seed=1000)
        # the same episodes again: the same results
        assert cross_play(NoOpPolicy(venv), venv, TAG, episodes=4, seed=1000) == idle
    finally:
        venv.close()
    # Idle adversaries never touch the fleeing reference; idle runners are caught more than fleeing ones.
    assert idle["adversary"] == 0.0 < chasing["adversary"]
    assert idle["agent"] < chasing["agent"]
    assert idle[SCORE] < chasing[SCORE]


def test_cross_play_needs_a_reference_and_several_groups():
    venv = make_mpe_env("simple_spread_v4", n_envs=1, N=3)
    try:
        with pytest.raises(ValueError, match="simple_spread_v4 has one agent group"):
            cross_play(NoOpPolicy(venv), venv, "simple_spread_v4", episodes=1)
        with pytest.raises(ValueError, match="simple_push_v3 has no hand-coded reference to play against"):
            crossplay.check_cross_play_env("simple_push_v3", venv)
        with pytest.raises(ValueError, match="episodes"):
            cross_play(NoOpPolicy(venv), venv, TAG, episodes=0)
    finally:
        venv.close()


@pytest.fixture(scope="module")
def tag_run(tmp_path_factory):
    """A finished tiny run ``maddpgk/tag_s0`` of simple_tag."""
    folder = tmp_path_factory.mktemp("tag")
    argv = [
        "--algo", "maddpgk", "--env", TAG, "--seed", "0", "-f", str(folder), "--run-name", "tag_s0",
        "-n", "200", "--eval-freq", "0", *FAST_HYPERPARAMS, "--verbose", "0",
    ]  # fmt: skip
    assert train.main(argv) == 0
    return folder / "maddpgk" / "tag_s0"


def test_command_scores_runs_and_reference_policies(tag_run, tmp_path, capsys):
    out = tmp_path / "crossplay.csv"
    argv = [str(tag_run), "--policies", "no-op", "reference", "--episodes", "2", "--out", str(out)]
    assert crossplay.main(argv) == 0
    printed = capsys.readouterr().out
    assert "| run | algo | env | env_kwargs | seed | steps | adversary | agent | score |" in printed
    with open(out, newline="") as f:
        rows = list(csv.DictReader(f))
    assert [row["run"] for row in rows] == ["no-op", "reference", str(tag_run)]
    run = rows[2]
    assert (run["algo"], run["env"], run["seed"], run["steps"]) == ("maddpgk", TAG, "0", "200")
    for row in rows:
        assert float(row["score"]) == pytest.approx(float(row["adversary"]) + float(row["agent"]), abs=1e-9)
    # the run's model plays, on the same episodes, what the command's own functions give
    config, model, venv = crossplay.load_run(tag_run)
    try:
        direct = cross_play(model, venv, TAG, episodes=2, seed=1000)
    finally:
        venv.close()
    assert float(run["score"]) == pytest.approx(direct[SCORE])


@pytest.mark.parametrize(
    "extra, message",
    [
        ([], "give run folders, --policies, or both"),
        (["--policies", "no-op"], "--policies needs --env"),
        (["--env", "simple_spread_v4", "--policies", "no-op"], "simple_spread_v4 has one agent group"),
        (["--env", TAG, "--policies", "no-op", "--episodes", "0"], "--episodes"),
        (["nowhere"], "nowhere is not a run of zoo.train"),
    ],
)
def test_bad_command_input_is_a_usage_error(capsys, extra, message):
    with pytest.raises(SystemExit) as error:
        crossplay.main(extra)
    assert error.value.code == 2
    assert message in capsys.readouterr().err


def test_command_refuses_a_run_of_another_env(tag_run, capsys):
    with pytest.raises(SystemExit) as error:
        crossplay.main([str(tag_run), "--env", ADVERSARY, "--policies", "no-op"])
    assert error.value.code == 2
    assert f"--env {ADVERSARY}, but the runs are of {TAG}" in capsys.readouterr().err


def study_argv(log_folder, *extra, env=TAG):
    return [
        "--algo", "maddpgk", "--env", env, "--seed", "0", "-f", str(log_folder), "-n", "200",
        "--hyperparams", "learning_starts:50", "buffer_size:1000", "--eval-episodes", "1", "--verbose", "0",
        "--optimize", "--n-evaluations", "2", *extra,
    ]  # fmt: skip


def test_a_cross_play_study_maximises_the_cross_play_score(tmp_path, capsys):
    assert train.main(study_argv(tmp_path, "--objective", "cross-play", "--n-trials", "1")) == 0
    storage = f"sqlite:///{tmp_path / 'maddpgk' / 'optuna' / 'simple_tag_v4.db'}"
    study = optuna.load_study(study_name="maddpgk_simple_tag_v4", storage=storage)
    (trial,) = study.trials
    assert study.user_attrs["settings"]["objective"] == "cross-play"
    # One seed, measured at each evaluation: the value is its score, the team return kept beside it.
    assert sorted(trial.intermediate_values) == [1, 2]
    assert trial.value == trial.intermediate_values[2] == trial.user_attrs["seed_0_score"]
    assert trial.value == pytest.approx(trial.user_attrs["cross_play_adversary"] + trial.user_attrs["cross_play_agent"])
    assert "seed_0_return" in trial.user_attrs
    best = (tmp_path / "maddpgk" / "optuna" / "maddpgk_simple_tag_v4" / "best.yml").read_text()
    assert f"mean cross-play score {trial.value:.6g}." in best

    # The study keeps its objective: the team return is refused.
    capsys.readouterr()
    with pytest.raises(SystemExit) as error:
        train.main(study_argv(tmp_path, "--n-trials", "1"))
    assert error.value.code == 2
    assert "['objective'] differ" in capsys.readouterr().err


def test_cross_play_study_of_a_cooperative_env_fails_before_any_work(tmp_path, capsys):
    with pytest.raises(SystemExit) as error:
        train.main(study_argv(tmp_path, "--objective", "cross-play", env="simple_spread_v4"))
    assert error.value.code == 2
    assert "simple_spread_v4 has one agent group" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


def test_objective_needs_optimize(tmp_path, capsys):
    argv = [a for a in study_argv(tmp_path, "--objective", "cross-play") if a not in ("--optimize",)]
    argv.remove("--n-evaluations")
    argv.remove("2")
    with pytest.raises(SystemExit) as error:
        train.main(argv)
    assert error.value.code == 2
    assert "--objective 'cross-play' is for hyperparameter tuning: add --optimize" in capsys.readouterr().err


def test_objective_of_defaults_to_the_team_return():
    import argparse

    assert optimize.objective_of(argparse.Namespace()) == "team"
    with pytest.raises(ValueError, match="--objective 'best': expected one of"):
        optimize.objective_of(argparse.Namespace(objective="best"))
