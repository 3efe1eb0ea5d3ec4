# python trainers/watch_episode.py [key=value ...]
#
# Watch the monitor work: MetaWorld episodes of the token policy, rendered off-screen beside
# the live P(success) of a TDQC predictor, the conformal threshold, the alarm step and the
# true outcome; an MP4 and a GIF in the run folder, and the video in the run's wandb log.
# Rendering needs MUJOCO_GL=osmesa (the script sets it) and the system library libosmesa6
# (apt-get install libosmesa6).
#
# The dataset and policy are the calibration experiment's (`dataset` group, the same cache as
# offline_calibrate; built first when missing). The default: push-v3 and peg-insert-side-v3,
# 96 episodes each (offline_calibrate's CI dataset has 16, too few: with 10 training episodes
# the predictor stayed at P = 0.5 and never alarmed), about 5 minutes from an empty cache on 2
# cores and about a minute once cached. `dataset=mt10` watches with the full dataset's
# predictor once offline_calibrate's default run has cached it.
defaults:
  - watch_episode_schema
  - dataset: mt10
  - logger: wandb
  - _self_

dataset:
  tasks: [push-v3, peg-insert-side-v3]
  num_episodes: 96      # per task: 58 push-v3 episodes to train on, 38 held out (val-seen)
  max_steps: 150

task: push-v3           # the task to watch (one of the dataset's)
split:
  seed: 0               # task split and predictor training seed
  unseen_fraction: 0.3  # used when unseen_tasks is null
  train_fraction: 0.6
  unseen_tasks: [peg-insert-side-v3]  # held out: the predictor learns the watched task (as a deployed
                                      # monitor would); the watched variations are new ones all the same

# The predictor: a learned registry method on the policy's signals. predictor_from: an
# action_search run folder (its predictors/seed<split.seed>/<method>.pt); null: the cache
# ($TORCHRL_TDQC_HOME/predictors), trained on the split's training episodes when missing
# (offline_calibrate's training code, early-stopped on val-seen Brier).
method: RNN-TDQC
predictor_from: null
train:
  lr: 0.003
  epochs: 100           # at most; it stops early
  patience: 20          # a short patience stops at a predictor still flat near P = 0.5, whose alarms are noise
  batch_episodes: 8
  weight_decay: 0.01
  target_update_interval: 2   # offline_calibrate's (the results page: how the training settings were chosen)
  class_weights: null
  grad_clip: 1.0
  model:
    rnn_hidden: 32
    safe_hidden: 32
    mlp_hidden: 32
    head_hidden: 32

# The band: a functional conformal band at miscoverage alpha on the failure score of the
# successful episodes outside the training set (val-seen and unseen; 30 on the default).
alpha: 0.2

side_by_side: true      # true: the first success and the first failure among the variations tried (by outcome,
                        # never by alarm), one above the other
variation: 0            # side_by_side=false: which watched variation to play
max_variations: 20      # side_by_side=true: variations tried (unrendered) to find a success and a failure
variation_seed_offset: 5000  # watched variations never coincide with the dataset's
max_steps: 150

# Sized for the README's GIF (a few hundred KB); for a smooth video:
# render.size=240 render.frame_every=1 render.fps=15 (a GIF of about 6 MB, the MP4 under 100 KB).
render:
  size: 128             # scene height and width in pixels
  frame_every: 5        # render every k-th step (the curve holds every step, the alarm line its own step)
  fps: 6
mp4: true
gif: true

offline: false          # true: fail instead of building a missing policy, dataset or predictor
progress: true
run_dir: ${hydra:runtime.output_dir}

hydra:
  run:
    dir: ${oc.env:TORCHRL_TDQC_RUNS,outputs}/watch_episode/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
