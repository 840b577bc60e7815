import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.save_util import load_from_pkl, save_to_pkl
from stable_baselines3.common.utils import set_random_seed

from sb3_maddpgk.common.agent_groups import AgentGroups
from sb3_maddpgk.common.buffers import NeighborReplayBuffer, NeighborReplayBufferSamples


def _groups(n_adversaries=2, n_agents=1):
    agents = [f"adversary_{i}" for i in range(n_adversaries)] + [f"agent_{i}" for i in range(n_agents)]
    obs = {a: spaces.Box(-1, 1, (4 if a.startswith("adv") else 3,), np.float32) for a in agents}
    act = {a: spaces.Discrete(5) for a in agents}
    return AgentGroups.from_spaces(agents, obs, act)


def _step(buffer, value, terminated=False, truncated=False):
    """Add one step whose every entry is `value` (neighbours: agent order rolled by `value`)."""
    e, n = buffer.n_envs, buffer.agent_groups.n_agents
    obs = np.full((e, n, buffer.agent_groups.obs_max), value, dtype=np.float32)
    actions = np.full((e, n, buffer.agent_groups.action_max), value, dtype=np.float32)
    kwargs = {}
    if buffer.neighbor_width is not None:
        rows = (np.arange(n)[:, None] + np.arange(buffer.neighbor_width) + value) % n
        kwargs["neighbors"] = np.broadcast_to(rows, (e, n, buffer.neighbor_width))
        kwargs["next_neighbors"] = kwargs["neighbors"]
    buffer.add(
        obs,
        obs + 0.5,
        actions,
        np.full((e, n), value, dtype=np.float32),
        np.full((e, n), terminated),
        np.full((e, n), truncated),
        **kwargs,
    )


def test_add_and_sample_shapes_dtypes_and_device():
    groups = _groups()
    buffer = NeighborReplayBuffer(100, agent_groups=groups, device="cpu", n_envs=2, neighbor_width=3)
    assert buffer.storage["observations"].shape == (50, 2, 3, 4)
    assert buffer.storage["actions"].shape == (50, 2, 3, 5)
    assert buffer.storage["rewards"].shape == buffer.storage["dones"].shape == (50, 2, 3)
    assert buffer.storage["neighbors"].shape == (50, 2, 3, 3)
    assert buffer.storage["neighbors"].dtype == np.uint8
    for value in range(4):
        _step(buffer, value)
    assert buffer.size() == 4 and buffer.pos == 4 and not buffer.full
    batch = buffer.sample(7)
    assert isinstance(batch, NeighborReplayBufferSamples)
    assert batch.observations.shape == batch.next_observations.shape == (7, 3, 4)
    assert batch.actions.shape == (7, 3, 5)
    assert batch.rewards.shape == batch.dones.shape == (7, 3)
    assert batch.neighbors.shape == batch.next_neighbors.shape == (7, 3, 3)
    assert batch.observations.dtype == th.float32 and batch.neighbors.dtype == th.int64
    assert batch.observations.device == th.device("cpu")
    # Each sample is one whole transition: its fields agree on the step they came from.
    step = batch.rewards[:, 0]
    assert th.equal(batch.observations[:, 0, 0], step)
    assert th.equal(batch.next_observations[:, 0, 0], step + 0.5)
    assert th.equal(batch.neighbors[:, 0, 0], step.long() % 3)


def test_no_neighbour_storage_for_fixed_order():
    buffer = NeighborReplayBuffer(10, agent_groups=_groups(), device="cpu")
    assert "neighbors" not in buffer.storage
    _step(buffer, 1)
    batch = buffer.sample(2)
    assert batch.neighbors is None and batch.next_neighbors is None
    with pytest.raises(ValueError, match="stores no neighbour sets"):
        buffer.add(
            *[np.zeros((1, 3, 4))] * 2,
            np.zeros((1, 3, 5)),
            np.zeros((1, 3)),
            [False],
            [False],
            neighbors=np.zeros((1, 3, 2), dtype=np.int64),
        )


def test_wraps_around_overwriting_the_oldest():
    buffer = NeighborReplayBuffer(3, agent_groups=_groups(), device="cpu", neighbor_width=2)
    for value in range(5):
        _step(buffer, value)
    assert buffer.full and buffer.pos == 2 and buffer.size() == 3
    assert buffer.storage["rewards"][:, 0, 0].tolist() == [3.0, 4.0, 2.0]
    assert buffer.storage["neighbors"][:, 0, 0, 0].tolist() == [0, 1, 2]
    seen = set(buffer.sample(200).rewards[:, 0].tolist())
    assert seen == {2.0, 3.0, 4.0}
    buffer.reset()
    assert buffer.size() == 0 and not buffer.full
    with pytest.raises(ValueError, match="empty"):
        buffer.sample(1)


