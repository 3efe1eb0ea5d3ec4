# python trainers/transfer_curve.py [dataset=mt50] [transfer.num_seen_tasks=[5,10,20,35]] [key=value ...]
#
# The transfer curve: the calibration protocol of offline_calibrate.py (every key of its config applies)
# run once per number of training tasks n (split.num_seen_tasks = n), with the same unseen tasks and
# the same episodes of each kept task at every n. Writes transfer.md / .csv, transfer_curve.png and
# results.json beside one run folder per point (n<n>/).
defaults:
  - offline_calibrate
  - transfer_curve_schema
  - _self_

transfer:
  num_seen_tasks: [5, 10, 20, 35]   # the points; each at most the number of seen tasks of a seed

methods: [constant, task_rate_entropy, RNN-BCE, RNN-TDQC, SAFE-MLP-BCE, SAFE-MLP-TDQC]

hydra:
  run:
    dir: ${oc.env:TORCHRL_TDQC_RUNS,outputs}/transfer_curve/${now:%Y-%m-%d_%H-%M-%S}
