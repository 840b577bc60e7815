# Best trial 7 of the study maddpgk_spread_n5_3seeds (sqlite:///logs/tuning/maddpgk/optuna/simple_spread_v4_N5.db): mean team return -144.693 (mean over --trial-seeds 0 1 2).
# Tuned with n_timesteps 50000 and --hyperparams {learning_starts: 1024}; paste into zoo/hyperparams/maddpgk.yml.
simple_spread_v4_N5:
  env_kwargs:
    N: 5
  learning_rate: 0.0016032330283339855
  batch_size: 256
  tau: 0.05
  gamma: 0.95
  train_freq: 50
  gradient_steps: 4
  max_grad_norm: 0.3
  actor_regularization: 0.06871756619481233
  policy_kwargs:
    net_arch:
    - 256
    - 256
  k: 2
