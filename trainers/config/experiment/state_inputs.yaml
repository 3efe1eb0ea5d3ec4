# @package _global_
# Monitors that read the robot's state instead of the policy's tokens, on mt50 (35 training tasks,
# 15 unseen per seed): RNN-TDQC on the raw 39-dim observation (RNN-TDQC-state), and RNN-TDQC and
# RNN-BCE on five task-progress distances derived from it (envs/progress.py), beside the tokens'
# RNN-TDQC and the constant. The default seeds and split; the docs' Results page ("Which signals
# carry to a new task") has the numbers and the times.
#   python trainers/offline_calibrate.py experiment=state_inputs
defaults:
  - override /dataset: mt50
methods: [constant, RNN-TDQC, RNN-TDQC-state, RNN-BCE-progress, RNN-TDQC-progress]
