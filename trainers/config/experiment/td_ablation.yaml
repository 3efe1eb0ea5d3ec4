# @package _global_
# The paper's TD ablation on the black-box RNN: TD(0) against TD(lambda) (0.5, 0.8) and
# categorical TD (HL-Gauss, 21 bins), with RNN-BCE (Monte-Carlo) as the reference.
methods: [constant, RNN-BCE, RNN-TDQC, RNN-TDQC-lambda0.5, RNN-TDQC-lambda0.8, RNN-TDQC-categorical]
