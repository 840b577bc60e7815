import glob
import itertools
import math

import numpy as np
import pytest
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from sb3_maddpgk.common.evaluation import evaluate_policy
from tests.zoo_fast import FAST_HYPERPARAMS
from wrappers.mpe import make_mpe_env, make_mpe_parallel_env
from wrappers.task_metrics import (
    BENCHMARKS,
    SUCCESS_DISTANCE,
    AdversaryBenchmark,
    BenchmarkRecorder,
    SpreadBenchmark,
    TagBenchmark,
    benchmark_metrics,
    has_benchmark,
    make_benchmark,
    reported_benchmark,
)
from zoo import experiment, train
from zoo.callbacks import EvalCallback


def parallel_env(name, **kwargs):
    """One mpe2 parallel env with benchmark data, reset, and its world (stepped directly, it never resets itself)."""
    env = make_mpe_parallel_env(name, benchmark_data=True, **kwargs)
    env.reset(seed=0)
    return env, env.unwrapped.world


def step(env):
    """One step with no-op actions: the per-agent infos and whether the episode ended."""
    _, _, terminations, truncations, infos = env.step({agent: 0 for agent in env.agents})
    return infos, all(terminations[a] or truncations[a] for a in infos)


def no_op(venv):
    return np.zeros((venv.num_envs, venv.n_agents), dtype=np.int64)


def distance(a, b):
    return float(np.linalg.norm(a.state.p_pos - b.state.p_pos))


def touching(a, b):
    return distance(a, b) < a.size + b.size


class RandomModel:
    """Discrete random actions, the same for a given seed."""

    def __init__(self, n_agents, seed=0):
        self.n_agents = n_agents
        self.rng = np.random.default_rng(seed)

    def predict(self, obs, state=None, episode_start=None, deterministic=True):
        return self.rng.integers(0, 5, size=(obs.shape[0], self.n_agents)), None


# ------------------------------------------------------------------------------------------------ registry


def test_registry_and_metric_names():
    assert sorted(BENCHMARKS) == ["simple_adversary_v3", "simple_spread_v4", "simple_tag_v4"]
    assert has_benchmark("simple_spread_v4") and not has_benchmark("simple_push_v3")
    assert benchmark_metrics("simple_spread_v4") == ("avg_distance", "collisions", "occupied_landmarks")
    assert benchmark_metrics("simple_tag_v4") == ("touches",)
    assert isinstance(make_benchmark("simple_tag_v4"), TagBenchmark)
    assert make_benchmark("simple_adversary_v3", success_distance=0.3).success_distance == 0.3
    assert AdversaryBenchmark().success_distance == SUCCESS_DISTANCE == 0.1
    with pytest.raises(ValueError, match="'simple_push_v3' has no benchmark metrics.*simple_spread_v4"):
        make_benchmark("simple_push_v3")
    with pytest.raises(ValueError, match="'simple_push_v3' has no benchmark metrics"):
        BenchmarkRecorder("simple_push_v3")
    with pytest.raises(ValueError, match="'nope' has no benchmark metrics"):
        benchmark_metrics("nope")


@pytest.mark.parametrize("value", [0, -0.1, math.inf, math.nan, "0.1", True])
def test_bad_success_distance_is_refused(value):
    with pytest.raises(ValueError, match=f"success_distance must be a positive finite number, got {value!r}"):
        AdversaryBenchmark(success_distance=value)


def test_infos_without_benchmark_data_or_of_another_env_are_refused():
    spread = SpreadBenchmark()
    with pytest.raises(ValueError, match="agent 'agent_0' has no 'benchmark_data'.*benchmark_data=True"):
        spread.step({"agent_0": {"position": np.zeros(2)}})
    with pytest.raises(ValueError, match="non-empty mapping"):
        spread.step({})
    with pytest.raises(ValueError, match="simple_spread_v4: expected a sequence of 4 numbers.*'agent_0', got 3"):
        spread.step({"agent_0": {"benchmark_data": 3}})
    with pytest.raises(ValueError, match="simple_tag_v4: expected a number.*'adversary_0', got \\(1, 2\\)"):
        TagBenchmark().step({"adversary_0": {"benchmark_data": (1, 2)}})
    with pytest.raises(ValueError, match="at least one adversary .* and one good agent"):
        AdversaryBenchmark().step({"agent_0": {"benchmark_data": (0.1, 0.2, 0.2)}})
    with pytest.raises(ValueError, match="the episode has no steps"):
        spread.end_episode()


