import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

from tests.toy_envs import LineWorld
from wrappers import (
    MPE_ENVS,
    AgentPositions,
    make_mpe_env,
    make_mpe_parallel_env,
    mpe_positions_and_velocities,
)


@pytest.mark.parametrize("name", sorted(MPE_ENVS))
def test_every_mpe_env_passes_the_parallel_api_test_with_positions(name):
    env = make_mpe_parallel_env(name)
    parallel_api_test(env, num_cycles=30)
    _, infos = env.reset(seed=0)
    world = env.unwrapped.world
    for i, agent in enumerate(env.possible_agents):
        np.testing.assert_array_equal(infos[agent]["position"], world.agents[i].state.p_pos)


@pytest.mark.parametrize("continuous", [False, True])
def test_padded_env_passes_the_parallel_api_test(continuous):
    env = make_mpe_parallel_env("simple_adversary_v3", pad=True, continuous_actions=continuous)
    parallel_api_test(env, num_cycles=30)
    widths = {env.observation_space(a).shape for a in env.possible_agents}
    assert widths == {(10,)}


def test_positions_are_copies_not_views():
    env = make_mpe_parallel_env("simple_spread_v4")
    _, infos = env.reset(seed=0)
    first = infos["agent_0"]["position"].copy()
    for _ in range(3):
        env.step({a: 4 for a in env.agents})
    np.testing.assert_array_equal(infos["agent_0"]["position"], first)


def test_positions_and_velocities_are_the_world_state_after_steps():
    env = make_mpe_parallel_env("simple_spread_v4", N=3, position_fn=mpe_positions_and_velocities)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    world = env.unwrapped.world
    for _ in range(4):
        _, _, _, _, infos = env.step({a: int(rng.integers(1, 5)) for a in env.agents})
        for i, agent in enumerate(env.possible_agents):
            state = world.agents[i].state
            reported = infos[agent]["position"]
            assert reported.dtype == np.float64 and reported.shape == (4,)
            np.testing.assert_array_equal(reported, [*state.p_pos, *state.p_vel])
    # The agents move: the velocities are not all zero.
    assert np.abs(np.stack([infos[a]["position"][2:] for a in env.possible_agents])).max() > 0
    first = infos["agent_0"]["position"].copy()
    env.step({a: 4 for a in env.agents})
    np.testing.assert_array_equal(infos["agent_0"]["position"], first)  # copies, not views of the state


def test_vec_env_positions_with_velocities_have_four_columns():
    venv = make_mpe_env("simple_spread_v4", n_envs=2, seed=0, N=3, position_fn=mpe_positions_and_velocities)
    venv.reset()
    venv.step(np.ones((2, 3), dtype=np.int64))
    positions = venv.positions()
    assert positions.shape == (2, 3, 4)
    for e, env in enumerate(venv.envs):
        for i, agent in enumerate(env.unwrapped.world.agents):
            np.testing.assert_array_equal(positions[e, i], [*agent.state.p_pos, *agent.state.p_vel])
    venv.close()


def test_user_position_fn():
    env = AgentPositions(
        LineWorld(report_positions=False), position_fn=lambda e: {a: np.array([7.0]) for a in e.possible_agents}
    )
    _, infos = env.reset(seed=0)
    assert infos["agent_0"]["position"].tolist() == [7.0]
    parallel_api_test(env, num_cycles=10)


def test_agent_positions_needs_a_position_fn_outside_mpe():
    with pytest.raises(TypeError, match="position_fn"):
        AgentPositions(LineWorld())


def test_bounded_observations_are_fixed_size():
    small = make_mpe_env("simple_spread_v4", N=4, num_agent_neighbors=2, num_landmark_neighbors=2)
    large = make_mpe_env("simple_spread_v4", N=9, num_agent_neighbors=2, num_landmark_neighbors=2)
    assert small.reset().shape[-1] == large.reset().shape[-1]


def test_unknown_env_lists_valid_names():
    with pytest.raises(ValueError, match=r"Unknown environment 'simple_sprad_v3' \(did you mean 'simple_spread_v4'"):
        make_mpe_env("simple_sprad_v3")


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"num_good": 2}, r"simple_spread_v4 takes no argument 'num_good'; valid arguments are \[.*'N'"),
        ({"N": 0}, "N must be an integer >= 1, got 0"),
        ({"N": "3"}, "N must be an integer >= 1, got '3'"),
        ({"continuous_actions": 1}, "continuous_actions must be True or False"),
        ({"local_ratio": 2.0}, "rejected"),
        # mpe2 compared the value with a float and raised a bare TypeError
        ({"local_ratio": "x"}, r"^simple_spread_v4 rejected \{'local_ratio': 'x'\}: '<=' not supported"),
        # beyond an index-sized integer, mpe2 raised OverflowError
        ({"num_agent_neighbors": 10**30}, r"^simple_spread_v4: num_agent_neighbors must be at most 2\*\*63 - 1"),
    ],
)
def test_bad_env_kwargs_are_named(kwargs, message):
    with pytest.raises(ValueError, match=message):
        make_mpe_env("simple_spread_v4", **kwargs)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"vec": "threads"}, "Unknown vec 'threads'"),
        ({"n_envs": 0}, "n_envs must be an integer >= 1"),
        ({"seed": 1.5}, "seed"),
    ],
)
def test_bad_factory_arguments_are_named(kwargs, message):
    with pytest.raises(ValueError, match=message):
        make_mpe_env("simple_spread_v4", **kwargs)


def test_make_vmas_env_without_vmas_names_the_extra(monkeypatch):
    import subprocess
    import sys

    from wrappers import make_vmas_env

    monkeypatch.setitem(sys.modules, "vmas", None)  # `import vmas` now raises ImportError
    with pytest.raises(ImportError, match=r'pip install "sb3-maddpgk\[vmas\]"'):
        make_vmas_env("simple_spread", n_envs=2)
    # and `import wrappers` itself needs no vmas: a fresh interpreter where vmas cannot be imported
    code = "import sys; sys.modules['vmas'] = None; import wrappers; print(wrappers.make_vmas_env.__name__)"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "make_vmas_env"
