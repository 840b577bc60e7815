import gymnasium as gym
import numpy as np
import pytest
import torch as th

import sb3_maddpgk.maddpgk.maddpgk as maddpgk_module
from sb3_maddpgk import IDDPG, MADDPG, MADDPGK, __version__
from sb3_maddpgk.common.evaluation import evaluate_policy
from sb3_maddpgk.common.neighbors import Embedding, Lookahead
from sb3_maddpgk.common.vec_env import PettingZooVecEnv
from tests.conftest import tiny
from tests.toy_envs import LineWorld
from wrappers import make_mpe_env, mpe_positions_and_velocities

# Learning from step 40, an update every 20 steps: a learn(60) makes updates.
TINY = tiny(learning_starts=40, train_freq=20)

ENVS = {
    "simple_spread_v4": ({"N": 3}, {"agent": 1}),
    "simple_adversary_v3": ({"N": 2}, {"adversary": 1, "agent": 1}),
    "simple_tag_v4": ({"num_obstacles": 1}, {"adversary": 1, "agent": 1}),
}


@pytest.mark.parametrize("k", [None, 0, 2, "dict"])
@pytest.mark.parametrize("continuous", [False, True])
@pytest.mark.parametrize("name", sorted(ENVS))
def test_learn_runs_everywhere(name, continuous, k):
    env_kwargs, k_dict = ENVS[name]
    env = make_mpe_env(name, n_envs=2, seed=0, continuous_actions=continuous, max_cycles=10, **env_kwargs)
    model = MADDPGK("MlpPolicy", env, k=k_dict if k == "dict" else k, seed=0, **TINY)
    model.learn(120)
    assert model.num_timesteps == 120
    assert model._n_updates > 0
    assert model.replay_buffer.size() == 60
    for p in model.policy.parameters():
        assert th.isfinite(p).all()
    actions, _ = model.predict(env.reset(), deterministic=True)
    assert actions.shape == (2, *env.action_space.shape)


def _line_env(**kwargs):
    return PettingZooVecEnv([lambda: LineWorld(**kwargs)])


def test_buffer_neighbors_are_agents_sorted_by_distance():
    model = MADDPGK("MlpPolicy", _line_env(n_agents=4, max_cycles=3), k=2, seed=1, learning_starts=10_000)
    model.learn(30)
    buffer = model.replay_buffer
    size = buffer.size()
    for field, nb_field in (("observations", "neighbors"), ("next_observations", "next_neighbors")):
        x = buffer.storage[field][:size, 0, :, 0]  # LineWorld observes its position
        neighbors = buffer.storage[nb_field][:size, 0]
        for t in range(size):
            for i in range(4):
                order = sorted(range(4), key=lambda j: (abs(x[t, j] - x[t, i]), j != i, j))
                assert neighbors[t, i].tolist() == order[:3]


def test_truncation_is_not_stored_as_termination_and_keeps_the_final_observation():
    model = MADDPGK("MlpPolicy", _line_env(n_agents=2, max_cycles=2), k=1, seed=0, learning_starts=10_000)
    model.learn(20)
    buffer = model.replay_buffer
    assert buffer.storage["dones"][: buffer.size()].sum() == 0
    obs, next_obs = buffer.storage["observations"][:20, 0], buffer.storage["next_observations"][:20, 0]
    actions = buffer.storage["actions"][:20, 0].argmax(-1) - 1  # one-hot of {-1, 0, +1}
    # the next observation is where the agent moved to, also at the end of an episode
    np.testing.assert_array_equal(next_obs[..., 0], obs[..., 0] + actions)


def test_termination_is_stored():
    model = MADDPGK(
        "MlpPolicy", _line_env(n_agents=2, max_cycles=10, terminate_at=2), k=1, seed=0, learning_starts=10_000
    )
    model.learn(20)
    dones = model.replay_buffer.storage["dones"][:20, 0]
    np.testing.assert_array_equal(dones[:, 0], np.tile([0.0, 1.0], 10))


@pytest.mark.parametrize("k", [None, 1])
def test_targets_bootstrap_unless_terminated(monkeypatch, k):
    model = MADDPGK("MlpPolicy", _line_env(n_agents=3, max_cycles=3, terminate_at=2), k=k, seed=0, gamma=0.5, **TINY)
    model.learn(60)
    critic_target = model.policy.critic_targets["agent"]
    last = [m for m in critic_target.modules() if hasattr(m, "weight")][-1]
    with th.no_grad():
        last.weight.zero_()
        last.bias.fill_(4.0)
    data = model.replay_buffer.sample(64)
    assert 0 < data.dones.mean() < 1
    monkeypatch.setattr(model.replay_buffer, "sample", lambda *args, **kwargs: data)
    captured = []
    real_mse = maddpgk_module.F.mse_loss
    monkeypatch.setattr(
        maddpgk_module.F, "mse_loss", lambda q, target, **kw: captured.append(target) or real_mse(q, target, **kw)
    )
    model.train(gradient_steps=1, batch_size=64)
    expected = data.rewards.T + 0.5 * (1 - data.dones.T) * 4.0
    th.testing.assert_close(captured[0], expected)


