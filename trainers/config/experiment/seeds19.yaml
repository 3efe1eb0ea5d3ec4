# @package _global_
# The paper's seed protocol at the default (workstation) widths:
#   python trainers/offline_calibrate.py experiment=seeds19
# 2 tuning + 19 evaluation seeds, everything else as the default run (mt10_graded, hidden 32/64,
# at most 20 epochs, patience 5, 8 episodes per step; the 13 methods and 3 references of the default
# list): 313 jobs (its time on 2 cores is on the docs' Results page). The TD ablations are
# experiment=td_ablation with these seeds.
# The paper's widths and epochs are experiment=paper_widths (a Ray cluster job).
seeds:
  tuning: [0, 1]
  eval: [2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20]
