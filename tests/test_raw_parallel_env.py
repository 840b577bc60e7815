"""An SB3 + PettingZoo user's first try: a raw mpe2 parallel env handed to the algorithm as it is."""

import numpy as np
from mpe2 import simple_spread_v4, simple_tag_v4

from sb3_maddpgk import MADDPGK
from sb3_maddpgk.common.vec_env import PettingZooVecEnv


def test_a_raw_mpe2_env_trains_with_neighbours_from_its_world():
    env = simple_spread_v4.parallel_env(N=3)
    model = MADDPGK("MlpPolicy", env, k=2, learning_starts=20, batch_size=8, train_freq=10, seed=0)
    model.learn(40)
    assert model.num_timesteps == 40 and model.replay_buffer.size() == 40
    world = [agent.state.p_pos for agent in env.unwrapped.world.agents]
    np.testing.assert_array_equal(model.env.positions()[0], world)
    # the stored neighbour sets are the agent itself first, then the others by distance
    stored = model.replay_buffer.storage["neighbors"][: model.replay_buffer.pos, 0]
    np.testing.assert_array_equal(stored[:, :, 0], np.tile(np.arange(3), (len(stored), 1)))


def test_positions_of_a_raw_mpe2_env_follow_its_steps_and_resets():
    venv = PettingZooVecEnv([lambda: simple_tag_v4.parallel_env(num_adversaries=2, num_obstacles=1)])
    venv.reset(seed=1)
    assert venv.has_positions
    raw = venv.envs[0].unwrapped
    for _ in range(30):  # past the end of an episode (25 cycles): the reset's positions
        venv.step(np.zeros((1, 3), dtype=np.int64))
        np.testing.assert_array_equal(venv.positions()[0], [agent.state.p_pos for agent in raw.world.agents])
