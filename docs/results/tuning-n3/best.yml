# Best trial 0 of the study maddpgk_spread_n3_3seeds (sqlite:///logs/tuning/maddpgk/optuna/simple_spread_v4_N3.db): mean team return -50.9452 (mean over --trial-seeds 0 1 2).
# Tuned with n_timesteps 25000 and --hyperparams {learning_starts: 1024}; paste into zoo/hyperparams/maddpgk.yml.
simple_spread_v4_N3:
  env_kwargs:
    N: 3
  learning_rate: 0.0009339014290782491
  batch_size: 128
  tau: 0.05
  gamma: 0.95
  train_freq: 10
  gradient_steps: 4
  max_grad_norm: 10.0
  actor_regularization: 2.4232243900608922e-05
  policy_kwargs:
    net_arch:
    - 256
    - 256
  k: 1