@pytest.mark.parametrize("handle_timeout, expected", [(True, 0.0), (False, 1.0)])
def test_truncation_is_not_termination_when_timeouts_are_handled(handle_timeout, expected):
    buffer = NeighborReplayBuffer(4, agent_groups=_groups(), device="cpu", handle_timeout_termination=handle_timeout)
    _step(buffer, 0, terminated=False, truncated=True)
    _step(buffer, 1, terminated=True, truncated=False)
    assert buffer.storage["dones"][0].tolist() == [[expected] * 3]
    assert buffer.storage["dones"][1].tolist() == [[1.0] * 3]


def test_per_env_flags_broadcast_to_every_agent():
    buffer = NeighborReplayBuffer(4, agent_groups=_groups(), device="cpu", n_envs=2)
    obs = np.zeros((2, 3, 4))
    buffer.add(obs, obs, np.zeros((2, 3, 5)), np.zeros((2, 3)), np.array([True, False]), np.array([False, False]))
    assert buffer.storage["dones"][0].tolist() == [[1.0] * 3, [0.0] * 3]


def test_integer_actions_are_stored_one_hot():
    buffer = NeighborReplayBuffer(4, agent_groups=_groups(), device="cpu")
    obs = np.zeros((1, 3, 4))
    buffer.add(obs, obs, np.array([[4, 0, 2]]), np.zeros((1, 3)), [False], [False])
    assert buffer.storage["actions"][0, 0].tolist() == [[0, 0, 0, 0, 1], [1, 0, 0, 0, 0], [0, 0, 1, 0, 0]]


def test_several_envs_fill_rows_and_sample_every_env():
    buffer = NeighborReplayBuffer(8, agent_groups=_groups(), device="cpu", n_envs=4, neighbor_width=3)
    assert buffer.buffer_size == 2
    e, n = 4, 3
    obs = np.arange(e, dtype=np.float32)[:, None, None] * np.ones((e, n, 4), dtype=np.float32)
    rows = np.broadcast_to(np.arange(3), (e, n, 3))
    buffer.add(obs, obs, np.zeros((e, n, 5)), obs[..., 0], np.zeros((e, n), bool), np.zeros((e, n), bool), rows, rows)
    batch = buffer.sample(200)
    assert set(batch.observations[:, 0, 0].tolist()) == {0.0, 1.0, 2.0, 3.0}
    assert th.equal(batch.rewards[:, 0], batch.observations[:, 0, 0])


def test_sampling_is_reproducible_under_sb3_seeding():
    buffer = NeighborReplayBuffer(50, agent_groups=_groups(), device="cpu", neighbor_width=2)
    for value in range(20):
        _step(buffer, value)
    set_random_seed(3)
    first = buffer.sample(16).rewards
    set_random_seed(3)
    assert th.equal(buffer.sample(16).rewards, first)


def test_index_dtype_follows_the_number_of_agents():
    buffer = NeighborReplayBuffer(2, agent_groups=_groups(n_adversaries=299), device="cpu", neighbor_width=4)
    assert buffer.storage["neighbors"].dtype == np.uint16
    obs = np.zeros((1, 300, 4))
    rows = np.full((1, 300, 4), 299)
    buffer.add(obs, obs, np.zeros((1, 300, 5)), np.zeros((1, 300)), [False], [False], rows, rows)
    assert buffer.sample(1).neighbors.max().item() == 299


def test_save_and_load_round_trip(tmp_path):
    buffer = NeighborReplayBuffer(6, agent_groups=_groups(), device="cpu", n_envs=2, neighbor_width=2)
    for value in range(5):
        _step(buffer, value, truncated=value == 2)
    path = tmp_path / "buffer.pkl"
    save_to_pkl(path, buffer)
    loaded = load_from_pkl(path)
    assert isinstance(loaded, NeighborReplayBuffer)
    assert (loaded.pos, loaded.full, loaded.buffer_size, loaded.n_envs) == (buffer.pos, buffer.full, 3, 2)
    assert loaded.agent_groups.same_layout(buffer.agent_groups)
    assert loaded.storage.keys() == buffer.storage.keys()
    for name, array in buffer.storage.items():
        assert loaded.storage[name].dtype == array.dtype
        np.testing.assert_array_equal(loaded.storage[name], array)
    set_random_seed(0)
    expected = buffer.sample(8)
    set_random_seed(0)
    for got, want in zip(loaded.sample(8), expected):
        assert th.equal(got, want)
    _step(loaded, 9)
    assert loaded.pos == 0 and loaded.full


