# @package _global_
# The paper's TD ablation on the black-box RNN: TD(0) against TD(lambda) (0.5, 0.8) and
# categorical TD (HL-Gauss, 21 bins), with RNN-BCE (Monte-Carlo) as the reference.
# The default run's seeds (tuning 0, evaluation 1-5); every job is a pure function of its seed,
# method and frozen hyperparameters (the ablations reuse RNN-TDQC's), so RNN-BCE and RNN-TDQC
# here equal the default run's rows. 19 seeds: add 'seeds.tuning=[0,1]' 'seeds.eval=[2,...,20]'.
methods: [constant, RNN-BCE, RNN-TDQC, RNN-TDQC-lambda0.5, RNN-TDQC-lambda0.8, RNN-TDQC-categorical]
