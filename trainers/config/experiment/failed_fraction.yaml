# @package _global_
# The paper's "degradation with fewer failed trajectories" ablation: the methods of
# ablation.failed_methods are retrained with 100/60/30/10% of the failed training episodes
# (torchrl_tdqc.data.keep_failed_fraction, drawn per seed), hyperparameters frozen from the
# tuning seeds at 100%, and reported on unseen tasks like the paper's table.
ablation:
  failed_fractions: [1.0, 0.6, 0.3, 0.1]
  failed_methods: [SAFE-RNN-TDQC, RNN-TDQC]
methods: [constant, SAFE-RNN, SAFE-RNN-TDQC, RNN-BCE, RNN-TDQC]
