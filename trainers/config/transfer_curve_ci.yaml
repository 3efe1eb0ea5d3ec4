# python trainers/transfer_curve.py --config-name transfer_curve_ci: CI's transfer curve, the same code path
# on the synthetic task (no simulator): 10 tasks, 3 unseen per seed, points of 2 and 7 training tasks.
defaults:
  - transfer_curve
  - override dataset: synthetic
  - _self_

transfer:
  num_seen_tasks: [2, 7]
dataset:
  num_episodes: 300
methods: [constant, task_rate_entropy, RNN-TDQC]
seeds:
  tuning: []
  eval: [1]
tuning:
  enabled: false
train:
  epochs: 3
  model:
    rnn_hidden: 16
logger:
  backend: csv
progress: false
