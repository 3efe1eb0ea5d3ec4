# python trainers/action_search.py --config-name action_search_ci
#
# CI: the default evaluation in small (the same methods, candidate set, paired McNemar tests)
# on offline_calibrate's CI dataset (two tasks, one unseen), tiny predictors, short episodes,
# M = 4, one process. Under 3 minutes on 2 cores once that dataset is cached (CI runs
# offline_calibrate's ci first; from an empty cache the policy and dataset are built).
defaults:
  - action_search
  - _self_

dataset:
  tasks: [reach-v3, push-v3]
  num_episodes: 12
  max_steps: 150

split:
  seed: 0               # reach-v3 unseen: the policy succeeds there sometimes

train:
  lr: 0.003
  epochs: 3
  patience: 2
  batch_episodes: 16
  model:
    rnn_hidden: 16
    safe_hidden: 16
    mlp_hidden: 16
    head_hidden: 16

q_guide:
  hidden_size: 16
  action_embed_size: 4
  head_hidden: 16

search:
  num_candidates: 4
  search_until_step: 20   # half of the 40-step episodes, as 60 of the default's 200 is early
  search_every: 5         # steps 0, 5, ..., 20
  depth: 10               # a quarter of the episode, as the default's 40 of its successes' 47-106 steps

# the default's methods and the opt-in simulator-free ones, so CI plays every kind of search
methods: [greedy, temperature, lookahead, RNN-BCE, RNN-TDQC, SAFE-MLP-TDQC, RNN-TDQC@0.43, RNN-TDQC/H1, Q-TDQC,
          Q-TDQC@0.3]
seeds: [0, 1, 2]
episodes_per_task: 2
max_steps: 40
workers: 1
progress: false

hydra:
  run:
    dir: ${oc.env:TORCHRL_TDQC_RUNS,outputs}/action_search_ci/${now:%Y-%m-%d_%H-%M-%S}
