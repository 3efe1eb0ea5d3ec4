# @package _global_
# The paper's full protocol at the paper's widths and epochs, for a Ray cluster:
#   python trainers/offline_calibrate.py experiment=paper_widths launcher=ray launcher.address=auto
# 2 tuning + 19 evaluation seeds, a 4-point learning-rate grid, GRU/LSTM 256, MLP 256, head 512,
# up to 300 epochs (patience 30), 64 whole episodes per gradient step, balanced class weights.
# Projected cost (not run here): one GRU-256 gradient step on 64 whole mt10 episodes takes ~1.2 s
# on 2 CPU cores, so each recurrent (seed, method) job costs minutes to tens of minutes and the
# ~170 recurrent jobs of the protocol on the order of 10+ hours on a 2-core workstation; with
# launcher.num_cpus_per_job=1, about that divided by the cluster's free cores.
# The 19-seed protocol at the default widths, which a workstation runs, is experiment=seeds19.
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
