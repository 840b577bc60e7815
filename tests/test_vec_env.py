import numpy as np
import pytest

from sb3_maddpgk.common.vec_env import EnvWorkerError, PettingZooVecEnv, SubprocPettingZooVecEnv
from tests.conftest import random_actions
from tests.toy_envs import LineWorld
from wrappers import make_mpe_env


def _rollout(venv, seed, steps):
    venv.action_space.seed(123)
    trajectory = [venv.reset(seed=seed)]
    for _ in range(steps):
        obs, rewards, dones, infos = venv.step(random_actions(venv))
        trajectory += [obs, rewards, dones.astype(np.float32), venv.positions()]
    return trajectory


CASES = [
    ("simple_spread_v4", {"N": 3}, 3, [18] * 3),
    ("simple_spread_v4", {"N": 7}, 7, [42] * 7),
    ("simple_adversary_v3", {"N": 2}, 3, [8, 10, 10]),
    ("simple_adversary_v3", {"N": 5}, 6, [20] + [22] * 5),
    ("simple_tag_v4", {}, 4, [16, 16, 16, 14]),
    ("simple_tag_v4", {"num_adversaries": 6}, 7, [22] * 6 + [20]),
]


@pytest.mark.parametrize("continuous", [False, True])
@pytest.mark.parametrize("name, kwargs, n_agents, obs_dims", CASES)
def test_stacked_shapes(name, kwargs, n_agents, obs_dims, continuous):
    venv = make_mpe_env(name, n_envs=2, continuous_actions=continuous, **kwargs)
    obs = venv.reset(seed=0)
    assert obs.shape == (2, n_agents, max(obs_dims)) and obs.dtype == np.float32
    assert [venv.agent_groups.groups[g].obs_dim for g in venv.agent_groups.group_index] == obs_dims
    # padding columns of narrower groups are zero
    for i, width in enumerate(obs_dims):
        assert np.all(obs[:, i, width:] == 0)
    venv.action_space.seed(0)
    actions = random_actions(venv)
    assert actions.shape == ((2, n_agents) if not continuous else (2, n_agents, 5))
    obs, rewards, dones, infos = venv.step(actions)
    assert rewards.shape == (2, n_agents) and dones.shape == (2,)
    assert infos[0]["terminated"].shape == (n_agents,)
    assert venv.positions().shape == (2, n_agents, 2)
    venv.close()


@pytest.mark.parametrize("name, kwargs", [("simple_spread_v4", {"N": 4}), ("simple_adversary_v3", {"N": 3})])
def test_positions_are_the_simulator_state(name, kwargs):
    venv = make_mpe_env(name, n_envs=2, **kwargs)
    venv.reset(seed=3)
    venv.action_space.seed(1)
    for _ in range(3):
        venv.step(random_actions(venv))
        for e, env in enumerate(venv.envs):
            world = env.unwrapped.world
            expected = np.stack([agent.state.p_pos for agent in world.agents])
            np.testing.assert_array_equal(venv.positions()[e], expected)


def test_auto_reset_returns_terminal_observation_and_flags_truncation():
    venv = make_mpe_env("simple_spread_v4", n_envs=1, N=3, max_cycles=4)
    venv.reset(seed=0)
    venv.action_space.seed(0)
    total = np.zeros(3)
    for t in range(4):
        actions = random_actions(venv)
        before = venv.positions()[0].copy()
        obs, rewards, dones, infos = venv.step(actions)
        total += rewards[0]
        if t < 3:
            assert not dones[0] and not infos[0]["truncated"].any()
    info = infos[0]
    assert dones[0]
    assert info["truncated"].all() and not info["terminated"].any()
    assert info["TimeLimit.truncated"] is True  # SB3's key for a time limit
    final = info["terminal_observation"]
    assert not np.allclose(final, obs[0])  # obs is the first one of the next episode
    # the final observation holds the agent's own position at columns 2:4 in simple_spread
    np.testing.assert_allclose(final[:, 2:4], info["final_positions"], rtol=1e-6)
    assert not np.allclose(info["final_positions"], venv.positions()[0])
    assert not np.allclose(info["final_positions"], before)  # after the last step, not before it
    assert info["episode"]["l"] == 4
    np.testing.assert_allclose(info["episode"]["agent_returns"], total, rtol=1e-6)
    assert info["episode"]["r"] == pytest.approx(total.sum())
    assert info["episode"]["group_returns"] == {"agent": pytest.approx(total.sum())}


def test_termination_is_not_truncation():
    venv = PettingZooVecEnv([lambda: LineWorld(n_agents=2, max_cycles=10, terminate_at=2)])
    venv.reset(seed=0)
    venv.step(np.ones((1, 2), dtype=np.int64))
    _, _, dones, infos = venv.step(np.ones((1, 2), dtype=np.int64))
    assert dones[0] and infos[0]["terminated"].all() and not infos[0]["truncated"].any()
    assert infos[0]["TimeLimit.truncated"] is False


def test_episode_statistics_sum_rewards():
    venv = PettingZooVecEnv([lambda: LineWorld(n_agents=2, max_cycles=3)])
    venv.reset(seed=5)
    total = np.zeros(2)
    for _ in range(3):
        _, rewards, dones, infos = venv.step(np.full((1, 2), 2))
        total += rewards[0]
    np.testing.assert_allclose(infos[0]["episode"]["agent_returns"], total)
    assert infos[0]["episode"]["r"] == pytest.approx(total.sum())


def test_same_seed_same_trajectory_and_other_seed_differs():
    a = _rollout(make_mpe_env("simple_tag_v4", n_envs=2), seed=7, steps=30)
    b = _rollout(make_mpe_env("simple_tag_v4", n_envs=2), seed=7, steps=30)
    c = _rollout(make_mpe_env("simple_tag_v4", n_envs=2), seed=8, steps=30)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a[0], c[0])


