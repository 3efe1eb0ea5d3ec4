# python trainers/offline_calibrate.py [experiment=default|paper|ci|failed_fraction|cross_suite|ece] [key=value ...]
#
# The paper's calibration experiment (its Tables 1-2, Brier-by-quantile, ROC-AUC-vs-Brier and
# conformal TPR/FPR figures) on the MetaWorld benchmark. Protocol (reference-notes §1):
# each seed draws a task split (split_by_task); every method is trained on the seen tasks'
# training episodes and selected/early-stopped on val-seen only; hyperparameters are chosen
# on the tuning seeds' val-seen Brier, then frozen for the evaluation seeds.
defaults:
  - dataset: mt10
  - launcher: local
  - logger: wandb
  - _self_
  - experiment: default

# Registry names (trainers/calibration_lib/methods.py) or the paper's names ("Max prob.").
methods:
  - constant
  - max_prob
  - avg_prob
  - running_avg_prob
  - avg_entropy
  - running_avg_entropy
  - SAFE-RNN
  - SAFE-RNN-TDQC
  - SAFE-MLP
  - SAFE-MLP-BCE
  - SAFE-MLP-TDQC
  - RNN-BCE
  - RNN-TDQC

seeds:
  tuning: [0, 1]        # hyperparameter selection only
  eval: [2, 3, 4]       # the reported numbers; must not overlap the tuning seeds

split:
  unseen_fraction: 0.3  # 3 of 10 tasks held out
  train_fraction: 0.6   # of each seen task's episodes; the rest is val-seen

tuning:
  enabled: true
  grid:                 # product over keys; chosen per method on mean val-seen Brier over tuning seeds
    lr: [0.001, 0.003]

train:
  lr: 0.001             # used when tuning is disabled
  epochs: 40
  patience: 6           # epochs without val-seen improvement before stopping
  batch_episodes: 64
  steps_per_epoch: null # null: ceil(train episodes / batch_episodes)
  weight_decay: 0.01    # AdamW, as the paper
  target_update_interval: 10  # hard target copy every 10 gradient steps (the authors' setting)
  class_weights: balanced     # rollout-level inverse frequency, as the paper; null to switch off
  grad_clip: 1.0
  model:
    rnn_hidden: 64      # black-box GRU (paper: 256 hidden GRU + 512 MLP head)
    safe_hidden: 64     # SAFE-LSTM (paper: 256)
    mlp_hidden: 64      # SAFE-MLP (paper: 256)
    head_hidden: 64

evaluation:
  quantiles: [0.0, 0.2, 0.4, 0.6, 0.8, 1.0]
  ece_bins: 12
  alphas: [0.05, 0.1, 0.15, 0.2, 0.25, 0.3]   # functional conformal band, fitted on val-seen successes
  fit_fraction: 0.5
  example_alpha: 0.1
  example_method: RNN-TDQC      # whose unseen episode + band is drawn

ablation:
  failed_fractions: [1.0]       # e.g. [1.0, 0.6, 0.3, 0.1]: share of failed training episodes kept
  failed_methods: [SAFE-RNN-TDQC, RNN-TDQC]

cross_suite: null               # a suite name (mt5x): train on the main dataset, evaluate on all of it

offline: false                  # true: never build the policy/dataset; fail if the cache lacks them
progress: true
run_dir: ${hydra:runtime.output_dir}

hydra:
  run:
    dir: ${oc.env:TORCHRL_TDQC_RUNS,outputs}/offline_calibrate/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
