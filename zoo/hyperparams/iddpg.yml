# Independent DDPG: the critic of each agent sees that agent alone (MADDPG-K with k=0).
# The settings of the paper's DDPG baseline (its appendix, "Configurations").
# Entries: `default`; one per environment id; variants `<env id>_<env_kwargs label>` (sorted keys,
# e.g. simple_spread_v4_N5) that apply when a run's env_kwargs contain theirs. See zoo/config.py.

default:
  policy: MlpPolicy
  n_timesteps: 250000
  n_envs: 1
  learning_rate: 0.01
  buffer_size: 100000
  # The paper's warm-up: 1024 episodes of 25 steps with uniformly random actions.
  learning_starts: 25600
  batch_size: 1024
  tau: 0.01
  gamma: 0.95
  train_freq: 100
  gradient_steps: 1
  max_grad_norm: 0.5
  actor_regularization: 0.001
  policy_kwargs:
    net_arch: [64, 64]
    activation_fn: ReLU

simple_spread_v4:
  env_kwargs: {N: 3, max_cycles: 25}

# The paper scales N from 3 to 9 with the settings of N=3; what one size needs of its own goes in its
# variant.
simple_spread_v4_N5:
  env_kwargs: {N: 5}

simple_spread_v4_N7:
  env_kwargs: {N: 7}

simple_spread_v4_N9:
  env_kwargs: {N: 9}

simple_adversary_v3:
  env_kwargs: {N: 3, max_cycles: 25}

simple_adversary_v3_N5:
  env_kwargs: {N: 5}

simple_adversary_v3_N7:
  env_kwargs: {N: 7}

simple_adversary_v3_N9:
  env_kwargs: {N: 9}

simple_tag_v4:
  env_kwargs: {num_good: 1, num_adversaries: 3, num_obstacles: 2, max_cycles: 25}
