# Tuned MADDPG-K entries: zoo.train --algo maddpgk --conf-file zoo/hyperparams/tuned/maddpgk.yml.
# The file stands alone (default and environment entries as in zoo/hyperparams/maddpgk.yml); each tuned
# entry says where it comes from. `python -m zoo.reproduce tuned-spread-n3` checks one against the paper's
# settings on held-out seeds (docs/reproducing.md, "Tuned entries that beat the paper's").

default:
  policy: MlpPolicy
  n_timesteps: 250000
  n_envs: 1
  learning_rate: 0.01
  buffer_size: 100000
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
  k: 2

simple_spread_v4:
  env_kwargs: {N: 3, max_cycles: 25}
  k: 2

# The best trial of a 25k-step Optuna study at N=3 (docs/results/tuning/best.yml, -51.6 on its seed), with the
# 1024 warm-up steps it was tuned with; also the best of 23 in a three-seed study (docs/results/tuning-n3/best.yml,
# -50.95, the mean of seeds 0-2 at 25k steps).
simple_spread_v4_N3:
  env_kwargs: {N: 3}
  n_timesteps: 150000
  learning_starts: 1024
  learning_rate: 0.0009339014290782491
  batch_size: 128
  tau: 0.05
  gamma: 0.95
  train_freq: 10
  gradient_steps: 4
  max_grad_norm: 10.0
  actor_regularization: 2.4232243900608922e-05
  policy_kwargs:
    net_arch: [256, 256]
  k: 1

# The best trial (7) of a three-seed Optuna study at N=5 (docs/results/tuning-n5/best.yml: -144.69, the mean of
# seeds 0-2 at 50k steps), with the 1024 warm-up steps it was tuned with.
simple_spread_v4_N5:
  env_kwargs: {N: 5}
  n_timesteps: 300000
  learning_starts: 1024
  learning_rate: 0.0016032330283339855
  batch_size: 256
  tau: 0.05
  gamma: 0.95
  train_freq: 50
  gradient_steps: 4
  max_grad_norm: 0.3
  actor_regularization: 0.06871756619481233
  policy_kwargs:
    net_arch: [256, 256]
  k: 2

# simple_tag: the best trial (6) of a three-seed cross-play study (docs/results/tuning-tag/best.yml: -28.82, the mean
# cross-play score of seeds 0-2 at 25k steps), with a quarter of its learning rate (1e-3 for 4.0e-3) and half its
# gradient steps (1 per 10 environment steps for 2), for 100k steps with 1024 warm-up steps. The trial's own settings
# lost their lead by 100k steps (their self-play return fell after 10k); these calmer ones, checked on held-out seeds
# at 100k, beat the paper's settings in cross-play, +34.50 [+24.24, +45.78], all of it the good agent's
# (python -m zoo.reproduce tuned-tag; docs/reproducing.md).
simple_tag_v4:
  env_kwargs: {num_good: 1, num_adversaries: 3, num_obstacles: 2, max_cycles: 25}
  n_timesteps: 100000
  learning_starts: 1024
  learning_rate: 0.001
  batch_size: 512
  tau: 0.02
  gamma: 0.98
  train_freq: 10
  gradient_steps: 1
  max_grad_norm: 5.0
  actor_regularization: 0.00042543899043649794
  policy_kwargs:
    net_arch: [128, 128]
  k: 2

simple_adversary_v3:
  env_kwargs: {N: 3, max_cycles: 25}
  k: 2

# The best trial (5) of a three-seed cross-play study of simple_adversary N=3 (docs/results/tuning-adversary/best.yml:
# -16.36, the mean cross-play score of seeds 0-2 at 25k steps), with the 1024 warm-up steps it was tuned with, for
# 100k steps. On held-out seeds at 100k it beats the paper's settings: cross-play +6.86 [+3.29, +11.17]
# (python -m zoo.reproduce tuned-adversary; docs/reproducing.md).
simple_adversary_v3_N3:
  env_kwargs: {N: 3}
  n_timesteps: 100000
  learning_starts: 1024
  learning_rate: 0.0018435531591136716
  batch_size: 512
  tau: 0.01
  gamma: 0.9
  train_freq: 10
  gradient_steps: 1
  max_grad_norm: 5.0
  actor_regularization: 0.005833242667368305
  policy_kwargs:
    net_arch: [64, 64]
  k: 2
