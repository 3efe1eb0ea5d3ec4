# All 50 MetaWorld v3 tasks (MT50), for transfer to tasks the predictors never saw: with the protocol's
# 30% unseen tasks, 35 tasks train and 15 are held out on each seed (experiment=ml45: ML45's 5 instead).
# The token policy is behaviour-cloned on all 50 tasks from their scripted experts with the default
# knobs (5 demonstrations per task, a 64x64 MLP, 3000 steps), and the deployed robot's sensors carry
# Gaussian noise (std 0.01, seeded per episode), as in mt10_graded. The per-task success table
# (on held-out variations) is on the docs' Results page.
kind: metaworld
suite: mt50
tasks: null
num_episodes: 30
seed: 0
max_steps: 500
num_workers: 2
policy: {}
deployment:
  obs_noise: 0.01