def test_nbytes_equals_the_formula():
    for n_adversaries, width in ((2, None), (2, 3), (299, 5)):
        groups = _groups(n_adversaries=n_adversaries)
        buffer = NeighborReplayBuffer(10, agent_groups=groups, device="cpu", n_envs=2, neighbor_width=width)
        n, k = groups.n_agents, width or 0
        itemsize = 1 if n <= 256 else 2
        per = 4 * (2 * n * groups.obs_max + n * groups.action_max + 2 * n) + 2 * n * k * itemsize
        assert NeighborReplayBuffer.bytes_per_transition(groups, width) == per
        assert buffer.nbytes == 10 * per
        assert f"{per} B per transition" in buffer.memory_report()


def test_absurd_size_is_refused_before_allocating():
    with pytest.raises(MemoryError, match=r"buffer_size=10000000000000 .* needs \d+ bytes .* only \d+ bytes"):
        NeighborReplayBuffer(10**13, agent_groups=_groups(), device="cpu", neighbor_width=3)


def test_bad_arguments_and_shapes_name_the_problem():
    groups = _groups()
    with pytest.raises(ValueError, match="buffer_size must be an integer >= 1, got 0"):
        NeighborReplayBuffer(0, agent_groups=groups)
    with pytest.raises(ValueError, match="neighbor_width must be an integer >= 1 or None, got True"):
        NeighborReplayBuffer(4, agent_groups=groups, neighbor_width=True)
    buffer = NeighborReplayBuffer(4, agent_groups=groups, device="cpu", neighbor_width=2)
    obs = np.zeros((1, 3, 4))
    rows = np.zeros((1, 3, 2), dtype=np.int64)
    args = (obs, obs, np.zeros((1, 3, 5)), np.zeros((1, 3)), [False], [False])
    with pytest.raises(ValueError, match=r"obs must have shape \(1, 3, 4\), got \(1, 3, 3\)"):
        buffer.add(np.zeros((1, 3, 3)), *args[1:], rows, rows)
    with pytest.raises(ValueError, match="neighbors .* is required"):
        buffer.add(*args)
    with pytest.raises(ValueError, match=r"next_neighbors must have shape \(1, 3, 2\)"):
        buffer.add(*args, rows, rows[..., :1])
    with pytest.raises(ValueError, match=r"agent indices in \[0, 3\)"):
        buffer.add(*args, rows + 3, rows)
    with pytest.raises(ValueError, match=r"terminated must have shape \(1, 3\) or \(1,\)"):
        buffer.add(*args[:4], [False, True], [False], rows, rows)


def test_rejected_add_leaves_the_oldest_transition_intact():
    buffer = NeighborReplayBuffer(2, agent_groups=_groups(), device="cpu", neighbor_width=2)
    _step(buffer, 1)
    _step(buffer, 2)
    before = {name: array[buffer.pos].copy() for name, array in buffer.storage.items()}
    obs = np.full((1, 3, 4), 7.0)
    with pytest.raises(ValueError, match="agent indices"):
        buffer.add(obs, obs, np.zeros((1, 3, 5)), np.zeros((1, 3)), [False], [False], np.full((1, 3, 2), 5), None)
    for name, array in buffer.storage.items():
        np.testing.assert_array_equal(array[buffer.pos], before[name])
    assert buffer.pos == 0 and buffer.full


@pytest.mark.parametrize(
    "rows, accepted",
    [
        (np.array([[[0, 2], [1, 0], [2, 1]]], dtype=np.uint8), True),
        (np.array([[[0, 2], [1, 0], [2, 1]]], dtype=np.int64), True),
        (np.array([[[0, 3], [1, 0], [2, 1]]], dtype=np.uint8), False),  # past the last agent
        (np.array([[[0, -1], [1, 0], [2, 1]]], dtype=np.int8), False),  # negative
        (np.array([[[0, 2], [1, 0], [2, 1]]], dtype=np.float32), False),  # not integers
    ],
)
def test_neighbour_indices_are_checked_whatever_their_dtype(rows, accepted):
    buffer = NeighborReplayBuffer(4, agent_groups=_groups(), device="cpu", neighbor_width=2)
    obs = np.zeros((1, 3, 4), dtype=np.float32)
    args = (obs, obs, np.zeros((1, 3, 5)), np.zeros((1, 3)), [False], [False])
    if accepted:
        buffer.add(*args, rows, rows)
        np.testing.assert_array_equal(buffer.storage["neighbors"][0], rows)
        assert buffer.storage["neighbors"].dtype == np.uint8
    else:
        with pytest.raises(ValueError, match=r"agent indices in \[0, 3\)"):
            buffer.add(*args, rows, rows)
        assert buffer.pos == 0
