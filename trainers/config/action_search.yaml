# python trainers/action_search.py [key=value ...]
#
# Value-guided test-time action search (paper Algorithm 3) on the unseen tasks of a task
# split, against compute. The dataset and policy are the calibration experiment's
# (`dataset` group, same cache as offline_calibrate; built first when missing); the docs'
# Results page has its run time. The search settings were chosen on the split's SEEN tasks only
# (task_group=seen, seed 0) and the action-ranking diagnostic; the reported tasks are unseen.
defaults:
  - action_search_schema
  - dataset: mt10
  - logger: csv
  - _self_

split:
  seed: 2               # one of offline_calibrate's evaluation seeds: the same unseen tasks as its split
  unseen_fraction: 0.3  # 3 of 10 tasks held out: the search is evaluated on those
  train_fraction: 0.6

# Guiding predictors: trained per seed on the split's training episodes with
# offline_calibrate's own code (torchrl_tdqc.experiment.methods.fit_learned: early stopping on
# val-seen Brier at stop time), unless predictors_from names an earlier action_search run.
predictors_from: null
train:
  lr: 0.001             # fixed (offline_calibrate tunes it on its tuning seeds)
  epochs: 200           # a cap early stopping stops before
  patience: 6
  min_epochs: 30        # no early stop before this many epochs: with 0, RNN-BCE stopped at its untrained start
  batch_episodes: 64
  weight_decay: 0.01
  target_update_interval: 10
  class_weights: null       # as offline_calibrate's default: balanced weights move the minimiser off P(success) (the paper: balanced)
  grad_clip: 1.0
  model:
    rnn_hidden: 64
    safe_hidden: 64
    mlp_hidden: 64
    head_hidden: 64
quantiles: [0.0, 0.2, 0.4, 0.6, 0.8, 1.0]

# The simulator-free Q-guide (methods Q-TDQC, Q-TDQC@<threshold>): a RecurrentQGuide Q(h_t, a)
# trained per seed with TDQC (SARSA through the taken action) on the seen tasks' training episodes
# of a second collection with off-greedy actions (the dataset above plus `diversity`, same
# policy, tasks and variations; built once and cached), early-stopped on the val-seen Brier of
# Q at the taken actions. Its fixed point is the collecting policy's value, so the rollouts must
# take the actions a search asks about.
q_guide:
  diversity: {share: 0.5, temperature: 1.5, step_prob: 0.1, seed: 0}  # half the episodes, a sampled step about every 10
  history: token_probs  # the history signal (action-independent: token_probs, token_entropy, features)
  action: action        # what Q reads as the candidate: action (the decoded env action, chosen on the seen tasks) or tokens (one embedding per token id)
  hidden_size: 64
  action_embed_size: 16
  head_hidden: 64
  train: {}             # overrides of `train` for the Q-guide (lr, epochs, patience, ...)
  search_every: null    # null: search.search_every (its searches cost no simulator steps, so a Q method may search more often)
  search_until_step: search  # 'search': search.search_until_step; an int, or null for every step
  # Branched rollouts added to the Q-guide's training episodes (envs/branches.py): on each seen task's
  # greedy episodes, the search's candidates at its search steps, each continued to its exact outcome.
  # Opt-in, e.g. {variations_per_task: 5, num_candidates: 4, horizon: 80} (the rest as the search's).
  branches: null

search:
  num_candidates: 10    # M (the paper)
  temperature: 1.5      # tau (the paper)
  include_greedy: true  # the greedy action is candidate 0 (M - 1 sampled), so the search leaves it only for a better-rated one; false: the paper's M samples
  dedupe: true          # repeated candidate token vectors are looked ahead once (as the authors' code)
  # Chosen on the seen tasks (action_ranking's depths, then task_group=seen, seed 0; the Results page
  # has the comparison): a one-step lookahead barely moves the guides between candidates; H = 80 is
  # the cheapest depth within one episode of the best.
  depth: 80             # lookahead depth H: the candidate, then H - 1 greedy steps; the guide is read at the end (an ended lookahead scores its exact outcome)
  margin: 0.01          # leave greedy only for a candidate scored more than this above it (needs include_greedy)
  search_until_step: 60 # search only at steps <= 60, where the diagnostic finds every rescuable state; null: every step
  search_every: 10      # search only at steps 0, 10, ..., 60 (the others are greedy): M x H extra steps each
  reuse_lookahead: true # methods that reach the same state with the same candidates share one exact lookahead
                        # (the same episodes bit for bit; each is still charged its extra simulator steps)

# greedy | temperature | <searched>[/H<depth>][@<failure threshold>], searched = probs_entropy | lookahead |
# <predictor method> (H: that method's lookahead depth instead of search.depth) | Q-TDQC (no simulator, no H)
# (probs_entropy, other thresholds: add them; each searched method adds about a quarter of the run's time)
methods:
  - greedy
  - temperature
  - lookahead           # the same search with a constant guide: what the exact outcomes alone give
  - RNN-BCE
  - RNN-TDQC
  - SAFE-MLP-TDQC       # white box: the policy's features, per step
  - RNN-TDQC@0.43       # search only where RNN-TDQC predicts failure above 0.43 (chosen on the seen tasks of
                        # seed 0, H = 80; the Results page has the sweep)
  - RNN-TDQC/H1         # the paper's one-step lookahead (H = 1) with the same guide
  # Simulator-free, opt-in (they add an off-greedy collection and a Q-guide per seed; the Results page
  # has their rows): Q-TDQC (the Q-guide scores the candidates, zero extra simulator steps) and
  # Q-TDQC@0.3 (searching only where 1 - Q(h_t, greedy) exceeds 0.3, chosen on the seen tasks, seed 0).

seeds: [0, 1, 2]        # predictor training, task variations and candidate sampling
episodes_per_task: 20   # seeded variations per task and seed, the same for every method: 3 x 20 x 3 = 180 matched episodes
max_steps: 200          # episode cap at evaluation (greedy successes take 47-106 steps)
variation_seed_offset: 5000  # evaluation variations never coincide with the dataset's
tasks: null             # null: all tasks of task_group
task_group: unseen      # unseen: the reported tasks; seen: the guides' training tasks (for tuning the search)
workers: 2              # parallel processes for guide training (one per seed) and (seed, task) blocks; same numbers

offline: false          # true: fail instead of building a missing policy or dataset
progress: true
run_dir: ${hydra:runtime.output_dir}

hydra:
  run:
    dir: ${oc.env:TORCHRL_TDQC_RUNS,outputs}/action_search/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
