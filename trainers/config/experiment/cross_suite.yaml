# @package _global_
# Cross-suite generalisation (the paper's LIBERO -> WidowX test): train and select on mt10 as
# usual, then evaluate every method on all episodes of a second suite, collected by that
# suite's policy with the same token/feature shapes. The plain mt10 dataset whatever the default
# suite is: the graded suite's per-task knobs name mt10's tasks, and its sensor noise would reach mt5x.
defaults:
  - override /dataset: mt10
cross_suite: mt5x
methods: [constant, avg_entropy, SAFE-RNN, SAFE-RNN-TDQC, SAFE-MLP-BCE, SAFE-MLP-TDQC, RNN-BCE, RNN-TDQC]
