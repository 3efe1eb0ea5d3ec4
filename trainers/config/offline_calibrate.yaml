# python trainers/offline_calibrate.py [experiment=default|seeds19|paper_widths|ci|failed_fraction|cross_suite|td_ablation|first_step_references] [key=value ...]
#
# The paper's calibration experiment (its Tables 1-2, Brier-by-quantile, ROC-AUC-vs-Brier and
# conformal TPR/FPR figures) on the MetaWorld benchmark. Protocol (torchrl_tdqc.experiment.protocol):
# each seed draws a task split (split_by_task); every method is trained on the seen tasks'
# training episodes and selected/early-stopped on val-seen only; hyperparameters are chosen
# on the tuning seeds' val-seen Brier, then frozen for the evaluation seeds.
defaults:
  - offline_calibrate_schema
  - dataset: mt10_graded  # graded, within-task-uncertain outcomes (the Results page has its success table); dataset=mt10 for the plain suite
  - launcher: local
  - logger: wandb
  - _self_
  - experiment: default

# Registry names (torchrl_tdqc/experiment/methods.py) or the paper's names ("Max prob.").
methods:
  - constant
  - max_prob
  - avg_prob
  - running_avg_prob
  - avg_entropy
  - running_avg_entropy
  - first_step_logistic    # references for the within-task table: a per-task classifier on step 0 alone
  - first_step_forest
  - task_rate_entropy      # reference for the unseen level: each unseen task's rate guessed across the seen tasks
  - SAFE-RNN
  - SAFE-RNN-TDQC
  - SAFE-MLP
  - SAFE-MLP-BCE
  - SAFE-MLP-TDQC
  - RNN-BCE
  - RNN-TDQC
# The TD ablations of RNN-TDQC (RNN-TDQC-lambda0.5, -lambda0.8, -categorical; the paper has none)
# are experiment=td_ablation: same seeds and frozen hyperparameters, so the same numbers as
# listing them here, without their cost in every run.
# RNN-TDQC-anchored (RNN-TDQC's network with each task's level set: a seen task's training rate, the
# task-rate reference's guess for an unseen one) is named here to run it: 5 more training jobs.
# RNN-TDQC-online starts each task at that level and learns it from the outcomes of the task's
# episodes played before (as a monitor deployed on the task sees them come in): named here too.
# RNN-TDQC-online-slope learns a slope per task as well (how far to trust the reading on that task).
# RNN-TDQC-crossfit fits each task's level on its other folds' outcomes instead (a diagnostic: it reads
# the unseen tasks' labels, as the first-step reference does): what the reading is worth at a level from ~40 labels.
# SAFE-RNN-TDQC-online and SAFE-MLP-TDQC-online read the white-box TD networks with RNN-TDQC-online's level.
# More references by name: first_step_forest_tokens / _features (per task), first_step_pooled_forest_tokens /
# _features (one forest across the seen tasks); experiment=first_step_references runs them all.

seeds:
  tuning: [0]           # hyperparameter selection only (the paper: 2)
  eval: [1, 2, 3, 4, 5] # the reported numbers; must not overlap the tuning seeds (the paper: 19). Five, so
                        # that the paired Wilcoxon test can reach p = 1/32

split:
  unseen_fraction: 0.3  # 3 of 10 tasks held out
  train_fraction: 0.6   # of each seen task's episodes; the rest is val-seen
  unseen_tasks: null    # task names held out on every seed instead of drawn (split=ml45: MetaWorld's ML45 test tasks)
  num_seen_tasks: null  # train on the first n of the seed's seen tasks only (the transfer curve; nested over n)

tuning:
  enabled: true
  grid:                 # product over keys; chosen per method on mean val-seen Brier over tuning seeds
    lr: [0.001, 0.003]

train:
  lr: 0.003             # used when tuning is disabled
  epochs: 20            # at most; early stopping on val-seen (the paper: 1000 epochs)
  patience: 5           # epochs without val-seen improvement before stopping
  batch_episodes: 8     # whole episodes per gradient step (chosen on tuning seed 0's val-seen Brier)
                        # how each of these was chosen: the docs' Results page, "How the training settings were chosen"
  weight_decay: 0.01    # AdamW, as the paper
  target_update_interval: 2   # hard target copy every 2 gradient steps (the authors: 10, over 1000 epochs)
  class_weights: null   # the paper weights rollouts by inverse class frequency ("balanced"); weights move the
                        # loss minimiser away from P(success), so the calibration runs leave them off
  grad_clip: 1.0
  select_by: null       # early stopping on: null (each method's own: val-seen Brier, SAFE-MLP its ROC-AUC),
                        # brier, roc_auc (pooled) or roc_auc_task_mean (within tasks)
  task_input: false     # true: learned predictors also read the task one-hot (their input, flattened, + one-hot)
  model:                # sized for 2 CPU cores (benchmarks/bench_training.py --hidden 256 times a paper-sized GRU)
    rnn_hidden: 32      # black-box GRU (paper: 256 hidden GRU + 512 MLP head)
    safe_hidden: 32     # SAFE-LSTM (paper: 256)
    mlp_hidden: 64      # SAFE-MLP (paper: 256)
    head_hidden: 32

evaluation:
  quantiles: [0.0, 0.2, 0.4, 0.6, 0.8, 1.0]
  ece_bins: 12
  alphas: [0.05, 0.1, 0.15, 0.2, 0.25, 0.3]   # functional conformal band, fitted on val-seen successes
  fit_fraction: 0.5
  example_alpha: 0.1
  example_method: RNN-TDQC      # whose unseen episode + band is drawn
  reference_folds: stratified   # how the first-step references cross-validate a task without training episodes:
                                # stratified (for their within-task ROC-AUC) or unstratified (for their Brier skill:
                                # stratified folds choose each fit part's rate from the held-out labels)
  conventions:                  # docs/evaluation.rst, Evaluation conventions: the project's (default) or SAFE's
    task_min_length: split      # T_k over the evaluated split's episodes (split) or all of the task's rollouts (dataset: SAFE)
    time_index: project         # quantile step min(floor(q T_k), T_k - 1) (project) or round((T_k - 1) q) (safe)
    detection_horizon: episode  # alarms count until the episode's end (episode) or only up to T_k (stop: SAFE's "by earliest stop")
    within_task_readout: at_time  # within-task ROC-AUC from the failure score at T_k (at_time), its running max (max_so_far: the
                                  # readout of SAFE's and the pooled ROC-AUC) or its trailing 10-step mean (smoothed)

ablation:
  failed_fractions: [1.0]       # e.g. [1.0, 0.6, 0.3, 0.1]: share of failed training episodes kept
  failed_methods: [SAFE-RNN-TDQC, RNN-TDQC]

cross_suite: null               # a suite name (mt5x): train on the main dataset, evaluate on all of it

offline: false                  # true: never build the policy/dataset; fail if the cache lacks them
progress: true
run_dir: ${hydra:runtime.output_dir}

hydra:
  run:
    dir: ${oc.env:TORCHRL_TDQC_RUNS,outputs}/offline_calibrate/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
