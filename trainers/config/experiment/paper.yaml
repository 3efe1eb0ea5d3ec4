# @package _global_
# The paper's full protocol: 2 tuning seeds + 19 evaluation seeds (21 splits), a wider
# learning-rate grid and the paper's network widths. Hours on 2 cores: meant for
# launcher=ray on a cluster (launcher.address=...).
seeds:
  tuning: [0, 1]
  eval: [2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20]
tuning:
  grid:
    lr: [0.0001, 0.0003, 0.001, 0.003]
train:
  epochs: 300
  patience: 30
  batch_episodes: 64
  target_update_interval: 10
  class_weights: balanced
  model:
    rnn_hidden: 256
    safe_hidden: 256
    mlp_hidden: 256
    head_hidden: 512
