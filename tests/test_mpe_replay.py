"""The installed mpe2 reproduces, bit for bit, rollouts recorded under mpe2 1.1.1.

mpe2 1.2.0 renamed ``simple_spread_v3`` and ``simple_tag_v3`` to ``_v4``; with the default arguments
the dynamics must be unchanged. ``tests/fixtures/mpe_replay/mpe2-1.1.1.npz`` was recorded by
``tests/fixtures/mpe_replay/record.py`` (its docstring has the command and the layout); here every case
and seed is replayed with the same actions through :func:`wrappers.make_mpe_parallel_env` and
observations, rewards, terminations, truncations and agent positions must be equal exactly.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from wrappers import make_mpe_parallel_env

FIXTURE = Path(__file__).parent / "fixtures" / "mpe_replay" / "mpe2-1.1.1.npz"

INSTALLED_ID = {
    "simple_spread_v3": "simple_spread_v4",
    "simple_tag_v3": "simple_tag_v4",
    "simple_adversary_v3": "simple_adversary_v3",
}
"""The id each recorded (mpe2 1.1.1) environment has in the installed mpe2."""

with np.load(FIXTURE) as _archive:
    META = json.loads(str(_archive["meta"]))
CASES = {case["name"]: case for case in META["cases"]}


@pytest.fixture(scope="module")
def recorded() -> dict[str, np.ndarray]:
    with np.load(FIXTURE) as archive:
        return {key: archive[key] for key in archive.files}


def replay(case: dict, seed: int, actions: np.ndarray) -> dict[str, np.ndarray]:
    """Run the recorded protocol with the recorded actions; arrays laid out as in the fixture."""
    env = make_mpe_parallel_env(INSTALLED_ID[case["id"]], **case["kwargs"])
    agents = list(env.possible_agents)
    assert agents == case["agents"]
    world_agents = env.unwrapped.world.agents
    obs_rows, pos_rows, info_pos_rows, rewards, terminations, truncations = [], [], [], [], [], []

    def record(obs, infos):
        obs_rows.append([obs[a] for a in agents])
        pos_rows.append([np.array(agent.state.p_pos, dtype=np.float64) for agent in world_agents])
        info_pos_rows.append([infos[a]["position"] for a in agents])

    step = 0
    for episode in range(META["episodes"]):
        record(*(env.reset(seed=seed) if episode == 0 else env.reset()))
        for _ in range(META["steps_per_episode"]):
            assert list(env.agents) == agents
            if actions.ndim == 3:
                step_actions = {a: actions[step, i] for i, a in enumerate(agents)}
            else:
                step_actions = {a: int(actions[step, i]) for i, a in enumerate(agents)}
            obs, rew, term, trunc, infos = env.step(step_actions)
            record(obs, infos)
            rewards.append([rew[a] for a in agents])
            terminations.append([term[a] for a in agents])
            truncations.append([trunc[a] for a in agents])
            step += 1
    env.close()
    assert step == len(actions)
    return {
        "obs": obs_rows,
        "positions": np.array(pos_rows, dtype=np.float64),
        "info_positions": np.array(info_pos_rows, dtype=np.float64),
        "rewards": np.array(rewards, dtype=np.float64),
        "terminations": np.array(terminations, dtype=bool),
        "truncations": np.array(truncations, dtype=bool),
    }


@pytest.mark.parametrize("seed", META["seeds"], ids=lambda s: f"seed{s}")
@pytest.mark.parametrize("name", sorted(CASES))
def test_installed_mpe2_replays_the_recording_exactly(recorded, name, seed):
    case = CASES[name]
    prefix = f"{name}/{seed}/"
    got = replay(case, seed, recorded[prefix + "actions"])

    obs_dim = recorded[prefix + "obs_dim"]
    expected_obs = recorded[prefix + "obs"]
    assert len(got["obs"]) == len(expected_obs)
    for i, agent in enumerate(case["agents"]):
        agent_obs = np.stack([row[i] for row in got["obs"]])
        assert agent_obs.dtype == np.float32, f"{name} seed {seed}: {agent} observations are {agent_obs.dtype}"
        np.testing.assert_array_equal(
            agent_obs, expected_obs[:, i, : obs_dim[i]], err_msg=f"{name} seed {seed}: observations of {agent}"
        )
    for key in ("rewards", "terminations", "truncations", "positions"):
        np.testing.assert_array_equal(got[key], recorded[prefix + key], err_msg=f"{name} seed {seed}: {key}")
    np.testing.assert_array_equal(
        got["info_positions"], recorded[prefix + "positions"], err_msg=f"{name} seed {seed}: infos[agent]['position']"
    )


def test_the_fixture_was_recorded_under_mpe2_1_1_1(recorded):
    assert META["versions"]["mpe2"] == "1.1.1"
    assert FIXTURE.name == f"mpe2-{META['versions']['mpe2']}.npz"
    assert {case["id"] for case in META["cases"]} == set(INSTALLED_ID)
    assert META["seeds"] == [0, 1]
    steps = META["steps_per_episode"]
    for name in CASES:
        for seed in META["seeds"]:
            prefix = f"{name}/{seed}/"
            # each episode ends by truncation at its last step and by nothing else
            truncations = recorded[prefix + "truncations"]
            assert truncations[[steps - 1, 2 * steps - 1]].all()
            assert truncations.sum() == 2 * truncations.shape[1]
            assert not recorded[prefix + "terminations"].any()
            # the unseeded second reset starts somewhere new, so the env's random stream is checked too
            positions = recorded[prefix + "positions"]
            assert not np.array_equal(positions[0], positions[steps + 1])
            assert np.isfinite(positions).all()
