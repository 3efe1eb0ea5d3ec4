# @package _global_
# The paper's full protocol at the paper's widths and epochs, for a Ray cluster:
#   python trainers/offline_calibrate.py experiment=paper_widths launcher=ray launcher.address=auto
# 2 tuning + 19 evaluation seeds, a 4-point learning-rate grid, GRU/LSTM 256, MLP 256, head 512,
# up to 300 epochs (patience 30), 64 whole episodes per gradient step, balanced class weights.
# Projected cost (python benchmarks/bench_protocol.py --dataset <the mt10 dataset> --epochs-from
# <a seeds19 results.json>: one timed epoch per method, one CPU per job): 341 jobs (56 tuning +
# 285 evaluation); a GRU-256 epoch on mt10 takes ~8.5 s, an LSTM-256 epoch ~6.5 s, an MLP-256
# epoch ~1 s, so 28k-270k CPU-seconds between every job stopping at patience + 1 = 31 epochs and
# every job running to the 300-epoch cap: 4-37.5 hours on 2 cores, 10 minutes to 1.5 hours on a
# 64-core Ray cluster (there bound by the longest job of each phase, ~43 min at 300 epochs).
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
