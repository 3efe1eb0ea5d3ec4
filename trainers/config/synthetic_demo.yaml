# python trainers/synthetic_demo.py [key=value ...]
#
# TD(0) against Monte-Carlo (and TD(lambda), categorical TD) on the synthetic hidden-progress
# task, where the exact P(success | history) is known: prints each method's sequential Brier
# on held-out episodes next to the Bayes-optimal one. About a minute per method and seed on
# one CPU core.
defaults:
  - synthetic_demo_schema
  - _self_

task:
  num_tasks: 4
  horizons: null          # null: 60, 70, 80, 90
  noise: 1.0              # observation noise: larger = more partially observed
data:
  train_episodes: 1500
  val_episodes: 300
  test_episodes: 1000
model:
  in_key: features        # the signal every method reads here (or token_probs: black box)
  rnn_hidden: 32
  head_hidden: 32
train:
  epochs: 25
  lr: 0.003
  batch_size: 32
  patience: 5
  min_epochs: 10          # categorical TD sits near 0.5 for its first few epochs
  weight_decay: 0.01
  target_update_interval: 10
  class_weights: null     # balanced weights move the minimiser away from P(success)
# registry names (torchrl_tdqc.experiment.methods): TD(0), Monte-Carlo BCE, TD(lambda = 0.8), categorical TD (21 bins)
methods: [RNN-TDQC, RNN-BCE, RNN-TDQC-lambda0.8, RNN-TDQC-categorical]
seeds: [0]                # each seed draws new data, initialisation and batch order
threads: 1
run_dir: ${hydra:runtime.output_dir}

hydra:
  run:
    dir: ${oc.env:TORCHRL_TDQC_RUNS,outputs}/synthetic_demo/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