def test_make_mpe_env_passes_benchmark_data_with_other_env_kwargs():
    env = make_mpe_env("simple_spread_v4", N=4, num_agent_neighbors=2, seed=0, benchmark_data=True)
    assert reported_benchmark(env) == "simple_spread_v4"
    env.reset()
    _, _, _, infos = env.step(no_op(env))
    data = [info["benchmark_data"] for info in infos[0]["agent_infos"].values()]
    assert len(data) == 4 and all(len(d) == 4 for d in data)
    env.close()
    plain = make_mpe_env("simple_spread_v4", N=4, num_agent_neighbors=2, seed=0)
    assert reported_benchmark(plain) is None
    plain.reset()
    _, _, _, infos = plain.step(no_op(plain))
    assert "benchmark_data" not in infos[0]["agent_infos"]["agent_0"]
    plain.close()
    # An environment without metrics reports none even with benchmark data.
    push = make_mpe_env("simple_push_v3", benchmark_data=True)
    assert reported_benchmark(push) is None
    push.close()
    with pytest.raises(ValueError, match="benchmark_data must be True or False, got 'yes'"):
        make_mpe_env("simple_spread_v4", benchmark_data="yes")


# ------------------------------------------------------------------------------------------------ definitions


def test_spread_metrics_match_the_world_positions():
    env, world = parallel_env("simple_spread_v4", N=3, max_cycles=6)
    a0, a1, a2 = world.agents
    lm0, lm1, lm2 = world.landmarks
    # Two agents on top of each other (they collide, then push apart), one sitting on a landmark.
    a0.state.p_pos, a1.state.p_pos, a2.state.p_pos = np.array([0.0, 0.0]), np.array([0.05, 0.0]), np.array([0.8, 0.8])
    lm0.state.p_pos, lm1.state.p_pos = np.array([-0.7, 0.5]), np.array([0.5, -0.6])
    lm2.state.p_pos = a2.state.p_pos.copy()
    benchmark = make_benchmark("simple_spread_v4")
    min_dists, pairs, occupied = [], [], []
    done = False
    while not done:
        infos, done = step(env)
        benchmark.step(infos)
        nearest = [min(distance(a, lm) for a in world.agents) for lm in world.landmarks]
        min_dists.append(sum(nearest))
        occupied.append(sum(d < 0.1 for d in nearest))
        pairs.append(sum(touching(a, b) for a, b in itertools.combinations(world.agents, 2)))
    result = benchmark.end_episode()
    assert len(min_dists) == 6 and pairs[0] == 1 and occupied[-1] == 1
    assert set(result) == {"avg_distance", "collisions", "occupied_landmarks"}
    assert all(isinstance(value, float) for value in result.values())
    assert result["avg_distance"] == pytest.approx(np.mean(min_dists), rel=1e-12)
    assert result["collisions"] == sum(pairs) >= 1
    assert result["occupied_landmarks"] == occupied[-1]
    # end_episode starts a new episode.
    assert benchmark.n_steps == 0
    env.close()


def test_spread_metrics_of_random_episodes_match_the_team_return():
    # Team return of an episode of L steps (local_ratio 0.5): -N/2 * sum of min_dists - colliding pairs.
    n, length = 3, 8
    env = make_mpe_env("simple_spread_v4", N=n, max_cycles=length, seed=5, benchmark_data=True)
    recorder = BenchmarkRecorder("simple_spread_v4")
    returns, lengths = evaluate_policy(
        RandomModel(n, seed=1), env, n_eval_episodes=4, return_episode_rewards=True, callback=recorder
    )
    assert len(recorder.episodes) == 4 and lengths == [length] * 4
    arrays = recorder.arrays()
    assert {name: values.shape for name, values in arrays.items()} == {
        "avg_distance": (4,),
        "collisions": (4,),
        "occupied_landmarks": (4,),
    }
    expected = -0.5 * n * length * arrays["avg_distance"] - arrays["collisions"]
    np.testing.assert_allclose(returns, expected, rtol=1e-5)
    env.close()


