# @package _global_
# The paper's seed protocol at the default (workstation) widths:
#   python trainers/offline_calibrate.py experiment=seeds19
# 2 tuning + 19 evaluation seeds, everything else as the default run (mt10, hidden 32/64,
# at most 20 epochs, patience 5). Measured cost: 1962 s on 2 CPU cores for its 332 jobs
# (including 2.5 minutes of data), on the code before early stopping computed only its
# selection metric (which makes each job about 1.1x faster on mt10: benchmarks/bench_protocol.py).
# The paper's widths and epochs are experiment=paper_widths (a Ray cluster job).
seeds:
  tuning: [0, 1]
  eval: [2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20]