def test_save_load_same_predictions_and_training_resumes(tmp_path):
    env = make_mpe_env("simple_tag_v4", n_envs=2, seed=0, max_cycles=10)
    model = MADDPGK("MlpPolicy", env, k={"adversary": 1, "agent": 1}, seed=0, **TINY)
    model.learn(100)
    model.save(tmp_path / "model")
    model.save_replay_buffer(tmp_path / "buffer")
    loaded = MADDPGK.load(tmp_path / "model", env=env)
    obs = env.reset(seed=5)
    np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0])
    for a, b in zip(model.policy.state_dict().values(), loaded.policy.state_dict().values()):
        th.testing.assert_close(a, b)
    assert loaded.k == {"adversary": 1, "agent": 1} and loaded.sb3_maddpgk_version == __version__
    saved_adam = model.policy.critics["adversary"].optimizer.state_dict()["state"]
    loaded_adam = loaded.policy.critics["adversary"].optimizer.state_dict()["state"]
    th.testing.assert_close(saved_adam[0]["exp_avg"], loaded_adam[0]["exp_avg"])
    loaded.load_replay_buffer(tmp_path / "buffer")
    assert loaded.replay_buffer.size() == model.replay_buffer.size()
    loaded.learn(40, reset_num_timesteps=False)
    assert loaded.num_timesteps == model.num_timesteps + 40 and loaded._n_updates > model._n_updates


def _ranked(points, i, k):
    """Agent i, then its k nearest agents by (squared distance, index)."""
    order = sorted(range(len(points)), key=lambda j: (j != i, float(np.sum((points[j] - points[i]) ** 2)), j))
    return order[: k + 1]


def test_lookahead_metric_trains_saves_and_loads(tmp_path):
    env = make_mpe_env("simple_spread_v4", N=3, seed=0, position_fn=mpe_positions_and_velocities)
    model = MADDPGK("MlpPolicy", env, k=1, metric=Embedding(Lookahead(1.0)), seed=0, **TINY)
    model.learn(300)
    assert model.num_timesteps == 300 and model._n_updates > 0
    # simple_spread observes [v, p, ...] of the agent: the stored index sets rank the agents by p + 1.0 * v.
    buffer = model.replay_buffer
    differ = 0
    for field, nb_field in (("observations", "neighbors"), ("next_observations", "next_neighbors")):
        obs = buffer.storage[field][: buffer.size(), 0].astype(np.float64)
        neighbors = buffer.storage[nb_field][: buffer.size(), 0]
        for t in range(buffer.size()):
            velocity, position = obs[t, :, 0:2], obs[t, :, 2:4]
            for i in range(3):
                assert neighbors[t, i].tolist() == _ranked(position + velocity, i, 1), (field, t, i)
                differ += _ranked(position, i, 1) != _ranked(position + velocity, i, 1)
    assert differ > 0  # where the agents stand would have given other neighbours
    model.save(tmp_path / "lookahead")
    loaded = MADDPGK.load(tmp_path / "lookahead", env=env)
    assert loaded.metric == Embedding(Lookahead(1.0)) and loaded.search.metric_kind == "embedding"
    obs = env.reset(seed=3)
    np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0])
    positions = env.positions()
    assert positions.shape == (1, 3, 4)
    np.testing.assert_array_equal(loaded.search(positions), model.search(positions))
    loaded.learn(40, reset_num_timesteps=False)
    assert loaded.num_timesteps == 340


def test_load_without_env_predicts(tmp_path):
    env = make_mpe_env("simple_spread_v4", seed=0)
    model = MADDPG("MlpPolicy", env, seed=0, **TINY)
    model.save(tmp_path / "m.zip")
    loaded = MADDPG.load(tmp_path / "m.zip")
    obs = env.reset(seed=1)
    np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0])
    with pytest.raises(ValueError, match="No env"):
        loaded.learn(10)


def _trained_parameters(seed):
    env = make_mpe_env("simple_adversary_v3", N=2, max_cycles=10)
    model = MADDPGK("MlpPolicy", env, k=1, seed=seed, **TINY)
    model.learn(100)
    return [p.detach().clone() for p in model.policy.parameters()], model.replay_buffer.storage["observations"][
        :50
    ].copy()


def test_same_seed_same_result():
    params_a, obs_a = _trained_parameters(3)
    params_b, obs_b = _trained_parameters(3)
    params_c, obs_c = _trained_parameters(4)
    np.testing.assert_array_equal(obs_a, obs_b)
    for a, b in zip(params_a, params_b):
        th.testing.assert_close(a, b, rtol=0, atol=0)
    assert not np.array_equal(obs_a, obs_c)


