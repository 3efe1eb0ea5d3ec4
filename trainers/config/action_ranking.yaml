# python trainers/action_ranking.py [key=value ...]
#
# The action-ranking diagnostic of value-guided search: exact greedy-continuation outcomes
# of the search's candidates along greedy episodes, on the seen (tuning) and unseen
# (reported) tasks of the action-search split, and how each guide ranks them. Shares
# action_search's dataset, split, guide training (`train`) and candidate settings (`search`).
defaults:
  - action_search
  - action_ranking_schema
  - _self_

# Learned predictor methods (trained as action_search trains them, or predictors_from=<run>),
# plus probs_entropy and random.
guides: [RNN-TDQC, RNN-BCE, RNN-TDQC-lambda0.8, SAFE-RNN-TDQC, SAFE-MLP-TDQC, probs_entropy, random]
groups: [seen, unseen]
seeds: [0]
episodes_per_task: 3    # greedy episodes per task and seed (variations as action_search's)
probe_every: 10         # probed states at steps 0, 10, 20, ...
max_probe_step: null    # null: probe to the episode's end
early_step: 60          # the early-state AUC column: states at step <= early_step
depths: [1, 10, 20, 40, 80] # lookahead depths H at which every guide is read (one probing pass serves all)
summarise_from: null    # a run folder: recompute its report from its states.csv, without the simulator
extra_guides: []        # e.g. [{label: converged, from: <run folder with predictors/>, methods: [RNN-TDQC]}]

hydra:
  run:
    dir: ${oc.env:TORCHRL_TDQC_RUNS,outputs}/action_ranking/${now:%Y-%m-%d_%H-%M-%S}