def test_seed_method_seeds_next_reset():
    venv = make_mpe_env("simple_spread_v4", n_envs=2, seed=11)
    first = venv.reset()
    np.testing.assert_array_equal(first, make_mpe_env("simple_spread_v4", n_envs=2).reset(seed=11))
    assert not np.array_equal(first[0], first[1])  # copy i gets seed + i


def test_subprocess_equals_in_process():
    dummy = make_mpe_env("simple_adversary_v3", n_envs=2, N=3, continuous_actions=True)
    subproc = make_mpe_env("simple_adversary_v3", n_envs=2, N=3, continuous_actions=True, vec="subproc")
    try:
        for x, y in zip(_rollout(dummy, 4, 30), _rollout(subproc, 4, 30)):
            np.testing.assert_array_equal(x, y)
        assert subproc.get_attr("max_cycles") == [25, 25]
        assert subproc.env_method("state")[0].shape == dummy.env_method("state")[0].shape
    finally:
        subproc.close()
        dummy.close()


@pytest.mark.slow
def test_subprocess_seed_argument_seeds_like_in_process():
    """``make_mpe_env(..., vec="subproc", seed=s)``: the first reset, given no seed, uses ``s + i``."""
    subproc = make_mpe_env("simple_tag_v4", n_envs=2, vec="subproc", seed=3)
    try:
        firsts = {}
        for seed in (3, 4):
            if seed != 3:
                subproc.seed(seed)
            dummy = make_mpe_env("simple_tag_v4", n_envs=2, seed=seed)
            firsts[seed] = subproc.reset()
            np.testing.assert_array_equal(firsts[seed], dummy.reset())
            np.testing.assert_array_equal(subproc.positions(), dummy.positions())
            dummy.action_space.seed(0)
            for _ in range(5):
                actions = random_actions(dummy)
                for x, y in zip(subproc.step(actions)[:3], dummy.step(actions)[:3]):
                    np.testing.assert_array_equal(x, y)
    finally:
        subproc.close()
    assert not np.array_equal(firsts[3], firsts[4])
    assert not np.array_equal(firsts[3][0], firsts[3][1])  # copy i gets seed + i
    np.testing.assert_array_equal(firsts[4][0], firsts[3][1])


def test_subprocess_worker_error_is_raised_in_parent():
    venv = SubprocPettingZooVecEnv([lambda: LineWorld(n_agents=2, leave_at=1)])
    try:
        venv.reset(seed=0)
        with pytest.raises(EnvWorkerError, match=r"Env worker 0 \(line_world_v0\) raised ValueError .*black_death"):
            venv.step(np.ones((1, 2), dtype=np.int64))
    finally:
        venv.close()


def test_get_attr_set_attr_env_method():
    venv = make_mpe_env("simple_spread_v4", n_envs=2)
    venv.reset()
    assert venv.get_attr("max_cycles") == [25, 25]
    venv.set_attr("max_cycles", 3, indices=[1])
    assert venv.get_attr("max_cycles") == [25, 3]
    assert len(venv.env_method("state")) == 2
    assert venv.possible_agents == ["agent_0", "agent_1", "agent_2"]
    venv.close()


def test_agent_leaving_early_is_rejected():
    venv = PettingZooVecEnv([lambda: LineWorld(n_agents=3, leave_at=2)])
    venv.reset(seed=0)
    venv.step(np.ones((1, 3), dtype=np.int64))
    with pytest.raises(ValueError, match=r"agent_2.*black_death_v3"):
        venv.step(np.ones((1, 3), dtype=np.int64))


def test_env_without_positions_names_agent_positions():
    venv = PettingZooVecEnv([lambda: LineWorld(report_positions=False)])
    venv.reset(seed=0)
    assert not venv.has_positions
    with pytest.raises(ValueError, match="AgentPositions"):
        venv.positions()


def test_wrong_action_shape_is_rejected():
    venv = make_mpe_env("simple_spread_v4", n_envs=2)
    venv.reset()
    with pytest.raises(ValueError, match=r"Expected actions of shape \(2, 3\)"):
        venv.step(np.zeros((2, 4), dtype=np.int64))


def test_not_a_parallel_env_is_rejected():
    with pytest.raises(TypeError, match="ParallelEnv"):
        PettingZooVecEnv([lambda: object()])


def test_learning_on_subprocess_copies_writes_the_buffer_during_steps_and_as_in_process():
    from sb3_maddpgk import MADDPGK
    from tests.conftest import tiny

    assert SubprocPettingZooVecEnv.steps_asynchronously and not PettingZooVecEnv.steps_asynchronously
    models = []
    for vec in ("subproc", "dummy"):
        env = make_mpe_env("simple_spread_v4", N=3, n_envs=2, vec=vec, seed=3, max_cycles=10)
        try:
            model = MADDPGK("MlpPolicy", env, k=1, seed=0, **tiny(learning_starts=20, train_freq=8))
            model.learn(2 * 40)  # rollouts of 8 steps: random ones, the actors', updates, episode ends
        finally:
            env.close()
        models.append(model)
    subproc, dummy = models
    assert subproc.replay_buffer.size() == dummy.replay_buffer.size() == 40 and subproc._pending_transition is None
    for name, rows in dummy.replay_buffer.storage.items():
        np.testing.assert_array_equal(subproc.replay_buffer.storage[name], rows, err_msg=name)
    for a, b in zip(subproc.policy.parameters(), dummy.policy.parameters(), strict=True):
        np.testing.assert_array_equal(a.detach().numpy(), b.detach().numpy())