def test_predict_dict_in_dict_out():
    from wrappers import make_mpe_parallel_env

    parallel = make_mpe_parallel_env("simple_tag_v4", continuous_actions=True)
    model = MADDPGK("MlpPolicy", parallel, k=1, seed=0, **TINY)  # a ParallelEnv is wrapped
    obs, _ = parallel.reset(seed=0)
    actions, _ = model.predict(obs, deterministic=True)
    assert set(actions) == set(parallel.possible_agents)
    for agent, action in actions.items():
        assert parallel.action_space(agent).contains(action.astype(np.float32))
    parallel.step(actions)


def test_mpe_spread_is_learnable_api_smoke():
    env = make_mpe_env("simple_spread_v4", N=5, seed=0)
    model = MADDPGK("MlpPolicy", env, k=2, seed=0, **TINY).learn(60)
    mean, std = evaluate_policy(model, env, n_eval_episodes=2)
    assert np.isfinite(mean) and std >= 0


def test_maddpg_and_iddpg_fix_k():
    env = make_mpe_env("simple_spread_v4", seed=0)
    assert MADDPG("MlpPolicy", env, **TINY).k is None
    assert IDDPG("MlpPolicy", env, **TINY).k == 0
    assert IDDPG("MlpPolicy", env, **TINY).policy.critic_input_dims == {"agent": 18 + 5}
    assert MADDPG("MlpPolicy", env, **TINY).policy.critic_input_dims == {"agent": 3 * (18 + 5)}
    with pytest.raises(TypeError, match="MADDPG fixes k"):
        MADDPG("MlpPolicy", env, k=2)


def test_maddpg_and_iddpg_need_no_positions():
    env = _line_env(report_positions=False)
    # LineWorld: observation 1, Discrete(3); MADDPG's critic sees all 3 agents, IDDPG's the agent alone.
    for cls, width in ((MADDPG, 3 * (1 + 3)), (IDDPG, 1 + 3)):
        model = cls("MlpPolicy", env, **TINY).learn(60)
        assert model.policy.critic_input_dims == {"agent": width}
        assert model.replay_buffer.neighbor_width is None and "neighbors" not in model.replay_buffer.storage
        assert model.replay_buffer.size() == 60
        assert model._n_updates > 0


@pytest.mark.parametrize(
    "make, kwargs, error, message",
    [
        (lambda: gym.make("CartPole-v1"), {}, TypeError, "MultiAgentVecEnv or a PettingZoo ParallelEnv"),
        (lambda: "simple_spread_v4", {}, TypeError, r"make_mpe_env\('simple_spread_v4'\)"),
        (lambda: _line_env(report_positions=False), {"k": 2}, ValueError, "AgentPositions"),
        (lambda: _line_env(), {"k": -1}, ValueError, "-1"),
        (lambda: _line_env(), {"k": 1.5}, TypeError, "1.5"),
        (lambda: _line_env(), {"k": {"enemy": 1}}, ValueError, "enemy"),
        (lambda: _line_env(), {"batch_size": 0}, ValueError, "batch_size must be an integer >= 1, got 0"),
        (lambda: _line_env(), {"gamma": 1.5}, ValueError, "gamma"),
        (lambda: _line_env(), {"tau": 0}, ValueError, "tau"),
        (lambda: _line_env(), {"neighbor_search": "octree"}, ValueError, "octree"),
        (lambda: _line_env(), {"policy_kwargs": {"action_mode": "tanh"}}, ValueError, "tanh"),
    ],
)
def test_bad_input_is_named_before_training(make, kwargs, error, message):
    with pytest.raises(error, match=message):
        MADDPGK("MlpPolicy", make(), **kwargs)


def test_wrong_observation_shape_to_predict():
    model = MADDPGK("MlpPolicy", make_mpe_env("simple_spread_v4"), **TINY)
    with pytest.raises(ValueError, match=r"observation shape \(3, 17\)"):
        model.predict(np.zeros((3, 17), dtype=np.float32))


def test_mismatched_env_is_rejected(tmp_path):
    model = MADDPGK("MlpPolicy", make_mpe_env("simple_spread_v4", N=3), **TINY)
    with pytest.raises(ValueError, match="differ"):
        model.set_env(make_mpe_env("simple_spread_v4", N=4))
    model.save(tmp_path / "m")
    with pytest.raises(ValueError, match="Observation spaces do not match"):
        MADDPGK.load(tmp_path / "m", env=make_mpe_env("simple_spread_v4", N=4))


def test_corrupt_save_file_is_named(tmp_path):
    path = tmp_path / "broken.zip"
    path.write_bytes(b"this is not a zip file")
    with pytest.raises(ValueError, match="broken.zip"):
        MADDPGK.load(path)


def test_a_batch_too_large_for_memory_is_refused_before_training():
    # sampling 10**13 rows once failed inside NumPy at the first update
    with pytest.raises(MemoryError, match=r"batch_size=10000000000000: a sampled batch needs \d+ bytes .* only \d+"):
        MADDPGK("MlpPolicy", _line_env(), batch_size=10**13)
