# python trainers/watch_episode.py --config-name watch_episode_ci
#
# CI: the same code path in small: offline_calibrate's CI dataset (16 episodes a task; CI
# builds it first), the seed's own task split (push-v3 held out: with it seen, its 6 held-out
# episodes give too few successes for the band), a tiny predictor, 40-step episodes rendered
# at 64 x 64 every 4th step (a few seconds of frames), the CSV logger.
defaults:
  - watch_episode
  - override logger: csv
  - _self_

dataset:
  num_episodes: 16
split:
  unseen_tasks: null

train:
  epochs: 3
  patience: 2
  model:
    rnn_hidden: 16
    safe_hidden: 16
    mlp_hidden: 16
    head_hidden: 16
max_variations: 6
max_steps: 40
render:
  size: 64
  frame_every: 4
  fps: 5
progress: false

hydra:
  run:
    dir: ${oc.env:TORCHRL_TDQC_RUNS,outputs}/watch_episode_ci/${now:%Y-%m-%d_%H-%M-%S}
