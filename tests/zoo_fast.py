"""Tiny training budgets for the zoo's command-line tests: each run is a second or two on one core."""

FAST_HYPERPARAMS = [
    "--hyperparams",
    "learning_starts:50",
    "batch_size:32",
    "train_freq:25",
    "buffer_size:1000",
    "policy_kwargs:{net_arch: [16]}",
]
"""``zoo.train`` arguments: learn after 50 steps, small batches and buffer, one hidden layer of 16."""
