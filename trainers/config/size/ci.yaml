# @package _global_
# CI size: two tasks, a few short episodes, a short BC run (the same code path).
policy:
  num_demos: 2
  steps: 200

evaluate:
  tasks: [reach-v3, drawer-close-v3]
  num_episodes: 2
  max_steps: 40

tasks: [reach-v3, drawer-close-v3]
num_episodes: 3
max_steps: 40
frames_per_batch: 100
shard_size: 2
