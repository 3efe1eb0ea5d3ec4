# python trainers/action_ranking.py --config-name action_ranking_ci
#
# CI: the diagnostic's code path on offline_calibrate's CI dataset (reach-v3 unseen,
# push-v3 seen), tiny guides, short episodes, M = 4. A minute or two on 2 cores once that
# dataset is cached.
defaults:
  - action_search_ci
  - action_ranking_schema
  - _self_

guides: [RNN-TDQC, SAFE-MLP-TDQC, Q-TDQC, probs_entropy, random]
groups: [seen, unseen]
seeds: [0]
episodes_per_task: 1
probe_every: 10
max_probe_step: null
early_step: 60
depths: [1, 2]
extra_guides: []
summarise_from: null

hydra:
  run:
    dir: ${oc.env:TORCHRL_TDQC_RUNS,outputs}/action_ranking_ci/${now:%Y-%m-%d_%H-%M-%S}
