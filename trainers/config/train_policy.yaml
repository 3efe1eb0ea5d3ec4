# python trainers/train_policy.py [size=ci] [key=value ...]
#
# Behaviour cloning of the token policy (envs.policy.TokenPolicy) on scripted-expert
# demonstrations, then its greedy success table on held-out task variations.
# The defaults are the honest difficulty knobs that give a VLA-like success mix on mt10
# (few demos, a small MLP, a short run); the checkpoint is cached under $TORCHRL_TDQC_HOME.
defaults:
  - _self_
  - size: default

policy:
  suite: mt10
  num_demos: 5          # successful expert demos per task (MetaWorld's MT1(task, seed=0) variations)
  action_noise: 0.0     # std of Gaussian noise on the experts' executed actions
  hidden_sizes: [64, 64]
  steps: 3000           # AdamW steps
  batch_size: 256
  lr: 0.001
  weight_decay: 0.01
  seed: 0
  ensemble_size: 1      # K > 1: a deep ensemble of K MLPs (seeds seed..seed+K-1); the policy is their mean softmax
  ensemble_bootstrap: false  # true: member k trains on a bootstrap resample (seed+k) of each task's demonstrations

retrain: false          # true: train even if the cache holds this policy

evaluate:
  enabled: true
  tasks: null           # null: all tasks of the suite
  num_episodes: 20      # held-out variations per task
  seed: 1000            # variation seeds are hashed from (seed, task, episode): never the demos'
  max_steps: 500
  num_workers: 2

hydra:
  run:
    dir: ${oc.env:TORCHRL_TDQC_RUNS,outputs}/train_policy/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
