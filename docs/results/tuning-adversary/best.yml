# Best trial 5 of the study maddpgk_adversary_crossplay_3seeds (sqlite:///logs/tuning/maddpgk/optuna/simple_adversary_v3.db): mean cross-play score -16.3627 (mean over --trial-seeds 0 1 2).
# Tuned with n_timesteps 25000 and --hyperparams {learning_starts: 1024}; paste into zoo/hyperparams/maddpgk.yml.
simple_adversary_v3:
  learning_rate: 0.0018435531591136716
  batch_size: 512
  tau: 0.01
  gamma: 0.9
  train_freq: 10
  gradient_steps: 1
  max_grad_norm: 5.0
  actor_regularization: 0.005833242667368305
  policy_kwargs:
    net_arch:
    - 64
    - 64
  k: 2
