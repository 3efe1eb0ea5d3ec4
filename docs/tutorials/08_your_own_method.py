"""
Evaluate your own method
========================

**What you will learn**

* what a method is to the protocol: a :class:`~torchrl_tdqc.experiment.methods.Method` object with one
  entry point, ``fit(train, context) -> scorer``;
* how to write one in your own file, here a logistic map from the running top-1 token
  confidence to P(success), and how to add the level anchor to it as a post-step
  (:class:`~torchrl_tdqc.experiment.methods.LevelAnchor`);
* how to run :func:`~torchrl_tdqc.experiment.protocol.run_protocol` on it next to the built-in methods,
  and read it in the report's tables.

Everything runs on the synthetic task (:mod:`torchrl_tdqc.data.synthetic`) in a few seconds.
"""

# %%
# A method in one file
# --------------------
#
# The protocol asks three things of a method: its name and where its rows sit (``name``,
# ``display``, ``group``), the dataset keys it reads besides the trajectory contract's
# (``signal_keys``), and :meth:`~torchrl_tdqc.experiment.methods.Method.fit`. ``fit`` gets the seen tasks'
# training episodes, padded to ``[B, T]`` (with a ``"mask"`` of the real steps), and a
# :class:`~torchrl_tdqc.experiment.methods.FitContext` (the split seed, the job's hyperparameters and
# training settings, the val-seen episodes for early stopping, the seen tasks' rates...). It
# returns a scorer: a function from a split's padded episodes to
# :class:`~torchrl_tdqc.experiment.methods.Scores`, a ``[B, T]`` P(success) and a ``[B, T]`` failure score
# (higher = more likely to fail; the ROC-AUCs and the conformal band read it).
#
# The built-in methods are the same kind of object: each row of
# :data:`~torchrl_tdqc.experiment.methods.METHODS` is a :class:`~torchrl_tdqc.experiment.methods.MethodSpec`, whose
# ``fit`` runs its family's (constant, static, reference, learned), then its post-steps.
#
# The method below reads ``"token_probs"`` (``[B, T, D, K]``: the top-K probabilities of each of
# the D action tokens), averages the top-1 probability over the tokens and over the steps so
# far, and maps that running confidence to P(success) with a logistic regression fitted on the
# training steps. With ``anchored=True`` its outputs then go through the level anchor: each
# evaluated task's mean at its stop time is moved to the task's level (a seen task's training
# rate, the task-rate reference's guess for the others), which needs ``"token_entropy"`` too.

import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from sklearn.linear_model import LogisticRegression

from torchrl_tdqc.data import save_dataset
from torchrl_tdqc.data.synthetic import HiddenProgressTask
from torchrl_tdqc.experiment.methods import LEVEL_GUESS_KEY, LevelAnchor, Method, Scores, resolve_methods
from torchrl_tdqc.experiment.protocol import run_protocol
from torchrl_tdqc.experiment.report import build_report


def running_confidence(padded) -> np.ndarray:
    """``[B, T]`` mean over the steps so far of the top-1 token probability (averaged over tokens)."""
    top1 = padded.get("token_probs").amax(-1).mean(-1).double().numpy()
    return np.cumsum(top1, axis=1) / np.arange(1, top1.shape[1] + 1)


@dataclass(frozen=True)
class ConfidenceLogistic(Method):
    """P(success | history) = logistic(a * running top-1 confidence + b), fitted on the training steps."""

    name: str = "confidence_logistic"
    display: str = "Running top-1 confidence, logistic map"
    group: str = "My methods"
    signal_keys: tuple[str, ...] = ("token_probs",)
    anchored: bool = False

    def fit(self, train, context):
        mask = train.get("mask").reshape(train.batch_size).numpy()
        labels = np.broadcast_to(train.get("success")[:, :1, 0].numpy(), mask.shape)
        model = LogisticRegression().fit(running_confidence(train)[mask].reshape(-1, 1), labels[mask])

        def score(padded, *, other_suite=False):
            x = running_confidence(padded)
            prob = model.predict_proba(x.reshape(-1, 1))[:, 1].reshape(x.shape)
            return Scores(success_prob=prob, failure_score=1.0 - prob)

        return LevelAnchor().wrap(score, train, context) if self.anchored else score


# %%
# Run the protocol on it
# ----------------------
#
# :func:`~torchrl_tdqc.experiment.protocol.run_protocol` takes method objects: the registry's
# (:func:`~torchrl_tdqc.experiment.methods.resolve_methods`) and yours, side by side. Each job carries its
# method object, so nothing has to be registered. Neither method here is trained with a loss
# (``trained`` is ``False``), so there is no tuning grid: two evaluation seeds, each a fresh
# split into seen and unseen tasks.

root = Path(tempfile.mkdtemp())
folder = save_dataset(HiddenProgressTask(num_tasks=4).sample(120, seed=0), root / "dataset",
                      {"tasks": ["a", "b", "c", "d"]})
mine = ConfidenceLogistic()
anchored = ConfidenceLogistic(name="confidence_logistic_anchored", display="Running confidence, at each task's level",
                              anchored=True, signal_keys=("token_probs", LEVEL_GUESS_KEY))
methods = [*resolve_methods(["constant"]), mine, anchored]
out = run_protocol(
    methods, str(folder), tuning_seeds=[], eval_seeds=[1, 2],
    split={"unseen_fraction": 0.25, "train_fraction": 0.6},
    train={"lr": 1e-3},  # read by learned methods only
    evaluation={"quantiles": [0.0, 0.5, 1.0], "alphas": [0.2, 0.3]},
)
print([(r.seed, r.method, round(r.splits["unseen"]["brier_stop"], 4)) for r in out.eval_results])

# %%
# Read it in the report
# ---------------------
#
# :func:`~torchrl_tdqc.experiment.report.build_report` takes the same objects and lays the methods out in
# the order given, each under its ``group``; the markdown tables are the ones
# ``trainers/offline_calibrate.py`` writes.

markdown, summary, files = build_report(out.eval_results, methods=methods, splits=["val_seen", "unseen"], pairs=[])
print(files["brier_table.md"])
print(files["roc_auc_table.md"])

# %%
# The level anchor moves each task's outputs by one monotone map: it changes the Brier and the
# pooled ROC-AUC (which compares episodes of different tasks), but within a task the anchored
# method ranks the episodes exactly as the plain one does:

rows = {r["method"]: r for r in summary["roc_auc_task_mean_table"]}
print({name: rows[name]["unseen"][0] for name in (mine.name, anchored.name)})

# %%
# Where to go from here
# ---------------------
#
# * A method that is trained on the tuning grid sets ``trained = True``: each grid point reaches
#   ``fit`` as ``context.hparams``, and the val-seen metric of ``select_by`` picks one.
# * With a process pool or Ray (``launcher=``), each job is pickled to a worker: define the class
#   in a module the workers can import, with plain data as attributes (a lambda attribute is
#   refused, naming the method, before any job starts).
# * To give the trainer scripts a new method by name, add one row to ``_ALL`` in
#   ``torchrl_tdqc/experiment/methods.py``: a :class:`~torchrl_tdqc.experiment.methods.MethodSpec` of an existing family.
