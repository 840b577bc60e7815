# Best trial 6 of the study maddpgk_tag_crossplay_3seeds (sqlite:///logs/tuning/maddpgk/optuna/simple_tag_v4.db): mean cross-play score -28.8169 (mean over --trial-seeds 0 1 2).
# Tuned with n_timesteps 25000 and --hyperparams {learning_starts: 1024}; paste into zoo/hyperparams/maddpgk.yml.
simple_tag_v4:
  learning_rate: 0.004047266256154352
  batch_size: 512
  tau: 0.02
  gamma: 0.98
  train_freq: 10
  gradient_steps: 2
  max_grad_norm: 5.0
  actor_regularization: 0.00042543899043649794
  policy_kwargs:
    net_arch:
    - 128
    - 128
  k: 2
