"""MADDPG-K learns simple_spread: its evaluation return rises clearly above random play.

Random joint actions score about -80 team return per 25-step episode on simple_spread N=3. The
threshold comes from runs of this protocol over seeds 0-5 (docs/maddpgk.md, Results): after
40,000 steps the seeds evaluated -61.6, -57.2, -59.1, -62.9, -65.9 and -64.4 (50 episodes each,
standard error about 2.3), so -72 sits six points below the worst seed and eight above random.
"""

import pytest

from sb3_maddpgk import MADDPGK
from sb3_maddpgk.common.evaluation import evaluate_policy
from wrappers import make_mpe_env

RANDOM_RETURN = -80.0
THRESHOLD = -72.0


@pytest.mark.slow
def test_maddpgk_learns_simple_spread():
    seed = 0
    model = MADDPGK("MlpPolicy", make_mpe_env("simple_spread_v4", N=3, seed=seed), k=2, seed=seed)
    model.learn(40_000)
    mean, _ = evaluate_policy(model, make_mpe_env("simple_spread_v4", N=3, seed=1000 + seed), n_eval_episodes=50)
    assert mean > THRESHOLD > RANDOM_RETURN, f"evaluation team return {mean:.1f}, threshold {THRESHOLD}"