def test_tag_touches_match_the_world_positions():
    env, world = parallel_env("simple_tag_v4", num_good=1, num_adversaries=2, num_obstacles=0, max_cycles=5)
    adversaries = [a for a in world.agents if a.adversary]
    good = [a for a in world.agents if not a.adversary]
    good[0].state.p_pos = np.array([0.2, 0.2])
    adversaries[0].state.p_pos = np.array([0.25, 0.2])
    adversaries[1].state.p_pos = np.array([0.2, 0.14])
    benchmark = make_benchmark("simple_tag_v4")
    touches = []
    for _ in range(5):
        infos, done = step(env)
        benchmark.step(infos)
        touches.append(sum(touching(a, g) for a in adversaries for g in good))
        assert all(infos[g.name]["benchmark_data"] == 0 for g in good)
    assert done and touches[0] == 2
    assert benchmark.end_episode() == {"touches": float(sum(touches))}
    env.close()


def test_adversary_success_at_the_last_step():
    env, world = parallel_env("simple_adversary_v3", N=2, max_cycles=2)
    adversary, agent_0, agent_1 = world.agents
    goal = adversary.goal_a

    def place(adversary_offset, agent_0_offset, agent_1_offset):
        for agent, offset in zip(world.agents, (adversary_offset, agent_0_offset, agent_1_offset)):
            agent.state.p_pos = goal.state.p_pos + np.asarray(offset, dtype=float)
            agent.state.p_vel = np.zeros(2)

    strict = make_benchmark("simple_adversary_v3")
    loose = make_benchmark("simple_adversary_v3", success_distance=0.6)
    # First step: a good agent on the goal; last step: none near it, the adversary close.
    place([0.5, 0.0], [0.0, 0.01], [0.3, 0.3])
    infos, _ = step(env)
    strict.step(infos), loose.step(infos)
    place([0.0, 0.06], [0.0, -0.4], [0.3, 0.0])
    infos, done = step(env)
    strict.step(infos), loose.step(infos)
    assert done
    nearest_good = min(distance(a, goal) for a in (agent_0, agent_1))
    adversary_distance = distance(adversary, goal)
    assert nearest_good == pytest.approx(0.3) and adversary_distance == pytest.approx(0.06)
    result = strict.end_episode()
    assert result["agent_goal_distance"] == pytest.approx(nearest_good, rel=1e-9)
    assert result["adversary_goal_distance"] == pytest.approx(adversary_distance, rel=1e-9)
    assert (result["agent_success"], result["adversary_success"]) == (0.0, 1.0)
    loose_result = loose.end_episode()
    assert (loose_result["agent_success"], loose_result["adversary_success"]) == (1.0, 1.0)

    # A good agent within the distance and the adversary outside it.
    env.reset(seed=1)
    goal = adversary.goal_a
    place([0.0, 0.2], [0.5, 0.5], [0.05, 0.0])
    step(env)
    infos, done = step(env)
    strict.step(infos)
    result = strict.end_episode()
    assert done and (result["agent_success"], result["adversary_success"]) == (1.0, 0.0)
    assert result["agent_goal_distance"] == pytest.approx(distance(agent_1, goal), rel=1e-9)
    assert result["agent_goal_distance"] == pytest.approx(0.05)
    assert result["adversary_goal_distance"] == pytest.approx(0.2)
    env.close()


# ------------------------------------------------------------------------------------------------ evaluate_policy


def test_evaluate_policy_callback_sees_every_counted_step():
    env = make_mpe_env("simple_spread_v4", N=3, max_cycles=4, n_envs=2, seed=0, benchmark_data=True)
    calls = []
    ended = []

    def callback(locals_, globals_):
        assert locals_["info"] is locals_["infos"][locals_["i"]]
        assert "agent_infos" in locals_["info"] and locals_["rewards"].shape == (2,)  # team rewards
        np.testing.assert_allclose(locals_["rewards"][locals_["i"]], locals_["info"]["agent_rewards"].sum(), rtol=1e-6)
        calls.append((locals_["i"], locals_["done"], locals_["episode_counts"].tolist()))
        if locals_["done"]:
            ended.append(locals_["info"]["episode"]["r"])

    returns, lengths = evaluate_policy(
        RandomModel(3), env, n_eval_episodes=3, return_episode_rewards=True, callback=callback
    )
    # Episodes are spread as [1, 2] over the copies; copy 0 is no longer reported once its episode is counted.
    assert [i for i, _, _ in calls] == [0, 1] * 4 + [1] * 4
    # As in SB3: the callback sees its own copy's count before this step's episode, earlier copies' after.
    assert [(i, counts) for i, done, counts in calls if done] == [(0, [0, 0]), (1, [1, 0]), (1, [1, 1])]
    assert ended == returns and lengths == [4, 4, 4]
    with pytest.raises(TypeError, match="callback must be callable"):
        evaluate_policy(RandomModel(3), env, n_eval_episodes=1, callback=3)
    env.close()


