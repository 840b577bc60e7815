import numpy as np
import pytest
import torch as th

from sb3_maddpgk.common.agent_groups import sample_actions


def tiny(**overrides) -> dict:
    """The tests' training budget as constructor arguments: learn after 50 steps, an update every 25, small batches
    and buffer, one hidden layer of 16. A test whose assertions depend on other values gives them as ``overrides``.
    ``tests.zoo_fast`` writes it as ``zoo.train`` arguments. A new dict each call: a test may change its own."""
    budget = {"learning_starts": 50, "batch_size": 32, "train_freq": 25, "buffer_size": 1000}
    return {**budget, "policy_kwargs": {"net_arch": [16]}, **overrides}


def spread(seed=0, **kwargs):
    """simple_spread_v4 with three agents, as a multi-agent vec env; ``kwargs`` go to ``make_mpe_env``."""
    from wrappers import make_mpe_env  # imported here: most test files never make an MPE env

    return make_mpe_env("simple_spread_v4", N=3, seed=seed, **kwargs)


def random_actions(venv) -> np.ndarray:
    """Uniform random actions of every copy of ``venv``, drawn from ``venv.action_space`` (which
    ``venv.action_space.seed(seed)`` makes the same each run)."""
    return sample_actions(venv.action_space, venv.num_envs)


@pytest.fixture(autouse=True, scope="session")
def _one_torch_thread():
    # Two threads on two shared cores can be many times slower than one.
    previous = th.get_num_threads()
    th.set_num_threads(1)
    yield
    th.set_num_threads(previous)
