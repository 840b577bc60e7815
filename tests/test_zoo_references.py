import csv
import math
from pathlib import Path

import numpy as np
import pytest

from sb3_maddpgk.common.evaluation import evaluate_policy
from wrappers.mpe import make_mpe_env
from zoo import references
from zoo.plots import drawing, load, plot, statistics
from zoo.references import (
    KEY_COLUMNS,
    NoOpPolicy,
    RandomPolicy,
    SpreadReference,
    evaluate_reference,
    gap_closed,
    load_references,
    move_actions,
)
from zoo.tables import write_csv

PLOT_FIXTURES = Path(__file__).parent / "fixtures" / "monitor_logs"


@pytest.fixture(scope="module")
def spread_results():
    return {
        policy: evaluate_reference(policy, "simple_spread_v4", {"N": 3}, 10, 1000) for policy in references.POLICIES
    }


def test_hungarian_reference_beats_noop_and_random(spread_results):
    reference = spread_results["reference"]["return"]
    for policy in ("no-op", "random"):
        other = spread_results[policy]["return"]
        # the same 10 starting states: the reference does better on every one of them
        assert np.all(reference > other), (policy, reference, other)
    assert spread_results["reference"]["occupied_landmarks"].mean() > 2.0
    assert spread_results["no-op"]["occupied_landmarks"].mean() < 1.0


def test_episode_i_is_reset_with_seed_plus_i(spread_results):
    later = evaluate_reference("no-op", "simple_spread_v4", {"N": 3}, 3, 1007)["return"]
    np.testing.assert_array_equal(later, spread_results["no-op"]["return"][7:10])


def test_noop_policy_leaves_every_agent_still():
    env = make_mpe_env("simple_spread_v4", N=3, seed=0)
    env.reset()
    start = env.positions().copy()
    policy = NoOpPolicy(env)
    actions, _ = policy.predict(None)
    assert actions.shape == (1, 3) and not actions.any()
    env.step(actions)
    np.testing.assert_array_equal(env.positions(), start)  # mpe2 agents start at rest


def test_random_policy_is_seeded_and_covers_every_action():
    env = make_mpe_env("simple_spread_v4", N=3, n_envs=2)
    first, _ = RandomPolicy(env, seed=3).predict(None)
    policy = RandomPolicy(env, seed=3)
    draws = np.stack([policy.predict(None)[0] for _ in range(200)])
    np.testing.assert_array_equal(draws[0], first)
    assert draws.shape == (200, 2, 3)
    assert set(np.unique(draws)) == {0, 1, 2, 3, 4}


def test_random_policy_with_continuous_actions_stays_in_bounds():
    env = make_mpe_env("simple_spread_v4", N=3, continuous_actions=True)
    actions, _ = RandomPolicy(env, seed=0).predict(None)
    space = env.action_space
    assert actions.shape == (1, *space.shape)
    assert np.all(actions >= space.low) and np.all(actions <= space.high)


def test_move_actions_take_the_axis_of_the_larger_error_and_rest_in_the_dead_zone():
    error = np.array([[-1.0, 0.2], [0.3, 0.1], [0.0, -0.5], [0.1, 0.9], [0.01, -0.01]])
    actions = move_actions(error, np.zeros_like(error), coast=0.4, dead_zone=0.05)
    np.testing.assert_array_equal(actions, [1, 2, 3, 4, 0])
    # moving at speed 1 towards a target 0.4 away, the agent coasts there: no push
    assert move_actions(np.array([[0.4, 0.0]]), np.array([[1.0, 0.0]]), coast=0.4, dead_zone=0.05)[0] == 0


def test_spread_reference_with_continuous_actions_pushes_one_hot():
    env = make_mpe_env("simple_spread_v4", N=3, continuous_actions=True, seed=0)
    env.reset()
    actions, _ = SpreadReference(env).predict(None)
    assert actions.shape == (1, 3, 5)
    assert np.all(actions.sum(axis=-1) == 1.0) and set(np.unique(actions)) == {0.0, 1.0}


def test_reference_needs_an_mpe_world():
    with pytest.raises(ValueError, match="simple_push_v3 has no hand-coded reference"):
        references.make_policy("reference", "simple_push_v3", make_mpe_env("simple_push_v3"))
    with pytest.raises(ValueError, match="unknown policy 'greedy'"):
        references.make_policy("greedy", "simple_spread_v4", make_mpe_env("simple_spread_v4"))


def test_evaluate_reference_matches_evaluate_policy():
    env = make_mpe_env("simple_spread_v4", N=3, seed=1000)
    returns, _ = evaluate_policy(SpreadReference(env), env, n_eval_episodes=1, return_episode_rewards=True)
    assert evaluate_reference("reference", "simple_spread_v4", {"N": 3}, 1, 1000)["return"][0] == pytest.approx(
        returns[0]
    )


def test_adversary_results_have_group_returns_and_success_rates():
    results = evaluate_reference("reference", "simple_adversary_v3", {"N": 2}, 4, 1000)
    np.testing.assert_allclose(results["return_adversary"] + results["return_agent"], results["return"], rtol=1e-5)
    assert set(np.unique(results["agent_success"])) <= {0.0, 1.0}
    assert results["agent_goal_distance"].shape == (4,)