# ------------------------------------------------------------------------------------------------ zoo.train


@pytest.fixture
def made(monkeypatch):
    """The keyword arguments of every env zoo.train makes, in order."""
    calls = []

    def recording_make_mpe_env(name, **kwargs):
        calls.append(kwargs)
        return make_mpe_env(name, **kwargs)

    monkeypatch.setattr(experiment, "make_mpe_env", recording_make_mpe_env)
    return calls


def test_zoo_train_records_the_metrics_of_each_evaluation(tmp_path, made, capsys):
    argv = [
        "--algo", "maddpgk", "--env", "simple_spread_v4", "--env-kwargs", "N:3", "--seed", "0",
        "-f", str(tmp_path), "--run-name", "spread", "-n", "100", "--eval-freq", "50", "--eval-episodes", "2",
        "-tb", str(tmp_path / "tb"), "--verbose", "1", *FAST_HYPERPARAMS,
    ]  # fmt: skip
    assert train.main(argv) == 0
    # Only the evaluation env reports benchmark data.
    assert [kwargs.get("benchmark_data") for kwargs in made] == [None, True]
    assert all(kwargs["N"] == 3 for kwargs in made)

    path = tmp_path / "maddpgk" / "spread"
    with np.load(path / "evaluations.npz") as evaluations:
        assert sorted(evaluations.files) == sorted(
            ["timesteps", "results", "ep_lengths", "avg_distance", "collisions", "occupied_landmarks"]
        )
        assert evaluations["timesteps"].tolist() == [50, 100]
        for name in ("avg_distance", "collisions", "occupied_landmarks"):
            assert evaluations[name].shape == (2, 2) and evaluations[name].dtype == np.float64
        # The definitions tie the metrics to the team return (N=3, 25 steps, local_ratio 0.5).
        expected = -0.5 * 3 * 25 * evaluations["avg_distance"] - evaluations["collisions"]
        np.testing.assert_allclose(evaluations["results"], expected, rtol=1e-4)
        occupied = evaluations["occupied_landmarks"]
        assert ((occupied >= 0) & (occupied <= 3) & (occupied == np.round(occupied))).all()
        means = evaluations["avg_distance"].mean(axis=1)

    out = capsys.readouterr().out
    eval_lines = [line for line in out.splitlines() if line.startswith("Eval num_timesteps=")]
    assert len(eval_lines) == 2
    assert f"avg_distance {means[0]:.3f}" in eval_lines[0] and "collisions " in eval_lines[0]
    assert "occupied_landmarks " in eval_lines[1]

    files = glob.glob(str(tmp_path / "tb" / "spread_1" / "events.out.tfevents.*"))
    assert len(files) == 1
    events = EventAccumulator(files[0])
    events.Reload()
    scalars = events.Tags()["scalars"]
    assert {"eval/avg_distance", "eval/collisions", "eval/occupied_landmarks", "eval/mean_reward"} <= set(scalars)
    logged = [(e.step, e.value) for e in events.Scalars("eval/avg_distance")]
    assert [step for step, _ in logged] == [50, 100]
    np.testing.assert_allclose([value for _, value in logged], means, rtol=1e-6)


def test_zoo_train_without_metrics_keeps_sb3_arrays_and_each_groups_returns(tmp_path, made):
    argv = [
        "--algo", "maddpgk", "--env", "simple_push_v3", "--seed", "0", "-f", str(tmp_path), "--run-name", "push",
        "-n", "50", "--eval-freq", "50", "--eval-episodes", "1", "--verbose", "0", *FAST_HYPERPARAMS,
    ]  # fmt: skip
    assert train.main(argv) == 0
    assert ["benchmark_data" in kwargs for kwargs in made] == [False, False]
    with np.load(tmp_path / "maddpgk" / "push" / "evaluations.npz") as evaluations:
        assert sorted(evaluations.files) == ["ep_lengths", "results", "results_adversary", "results_agent", "timesteps"]
        np.testing.assert_allclose(
            evaluations["results_adversary"] + evaluations["results_agent"], evaluations["results"], rtol=1e-5
        )


