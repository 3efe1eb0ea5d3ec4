# python trainers/collect_rollouts.py [size=ci] [launcher=ray] [key=value ...]
#
# Labelled rollouts of the token policy on a task suite, written to the cache in the
# trajectory contract (torchrl_tdqc.data). Trains or loads the cached policy first.
# Resumable: rerun the same command after an interruption.
defaults:
  - collect_rollouts_schema
  - _self_
  - size: default
  # null: the num_workers-process TorchRL collector on this machine. launcher=ray (a Ray
  # cluster, launcher.address=auto) or launcher=local (a local pool of launcher.num_workers):
  # every shard_size episodes are a job; the dataset is the same bit for bit
  - launcher: null

suite: mt10
tasks: null             # null: all tasks of the suite
num_episodes: 50        # per task, each a distinct seeded variation
seed: 0
max_steps: 500
num_workers: 2          # collector worker processes
envs_per_worker: null   # envs each worker steps as one batch (null: 8; 1 with action diversity); the data do not depend on it
frames_per_batch: 1000
shard_size: 10          # episodes per atomic shard (at most this many are redone after a crash)
progress: true

diversity:              # action diversity (envs.diversity.ActionDiversity); share 0: greedy rollouts
  share: 0.0            # fraction of episodes played off the greedy policy (seeded)
  temperature: 1.5      # sampling temperature of their sampled steps
  step_prob: 1.0        # per-step probability of sampling in such an episode (1: temperature sampling throughout)
  seed: 0

policy:                 # the BC config of the acting policy (see train_policy.yaml)
  suite: ${suite}
  num_demos: 5
  action_noise: 0.0
  hidden_sizes: [64, 64]
  steps: 3000
  batch_size: 256
  lr: 0.001
  weight_decay: 0.01
  seed: 0
  ensemble_size: 1      # K > 1: a deep ensemble of K MLPs (seeds seed..seed+K-1); the policy is their mean softmax
  ensemble_bootstrap: false  # true: member k trains on a bootstrap resample (seed+k) of each task's demonstrations

hydra:
  run:
    dir: ${oc.env:TORCHRL_TDQC_RUNS,outputs}/collect_rollouts/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
