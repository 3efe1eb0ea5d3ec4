# python trainers/transfer_signals.py [dataset=mt50|mt10_graded|...] [key=value ...]
#
# Which per-episode signals rank the episodes of an unseen task (no training): each signal's direction
# is chosen on the tuning seeds' seen tasks, its within-task ROC-AUC read on the evaluation seeds' unseen
# tasks. The seeds, split and dataset keys are offline_calibrate.yaml's.
defaults:
  - offline_calibrate
  - transfer_signals_schema
  - override dataset: mt50
  - _self_

signals:
  names: all                # or a list of names (trainers/transfer_signals.py lists them on a bad name)
  window: task_min_length   # the first T_k steps (the task's shortest episode), or a number of steps

hydra:
  run:
    dir: ${oc.env:TORCHRL_TDQC_RUNS,outputs}/transfer_signals/${now:%Y-%m-%d_%H-%M-%S}
