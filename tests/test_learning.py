"""MADDPG-K learns simple_spread: its evaluation return rises clearly above doing nothing.

The baseline is measured, not written down: every agent idle (:class:`zoo.references.NoOpPolicy`) on the
same 50 evaluation episodes as the trained model (the env seeded alike; mpe2 draws an episode's start from the
env's own generator, which the actions do not touch, so both are scored on the same starting states). The
test compares the two episode by episode: the mean improvement over no-op must exceed ``MARGIN`` points of
team return for each of two training seeds.

Measured with this protocol (40,000 steps, N=3, evaluation seed 1000 + seed): seeds 0-3 beat no-op by
13.7, 7.6, 6.5 and 11.8 points (no-op -74.5, -68.5, -66.7, -74.2; standard errors of the paired differences
3.3, 3.5, 2.4 and 3.1, so 4.1, 2.2, 2.7 and 3.8 of them). The margin of 3 points is under half the smallest
improvement seen (a margin of two standard errors would pass seed 1 by a hair). 60,000 steps added only
2.2 and 1.0 points to seeds 0 and 2, at twice the time. For scale:
the hand-coded assignment of agents to landmarks scores about -25 (docs/results/references.csv).
"""

import numpy as np
import pytest

from sb3_maddpgk import MADDPGK
from sb3_maddpgk.common.evaluation import evaluate_policy
from wrappers import make_mpe_env
from zoo.references import NoOpPolicy

N_TIMESTEPS = 40_000
N_EVAL_EPISODES = 50
MARGIN = 3.0
"""Points of team return by which the trained model must beat no-op."""


def eval_returns(policy_of, seed):
    env = make_mpe_env("simple_spread_v4", N=3, seed=1000 + seed)
    returns, _ = evaluate_policy(policy_of(env), env, n_eval_episodes=N_EVAL_EPISODES, return_episode_rewards=True)
    return np.array(returns)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1])
def test_maddpgk_beats_noop_on_simple_spread(seed):
    model = MADDPGK("MlpPolicy", make_mpe_env("simple_spread_v4", N=3, seed=seed), k=2, seed=seed)
    model.learn(N_TIMESTEPS)
    improvement = eval_returns(lambda env: model, seed) - eval_returns(NoOpPolicy, seed)
    sem = improvement.std(ddof=1) / np.sqrt(N_EVAL_EPISODES)
    assert improvement.mean() > MARGIN, f"seed {seed}: {improvement.mean():.1f} above no-op (sem {sem:.1f})"