def test_gap_closed():
    assert gap_closed(-73.8, -73.8, -27.5) == 0.0
    assert gap_closed(-27.5, -73.8, -27.5) == 1.0
    assert gap_closed(-50.65, -73.8, -27.5) == pytest.approx(0.5)
    assert gap_closed(-80.0, -70.0, -30.0) == pytest.approx(-0.25)
    with pytest.raises(ValueError, match="equals the no-op return"):
        gap_closed(1.0, 2.0, 2.0)


def test_cli_writes_the_csv_and_load_references_reads_it(tmp_path, capsys):
    out = tmp_path / "references.csv"
    assert references.main(["--envs", "simple_adversary_v3", "--N", "2", "--episodes", "2", "--out", str(out)]) == 0
    with open(out, newline="") as f:
        rows = list(csv.DictReader(f))
    header = list(rows[0])
    assert header[: len(KEY_COLUMNS)] == list(KEY_COLUMNS)
    for column in ("return_agent_mean", "return_adversary_mean", "agent_success_mean", "adversary_success_mean"):
        assert column in header
    assert [row["policy"] for row in rows] == ["no-op", "random", "reference"]
    assert {row["env_kwargs"] for row in rows} == {"{N: 2}"}
    printed = capsys.readouterr().out
    assert "| simple_adversary_v3 | {N: 2} | reference |" in printed

    loaded = load_references(out)
    assert list(loaded) == [("simple_adversary_v3", "N2")]
    by_policy = loaded["simple_adversary_v3", "N2"]
    assert by_policy["no-op"]["episodes"] == 2 and by_policy["no-op"]["env_kwargs"] == {"N": 2}
    assert by_policy["reference"]["return_mean"] == pytest.approx(float(rows[2]["return_mean"]))
    assert math.isfinite(by_policy["random"]["return_sem"])


def test_load_references_rejects_another_csv(tmp_path):
    path = tmp_path / "other.csv"
    path.write_text("env,policy\nsimple_spread_v4,no-op\n")
    with pytest.raises(ValueError, match=r"not a references CSV: it has no columns \['env_kwargs'"):
        load_references(path)


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--envs", "simple_spread_v4", "--episodes", "0"], "--episodes must be an integer >= 1, got 0"),
        (["--N", "3"], "--N and --env-kwargs-grid need --envs"),
        (["--envs", "simple_tag_v4", "--N", "3"], "simple_tag_v4 takes no argument 'N'"),
        (["--envs", "simple_spread_v4", "--env-kwargs-grid", "N3"], "expected KEY:V1,V2,..."),
    ],
)
def test_cli_rejects_bad_arguments_before_any_episode(argv, message, tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        references.main([*argv, "--out", str(tmp_path / "r.csv")])
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "r.csv").exists()


def write_spread_references(path, noop=-100.0, reference=-20.0):
    rows = [
        {
            **dict.fromkeys(KEY_COLUMNS, 1),
            "env": "simple_spread_v4",
            "env_kwargs": "{N: 3}",
            "policy": policy,
            "episodes": 10,
            "seed": 1000,
            "return_mean": value,
        }
        for policy, value in (("no-op", noop), ("random", -110.0), ("reference", reference))
    ]
    write_csv(path, rows, KEY_COLUMNS)
    return path


def test_plot_draws_the_references_and_tables_the_gap_closed(tmp_path, capsys):
    path = write_spread_references(tmp_path / "references.csv")
    runs = load.find_runs(PLOT_FIXTURES, ["maddpgk", "maddpg"])
    curves = statistics.learning_curves(runs, bins=10, n_resamples=200)
    figure = drawing.curves_figure(curves, references=load_references(path))
    lines = {line.get_label(): line.get_ydata()[0] for line in figure.axes[0].get_lines()}
    assert lines["no-op (eval)"] == -100.0 and lines["random (eval)"] == -110.0
    assert lines["reference (eval)"] == -20.0

    rows = statistics.final_table(curves, n_resamples=200, references=load_references(path))
    for row in rows:
        assert row["gap_closed"] == pytest.approx((row["final_mean"] + 100.0) / 80.0)
    assert (
        plot.main(
            [
                "-f",
                str(PLOT_FIXTURES),
                "--algos",
                "maddpgk",
                "--out",
                str(tmp_path / "p.png"),
                "--references",
                str(path),
            ]
        )
        == 0
    )
    printed = capsys.readouterr().out
    maddpgk = next(row for row in rows if row["algo"] == "maddpgk")
    assert "| no-op / reference | gap closed |" in printed
    assert f"| -100.00 / -20.00 | {maddpgk['gap_closed']:.2f} |" in printed


def test_plot_rejects_a_references_file_that_is_not_one(tmp_path, capsys):
    (tmp_path / "bad.csv").write_text("a,b\n1,2\n")
    with pytest.raises(SystemExit):
        plot.main(
            ["-f", str(PLOT_FIXTURES), "--out", str(tmp_path / "p.png"), "--references", str(tmp_path / "bad.csv")]
        )
    assert "--references: " in capsys.readouterr().err and not (tmp_path / "p.png").exists()
