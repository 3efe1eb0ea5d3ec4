# python trainers/transfer_signals.py --config-name transfer_signals_ci: CI's, the same code path on the
# synthetic task (no simulator; it has no MetaWorld state, so the state signals are skipped).
defaults:
  - transfer_signals
  - override dataset: synthetic
  - _self_

dataset:
  num_episodes: 300
seeds:
  tuning: [0]
  eval: [1, 2]
logger:
  backend: csv
progress: false
