"""The VMAS backend: wrappers.make_vmas_env against the multi-agent vec env interface, and training on it."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from gymnasium import spaces

from tests.conftest import random_actions
from wrappers import make_vmas_env

N_ENVS = 8

vmas = pytest.importorskip("vmas")


@pytest.mark.parametrize("continuous", [False, True])
def test_spaces_shapes_and_dtypes(continuous):
    env = make_vmas_env("simple_spread", n_envs=N_ENVS, N=3, seed=0, continuous_actions=continuous)
    assert env.num_envs == N_ENVS and env.possible_agents == ["agent_0", "agent_1", "agent_2"]
    assert env.observation_space.shape == (3, 14)  # own pos, vel, 3 landmarks, 2 other agents: 2 + 2 + 6 + 4
    if continuous:
        assert isinstance(env.action_space, spaces.Box) and env.action_space.shape == (3, 2)
        assert np.all(env.action_space.low == -1) and np.all(env.action_space.high == 1)
    else:
        assert isinstance(env.action_space, spaces.MultiDiscrete)
        assert list(env.action_space.nvec) == [9, 9, 9]
    obs = env.reset()
    assert obs.shape == (N_ENVS, 3, 14) and obs.dtype == np.float32
    env.action_space.seed(0)
    obs, rewards, dones, infos = env.step(random_actions(env))
    assert obs.shape == (N_ENVS, 3, 14) and obs.dtype == np.float32
    assert rewards.shape == (N_ENVS, 3) and rewards.dtype == np.float32
    assert dones.shape == (N_ENVS,) and dones.dtype == bool and not dones.any()
    assert len(infos) == N_ENVS
    assert infos[0]["terminated"].shape == (3,) and not infos[0]["terminated"].any()
    assert "terminal_observation" not in infos[0]
    assert env.positions().shape == (N_ENVS, 3, 2)


def test_positions_are_the_agents_state():
    # simple_spread's observation starts with the agent's own absolute position: an independent reading of it
    env = make_vmas_env("simple_spread", n_envs=N_ENVS, N=4, seed=1)
    obs = env.reset()
    env.action_space.seed(1)
    for _ in range(3):
        np.testing.assert_allclose(env.positions(), obs[:, :, :2], atol=1e-6)
        np.testing.assert_array_equal(env.positions()[:, 2], env.env.agents[2].state.pos.numpy())
        obs, *_ = env.step(random_actions(env))


def test_scenario_infos_are_each_copys_own():
    env = make_vmas_env("navigation", n_envs=4, n_agents=2, seed=0)
    env.reset()
    _, rewards, _, infos = env.step(np.zeros((4, 2), dtype=np.int64))
    assert set(infos[0]["agent_infos"]) == {"agent_0", "agent_1"}
    for e in range(4):
        agent_info = infos[e]["agent_infos"]["agent_1"]
        assert "pos_rew" in agent_info
        batched = env.env.scenario.info(env.env.agents[1])["pos_rew"].numpy()
        np.testing.assert_array_equal(agent_info["pos_rew"], batched[e])
    assert make_vmas_env("simple_spread", n_envs=2).step(np.zeros((2, 3), int))[3][1]["agent_infos"]["agent_0"] == {}


def test_discrete_action_zero_stays_put():
    env = make_vmas_env("simple_spread", n_envs=N_ENVS, N=1, seed=2)  # one agent: no collisions to push it
    env.reset()
    start = env.positions().copy()
    for _ in range(3):
        env.step(np.zeros((N_ENVS, 1), dtype=np.int64))
    np.testing.assert_array_equal(env.positions(), start)
    env.step(np.full((N_ENVS, 1), 8, dtype=np.int64))  # +u on both axes
    assert (env.positions() > start).all()


@pytest.mark.parametrize("continuous", [False, True])
def test_time_limit_ends_every_copy_as_truncation_with_its_true_last_state(continuous):
    length = 4
    env = make_vmas_env("simple_spread", n_envs=N_ENVS, N=3, seed=3, max_cycles=length, continuous_actions=continuous)
    twin = make_vmas_env("simple_spread", n_envs=N_ENVS, N=3, seed=3, max_cycles=None, continuous_actions=continuous)
    env.reset(), twin.reset()
    env.action_space.seed(3)
    returns = np.zeros((N_ENVS, 3))
    for t in range(length):
        actions = random_actions(env)
        obs, rewards, dones, infos = env.step(actions)
        twin_obs, twin_rewards, twin_dones, _ = twin.step(actions)
        np.testing.assert_array_equal(rewards, twin_rewards)
        returns += rewards
        assert not twin_dones.any()
        assert dones.all() == (t == length - 1) and dones.any() == dones.all()
    for e, info in enumerate(infos):
        np.testing.assert_array_equal(info["terminal_observation"], twin_obs[e])
        np.testing.assert_array_equal(info["final_positions"], twin.positions()[e])
        assert info["TimeLimit.truncated"] is True
        assert info["truncated"].all() and not info["terminated"].any()
        episode = info["episode"]
        assert episode["l"] == length
        np.testing.assert_allclose(episode["agent_returns"], returns[e], rtol=1e-6)
        assert episode["r"] == pytest.approx(returns[e].sum(), rel=1e-6)
        assert episode["group_returns"] == {"agent": pytest.approx(returns[e].sum(), rel=1e-6)}
    # auto-reset: the copies start afresh, and positions are the new state's
    assert not np.allclose(obs, twin_obs)
    np.testing.assert_allclose(env.positions(), obs[:, :, :2], atol=1e-6)
    _, _, dones, infos = env.step(random_actions(env))
    assert not dones.any() and "episode" not in infos[0]


class _EndsAtIndex:
    """simple_spread whose copy e terminates after e + 2 steps: episode ends that differ between copies."""

    @staticmethod
    def scenario():
        from vmas.scenarios.mpe.simple_spread import Scenario as base

        class Scenario(base):
            def make_world(self, batch_dim, device, **kwargs):
                world = super().make_world(batch_dim, device, **kwargs)
                self.t = th.zeros(batch_dim, dtype=th.long, device=device)
                self.limit = th.arange(batch_dim, device=device) + 2
                return world

            def reset_world_at(self, env_index=None):
                super().reset_world_at(env_index)
                if env_index is None:
                    self.t.zero_()
                else:
                    self.t[env_index] = 0

            def post_step(self):
                self.t += 1

            def done(self):
                return self.t >= self.limit

        return Scenario()


def test_terminated_copies_reset_alone():
    env = make_vmas_env(_EndsAtIndex.scenario(), n_envs=4, n_agents=1, seed=4, max_cycles=None)
    env.reset()
    ended = []
    for _ in range(5):
        before = env.positions().copy()
        actions = np.zeros((4, 1), dtype=np.int64)  # stay (one agent, no collisions): only a reset moves it
        obs, _, dones, infos = env.step(actions)
        ended.append(dones.copy())
        for e in range(4):
            if dones[e]:
                assert infos[e]["terminated"].all() and not infos[e]["truncated"].any()
                assert infos[e]["TimeLimit.truncated"] is False
                assert infos[e]["episode"]["l"] == e + 2
                np.testing.assert_array_equal(infos[e]["final_positions"], before[e])
                assert not np.allclose(env.positions()[e], before[e])
            else:
                np.testing.assert_array_equal(env.positions()[e], before[e])
    ended = np.array(ended)
    assert ended[0].tolist() == [False] * 4
    assert ended[1].tolist() == [True, False, False, False]
    assert ended[2].tolist() == [False, True, False, False]
    assert ended[3].tolist() == [True, False, True, False]


def test_seeding_is_reproducible_and_streams_are_separate():
    def rollout(env, other=None, steps=30):
        env.action_space.seed(5)
        if other is not None:
            other.action_space.seed(6)
        out = [env.reset()]
        for _ in range(steps):
            out.append(env.step(random_actions(env))[0])
            if other is not None:  # another VMAS env drawing in between must not change this one's episodes
                other.step(random_actions(other))
        return np.stack(out)

    first = rollout(make_vmas_env("simple_spread", n_envs=4, N=3, seed=7, max_cycles=10))
    noisy_neighbour = make_vmas_env("simple_spread", n_envs=4, N=3, seed=99, max_cycles=3)
    noisy_neighbour.reset()
    second = rollout(make_vmas_env("simple_spread", n_envs=4, N=3, seed=7, max_cycles=10), other=noisy_neighbour)
    np.testing.assert_array_equal(first, second)
    other_seed = rollout(make_vmas_env("simple_spread", n_envs=4, N=3, seed=8, max_cycles=10))
    assert not np.allclose(first[0], other_seed[0])
    env = make_vmas_env("simple_spread", n_envs=4, N=3, max_cycles=10)
    env.seed(7)
    np.testing.assert_array_equal(env.reset(), first[0])
    np.testing.assert_array_equal(env.reset(seed=7), first[0])


def test_heterogeneous_groups_match_mpe2():
    from wrappers import make_mpe_env

    tag = make_vmas_env("simple_tag", n_envs=2, num_good=2, num_adversaries=3, num_obstacles=1)
    mpe_tag = make_mpe_env("simple_tag_v4", num_good=2, num_adversaries=3, num_obstacles=1)
    assert tag.possible_agents == mpe_tag.possible_agents
    assert tag.agent_groups.names == mpe_tag.agent_groups.names == ("adversary", "agent")
    adversary = make_vmas_env("simple_adversary", n_envs=2, N=2)
    mpe_adversary = make_mpe_env("simple_adversary_v3", N=2)
    assert adversary.possible_agents == mpe_adversary.possible_agents
    assert [g.indices.tolist() for g in adversary.agent_groups] == [[0], [1, 2]]
    # the adversary sees no goal: its observation is narrower, and stacked arrays pad it
    widths = {g.name: g.obs_dim for g in adversary.agent_groups}
    assert widths == {"adversary": 8, "agent": 10}
    obs = adversary.reset()
    assert obs.shape == (2, 3, 10) and np.all(obs[:, 0, 8:] == 0) and np.any(obs[:, 1, 8:] != 0)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(scenario="simple_sprad"), r"Unknown VMAS scenario 'simple_sprad'; did you mean 'simple_spread'"),
        (dict(scenario="simple_spread", n_envs=0), r"n_envs must be an integer >= 1, got 0"),
        (dict(scenario="simple_spread", seed=-1), r"seed must be a non-negative integer or None, got -1"),
        (dict(scenario="simple_spread", seed=1.5), r"seed must be .*got 1.5"),
        (dict(scenario="simple_spread", max_cycles=0), r"max_cycles must be an integer >= 1 or None, got 0"),
        (dict(scenario="simple_spread", N=0), r"simple_spread: N must be an integer >= 1, got 0"),
        (dict(scenario="simple_spread", N=3, n_agents=3), r"pass 'N' .* or 'n_agents' .*, not both"),
        (dict(scenario="simple_spread", continuous_actions="yes"), r"continuous_actions must be True or False"),
        (dict(scenario="simple_spread", num_good=2), r"simple_spread: .*num_good.* not used by the scenario"),
        (dict(scenario="simple_spread", device="gpu0"), r"device must be a torch device .*got 'gpu0'"),
    ],
)
def test_arguments_are_checked(kwargs, message):
    with pytest.raises(ValueError, match=message):
        make_vmas_env(**{"n_envs": 2, **kwargs})


def test_team_reward_evaluation():
    from sb3_maddpgk import MADDPGK
    from sb3_maddpgk.common.evaluation import evaluate_policy

    env = make_vmas_env("simple_spread", n_envs=4, N=3, seed=0)
    model = MADDPGK("MlpPolicy", env, k=1, seed=0)
    returns, lengths = evaluate_policy(model, env, n_eval_episodes=8, return_episode_rewards=True)
    assert lengths == [25] * 8 and len(set(returns)) == 8


@pytest.mark.parametrize("algo", ["MADDPGK", "MADDPG", "IDDPG"])
@pytest.mark.parametrize("continuous", [False, True])
def test_algorithms_learn_save_and_load(algo, continuous, tmp_path):
    import sb3_maddpgk

    cls = getattr(sb3_maddpgk, algo)
    kwargs = {"k": 2} if algo == "MADDPGK" else {}
    env = make_vmas_env("simple_spread", n_envs=16, N=3, seed=0, continuous_actions=continuous, max_cycles=10)
    model = cls("MlpPolicy", env, learning_starts=160, train_freq=5, gradient_steps=1, batch_size=32, seed=0, **kwargs)
    model.learn(16 * 30)
    assert model.num_timesteps == 480
    assert model.replay_buffer.size() == 30  # one row per vec-env step, holding all 16 copies
    assert len(model.ep_info_buffer) == 16 * 3  # three full episodes of every copy
    assert model._n_updates == 4  # after vec-env steps 15, 20, 25 and 30
    obs = env.reset()
    actions, _ = model.predict(obs, deterministic=True)
    assert actions.shape == (16, *env.action_space.shape)
    model.save(tmp_path / "model")
    loaded = cls.load(tmp_path / "model", env=env)
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], actions)


@pytest.mark.skipif(th.cuda.is_available(), reason="checks the error on a machine without CUDA")
def test_cuda_without_a_device_is_refused_up_front():
    with pytest.raises(ValueError, match=r"device='cuda' was asked for, but torch sees no CUDA device"):
        make_vmas_env("simple_spread", n_envs=2, device="cuda")


@pytest.mark.skipif(not th.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_keeps_tensors_on_the_device():
    env = make_vmas_env("simple_spread", n_envs=N_ENVS, N=3, seed=0, device="cuda", max_cycles=3)
    obs = env.reset()
    assert isinstance(obs, np.ndarray) and env.env.agents[0].state.pos.device.type == "cuda"
    env.action_space.seed(0)
    for _ in range(3):
        obs, rewards, dones, infos = env.step(random_actions(env))
    assert dones.all() and infos[0]["terminal_observation"].shape == (3, 14)
    np.testing.assert_allclose(env.positions(), obs[:, :, :2], atol=1e-6)


@pytest.mark.slow
def test_benchmark_collects_exactly_the_steps_it_times():
    from zoo.benchmark.vmas import collect_steps_per_second, collection_models, evaluate

    models = collection_models(n_agents=3, n_envs=4, k=2, steps=25)
    for name, model in models.items():
        before = model.num_timesteps
        assert collect_steps_per_second(model, 25) > 0
        assert model.num_timesteps - before == 25 * 4, name  # one train_freq per learn() call, no more
        assert model._n_updates == 0, name  # gradient_steps=0: collection only
    assert models["collect_random"].num_timesteps < models["collect_random"].learning_starts
    assert models["collect_actor"].num_timesteps > models["collect_actor"].learning_starts
    noop = evaluate(lambda obs: np.zeros(obs.shape[:2], dtype=np.int64), n_episodes=3, seed=5)
    again = evaluate(lambda obs: np.zeros(obs.shape[:2], dtype=np.int64), n_episodes=3, seed=5)
    assert noop == again and len(noop) == 3 and all(r < 0 for r in noop)


def test_benchmark_reference_policy_covers_the_landmarks():
    from zoo.benchmark.vmas import reference_actions

    env = make_vmas_env("simple_spread", n_envs=16, N=3, seed=11, max_cycles=None)
    obs = env.reset()

    def uncovered(obs):  # sum over landmarks of the nearest agent's distance, per copy
        offsets = obs[:, :, 4:10].reshape(16, 3, 3, 2)
        return np.linalg.norm(offsets, axis=-1).min(axis=1).sum(axis=1)

    start = uncovered(obs)
    actions = reference_actions(obs)
    assert actions.shape == (16, 3) and actions.min() >= 0 and actions.max() <= 8
    for _ in range(40):
        obs, *_ = env.step(reference_actions(obs))
    assert (uncovered(obs) < 0.5 * start).mean() > 0.8
