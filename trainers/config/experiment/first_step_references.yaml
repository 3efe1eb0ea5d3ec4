# @package _global_
# The first-step references alone: how much of an episode's outcome step 0 holds, read from each
# kind of input (the white-box features and observation, the black-box token probabilities), one
# scikit-learn classifier per task; and how much of it carries over to a task nobody labelled: the
# same forest fitted once across the seen tasks (the pooled rows). The default run's seeds and
# splits, so the two references it also runs equal its rows. About a minute on 2 cores with the
# dataset cached.
#   python trainers/offline_calibrate.py experiment=first_step_references                   # ROC-AUC
#   python trainers/offline_calibrate.py experiment=first_step_references evaluation.reference_folds=unstratified  # Brier
# On unseen tasks (cross-validated within each task) read the stratified run's within-task ROC-AUC and
# the unstratified run's Brier skill (docs: Results, "With the level from labelled episodes of the task").
methods: [constant, first_step_logistic, first_step_forest, first_step_forest_tokens, first_step_forest_features,
          first_step_pooled_forest_tokens, first_step_pooled_forest_features]
