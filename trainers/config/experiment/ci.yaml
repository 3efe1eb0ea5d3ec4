# @package _global_
# CI: the same code path on two MetaWorld tasks (one seen, one unseen per seed), a short
# policy and dataset, tiny networks, one tuning and two evaluation seeds. A few minutes on
# 2 cores from an empty cache. The plain mt10 dataset whatever the default suite is: the two tasks
# below are mixed under its policy, and its demonstrations are the cheapest to record.
defaults:
  - override /dataset: mt10
dataset:
  tasks: [push-v3, peg-insert-side-v3]   # both have successes and failures with the default policy
  num_episodes: 16
  max_steps: 150
seeds:
  tuning: [0]
  eval: [1, 2]
tuning:
  grid:
    lr: [0.003]
train:
  epochs: 2
  patience: 2
  batch_episodes: 8
  model:
    rnn_hidden: 16
    safe_hidden: 16
    mlp_hidden: 16
    head_hidden: 16
evaluation:
  alphas: [0.2, 0.3]
methods: [constant, max_prob, avg_prob, running_avg_prob, avg_entropy, running_avg_entropy, first_step_logistic,
          first_step_forest, first_step_forest_tokens, first_step_forest_features, first_step_pooled_forest_tokens,
          first_step_pooled_forest_features, task_rate_entropy, SAFE-RNN, SAFE-RNN-TDQC,
          SAFE-MLP, SAFE-MLP-BCE, SAFE-MLP-TDQC, SAFE-RNN-TDQC-online, SAFE-MLP-TDQC-online, RNN-BCE, RNN-TDQC, RNN-TDQC-anchored, RNN-TDQC-online,
          RNN-TDQC-online-slope, RNN-TDQC-crossfit,
          RNN-TDQC-lambda0.5, RNN-TDQC-lambda0.8,
          RNN-TDQC-categorical]
logger:
  backend: csv