def test_eval_callback_resume_reloads_metrics_or_fills_nan(tmp_path):
    env = make_mpe_env("simple_tag_v4", n_envs=1, seed=0, benchmark_data=True)
    path = tmp_path / "evaluations.npz"
    np.savez(
        path,
        timesteps=np.array([50, 100]),
        results=np.zeros((2, 3)),
        ep_lengths=np.full((2, 3), 25),
        touches=np.arange(6.0).reshape(2, 3),
    )
    callback = EvalCallback(env, n_eval_episodes=3, eval_freq=50, log_path=tmp_path, resume=True)
    assert callback.benchmark == "simple_tag_v4" and callback.metric_names == ("touches",)
    assert callback.evaluations_metrics["touches"] == [[0.0, 1.0, 2.0], [3.0, 4.0, 5.0]]
    assert callback.evaluations_timesteps == [50, 100] and callback.evaluations_length == [[25] * 3] * 2
    # SB3's best_model logic goes on from the best of the kept evaluations.
    assert callback.best_mean_reward == 0.0
    # Each group's returns, which this file lacks, are NaN for the kept evaluations.
    assert callback.group_names == ("adversary", "agent")
    assert np.isnan(callback.evaluations_group_results["adversary"]).all()
    # A file of the wrong shape for the metric (or without it) keeps the evaluations, with NaN metrics.
    np.savez(path, timesteps=np.array([50]), results=np.zeros((1, 3)), ep_lengths=np.full((1, 3), 25))
    callback = EvalCallback(env, n_eval_episodes=3, eval_freq=50, log_path=tmp_path, resume=True)
    assert callback.evaluations_timesteps == [50] and np.isnan(callback.evaluations_metrics["touches"]).all()
    assert np.shape(callback.evaluations_metrics["touches"]) == (1, 3)
    # Evaluations of another number of episodes are not kept; without resume none are.
    assert EvalCallback(env, n_eval_episodes=2, log_path=tmp_path, resume=True).evaluations_timesteps == []
    assert EvalCallback(env, n_eval_episodes=3, log_path=tmp_path).evaluations_timesteps == []
    # Metrics named explicitly must exist; None turns them off.
    with pytest.raises(ValueError, match="'simple_push_v3' has no benchmark metrics"):
        EvalCallback(env, log_path=tmp_path, benchmark="simple_push_v3")
    assert EvalCallback(env, log_path=tmp_path, benchmark=None).metric_names == ()
    env.close()


def test_eval_callback_after_resume_replaces_the_repeated_evaluation(tmp_path):
    from stable_baselines3.common.logger import Logger

    env = make_mpe_env("simple_tag_v4", max_cycles=5, n_envs=1, seed=0, benchmark_data=True)
    path = tmp_path / "evaluations.npz"
    saved_touches = np.array([[1.0, 2.0, 3.0], [-1.0, -1.0, -1.0]])
    np.savez(
        path,
        timesteps=np.array([50, 100]),
        results=np.zeros((2, 3)),
        ep_lengths=np.full((2, 3), 5),
        touches=saved_touches,
    )
    model = RandomModel(4)
    model.num_timesteps, model.logger = 50, Logger(folder=None, output_formats=[])
    model.get_env = lambda: env
    callback = EvalCallback(env, n_eval_episodes=3, eval_freq=50, log_path=tmp_path, verbose=0, resume=True)
    callback.init_callback(model)
    callback.on_training_start({}, {})
    # The run goes on from a checkpoint at step 50: the evaluation at 100 is made again and replaces the old one.
    model.num_timesteps = 100
    assert callback.on_step()
    with np.load(path) as evaluations:
        assert evaluations["timesteps"].tolist() == [50, 100]
        assert evaluations["touches"].shape == (2, 3)
        np.testing.assert_array_equal(evaluations["touches"][0], saved_touches[0])
        touches = evaluations["touches"][1]
        assert ((touches >= 0) & (touches == np.round(touches))).all()
        assert (evaluations["ep_lengths"][1] == 5).all()
        # Each group's returns add up to the team return; the earlier part had none.
        groups = evaluations["results_adversary"] + evaluations["results_agent"]
        assert np.isnan(groups[0]).all()
        np.testing.assert_allclose(groups[1], evaluations["results"][1], rtol=1e-5)
        assert callback.last_mean_reward == pytest.approx(np.mean(evaluations["results"][1]))
    env.close()
