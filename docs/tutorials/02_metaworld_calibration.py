"""
Calibrating the MetaWorld token policy
======================================

**What you will learn**

* how the benchmark's labelled rollouts are built and cached (``envs``), and what they hold;
* the paper's task-level split: seen tasks (train / val-seen) and unseen tasks;
* training the two black-box calibrators of the paper, **RNN-TDQC** (TD(0)) and **RNN-BCE**
  (Monte-Carlo target, binary cross-entropy), on the policy's top-10 token probabilities;
* reading the Brier and ROC-AUC tables the calibration experiment
  (``trainers/offline_calibrate.py``) prints, here computed with its own job function.

The configuration is small (6 MetaWorld tasks, 30 episodes each, 120 steps at most) so that
the whole tutorial runs in about two minutes on two CPU cores, a first run included.
"""

# %%
# Setup
# -----
#
# TorchRL's multi-process collectors start their workers with the global start method when
# one is set, else with ``"spawn"``, which re-imports the main script in every worker: fine
# for an entry point guarded by ``if __name__ == "__main__"`` (``trainers/*.py``), not for a
# script that runs top to bottom like this one. Forking avoids the re-import.

import multiprocessing

if multiprocessing.get_start_method(allow_none=True) is None:
    multiprocessing.set_start_method("fork")

import contextlib
import io
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch
from torchrl.objectives.utils import ValueEstimators

from envs.cache import cache_home
from envs.datasets import rollout_dataset
from envs.suites import suite_tasks
from torchrl_tdqc.data import episode_index, load_dataset, split_by_task, to_padded_episodes
from torchrl_tdqc.metrics import roc_auc_at_min_length, sequential_brier
from torchrl_tdqc.modules import RecurrentSuccessPredictor
from torchrl_tdqc.objectives import TDQCLoss
from torchrl_tdqc.training import fit_predictor, predict_padded

torch.set_num_threads(1)
started = time.perf_counter()

# %%
# The labelled rollouts
# ---------------------
#
# The policy is a behaviour-cloned token policy (:class:`envs.policy.TokenPolicy`): each of
# the 4 action dimensions is a categorical over 256 bins, like a VLA's action tokens. It is
# trained on 5 scripted-expert demonstrations per MT10 task, few enough that it fails often.
# :func:`envs.datasets.rollout_dataset` returns the folder of its labelled rollouts on the
# given tasks, building what is missing first (demonstrations, policy, then the rollouts with
# a 2-worker TorchRL collector) and caching everything under ``$TORCHRL_TDQC_HOME``. A second
# call with the same settings just returns the path; it is what
# ``python trainers/collect_rollouts.py`` runs.

TASKS = ["reach-v3", "push-v3", "drawer-open-v3", "button-press-topdown-v3", "peg-insert-side-v3", "window-open-v3"]
print("cache:", cache_home())
tick = time.perf_counter()
# A first build shows progress bars on a terminal; on a captured page (these docs) they are noise.
quiet = contextlib.nullcontext() if sys.stderr.isatty() else contextlib.redirect_stderr(io.StringIO())
with quiet:
    path = rollout_dataset("mt10", tasks=TASKS, num_episodes=30, max_steps=120, progress=False)
print(f"dataset ready in {time.perf_counter() - tick:.0f} s: {path.name}")

# %%
# :func:`~torchrl_tdqc.data.load_dataset` reads the memory-mapped steps back and validates
# them against the trajectory contract (one flat ``[N_steps]`` TensorDict, episodes
# contiguous, the label under ``"success"`` on every step and as the last step's reward). The
# per-step signals are the policy's: ``"token_probs"`` ``[4, 10]`` (the top-10 probabilities
# of each action dimension, what a black-box calibrator may read), ``"token_entropy"``,
# ``"chosen_token_probs"`` and ``"features"`` (its penultimate activations, for white-box
# calibrators). ``"task_id"`` indexes the suite's task list.

td, metadata = load_dataset(path)
names = suite_tasks(metadata["suite"])
index = episode_index(td)
print(f"{len(index)} episodes, {td.shape[0]} steps; token_probs per step {tuple(td['token_probs'].shape[1:])}")
for task in index.task_id.unique().tolist():
    rows = index.task_id == task
    print(
        f"  {names[task]:24s} success {float(index.success[rows].float().mean()):.2f}  "
        f"mean length {float(index.length[rows].float().mean()):5.1f}"
    )

# %%
# Successful episodes end at their first success (tens of steps); failures run to the cap.
# That is why ROC-AUC is measured at each task's *minimum* length below: otherwise the
# length alone would give the outcome away.
#
# The split
# ---------
#
# The paper's protocol holds whole tasks out: :func:`~torchrl_tdqc.data.split_by_task` draws
# ``round(0.3 * 6) = 2`` unseen tasks and splits each seen task's episodes 60 % train / 40 %
# val-seen. The seed fixes the split; every method of a seed sees the same one.

SEED = 1
split = split_by_task(td, SEED, unseen_fraction=0.3, train_fraction=0.6)
train, val_seen, unseen = (to_padded_episodes(part) for part in (split.train, split.val_seen, split.unseen))
print("seen tasks:  ", [names[k] for k in split.seen_tasks])
print("unseen tasks:", [names[k] for k in split.unseen_tasks])
for name, part in (("train", train), ("val-seen", val_seen), ("unseen", unseen)):
    print(f"  {name:9s} {part.batch_size[0]:3d} episodes, success rate {float(part['success'][:, 0].mean()):.2f}")

# %%
# RNN-TDQC and RNN-BCE
# --------------------
#
# Both are the same network, a :class:`~torchrl_tdqc.modules.RecurrentSuccessPredictor` (two
# ``Linear-LayerNorm-ReLU`` blocks, a GRU, an MLP head) on ``"token_probs"``; they differ only
# in the loss:
#
# * RNN-TDQC: :class:`~torchrl_tdqc.objectives.TDQCLoss` with TD(0) targets from a target
#   network and a squared error;
# * RNN-BCE: the same loss class with the Monte-Carlo target (``ValueEstimators.TD1``: the
#   label at every step) and ``loss_function="bce"``, which is the per-step binary
#   cross-entropy of the paper's baseline.
#
# :func:`~torchrl_tdqc.training.fit_predictor` trains on whole episodes and keeps the weights
# with the best val-seen Brier. The network is much smaller than the paper's (GRU 32 instead
# of 256) and training is short, to fit two CPU cores. Give TD(0) some patience: the label
# reaches the early steps only through the chain of bootstrapped targets (one step per
# target-network copy), so its validation score can sit still for several epochs before it
# drops; stopping after a handful of flat epochs would compare an unfinished TDQC with a
# finished BCE.


def make_method(name: str, seed: int):
    torch.manual_seed(seed)
    predictor = RecurrentSuccessPredictor("token_probs", (4, 10), hidden_size=32)
    if name == "RNN-TDQC":
        loss = TDQCLoss(predictor, loss_function="l2", class_weights=None)
        loss.make_value_estimator(ValueEstimators.TD0)
    else:  # RNN-BCE
        loss = TDQCLoss(predictor, loss_function="bce", class_weights=None, delay_value=False)
        loss.make_value_estimator(ValueEstimators.TD1)
    return predictor, loss


predictors = {}
for name in ("RNN-TDQC", "RNN-BCE"):
    predictor, loss = make_method(name, SEED)
    tick = time.perf_counter()
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="No target network updater")  # fit_predictor adds it
        fit = fit_predictor(
            predictor, loss, train, val_seen, epochs=100, patience=10, lr=3e-3, batch_size=16,
            target_update_interval=2, seed=SEED,
        )
    predictors[name] = predictor
    print(
        f"{name}: best val-seen Brier {fit.best_val:.4f} at epoch {fit.best_epoch} "
        f"({len(fit.history)} epochs, {time.perf_counter() - tick:.0f} s)"
    )

# %%
# The two numbers of the paper's tables
# -------------------------------------
#
# * **Brier at stop time** (lower is better): each episode's ``(f(h_t) - y)^2`` at
#   ``t = T_k - 1``, with ``T_k`` the shortest episode of its task, i.e. the last step every
#   episode of the task has (:func:`~torchrl_tdqc.metrics.sequential_brier`).
# * **ROC-AUC at the per-task minimum length** (higher is better): each episode's score is its
#   highest *failure* score ``1 - f(h_t)`` over ``t < T_k``, pooled over the split, failure =
#   positive class (:func:`~torchrl_tdqc.metrics.roc_auc_at_min_length`).
#
# The constant predictor (the training success rate everywhere) is the reference for the
# Brier score; 0.5 is chance for ROC-AUC.


def split_numbers(success_prob: np.ndarray, padded) -> tuple[float, float]:
    mask = padded["mask"].numpy()
    labels = padded["success"][:, 0, 0].numpy().astype(int)
    task_id = padded["task_id"][:, 0].numpy()
    brier = sequential_brier(success_prob, mask, labels, task_id).stop_time
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # a one-class task: its own ROC-AUC is nan
        roc = roc_auc_at_min_length(1.0 - success_prob, mask, labels, task_id).pooled
    return brier, roc


rate = float(train["success"][:, 0].mean())
print(f"{'seed ' + str(SEED):14s} {'Brier seen':>11s} {'Brier unseen':>13s} {'ROC seen':>9s} {'ROC unseen':>11s}")
for name in ("constant", "RNN-BCE", "RNN-TDQC"):
    cells = []
    for padded in (val_seen, unseen):
        prob = np.full(tuple(padded.batch_size), rate) if name == "constant" else predict_padded(predictors[name], padded).numpy()
        cells.append(split_numbers(prob, padded))
    (b_seen, r_seen), (b_unseen, r_unseen) = cells
    print(f"{name:14s} {b_seen:11.3f} {b_unseen:13.3f} {r_seen:9.3f} {r_unseen:11.3f}")

# %%
# One seed is one draw of the split, and with 4 seen tasks the unseen column depends a lot on
# *which* two tasks were held out. The paper averages over 19 evaluation seeds.
#
# The experiment's tables
# -----------------------
#
# ``trainers/offline_calibrate.py`` runs that protocol (:func:`torchrl_tdqc.experiment.protocol.run_protocol`):
# one job per (seed, method), each a pure function of a :class:`torchrl_tdqc.experiment.jobs.Job` (split,
# fit with early stopping on the val-seen Brier at stop time, evaluate), then the tables of
# :mod:`torchrl_tdqc.experiment.report`. Here the same job function and table code run on three
# evaluation seeds, with the settings above, for the constant predictor, the static
# "max prob." score (an isotonic map of the policy's own confidence, fitted on the training
# episodes) and the two calibrators.

from torchrl_tdqc.experiment.jobs import Job, run_job  # noqa: E402
from torchrl_tdqc.experiment.report import metric_table, table_markdown  # noqa: E402

METHODS = ["constant", "max_prob", "RNN-BCE", "RNN-TDQC"]
EVAL_SEEDS = [1, 2, 3]
settings = dict(
    epochs=100, patience=10, batch_episodes=16, weight_decay=0.01, target_update_interval=2,
    class_weights=None, grad_clip=1.0,
    model=dict(rnn_hidden=32, safe_hidden=32, mlp_hidden=64, head_hidden=32),
)
evaluation = dict(quantiles=[0.0, 0.2, 0.4, 0.6, 0.8, 1.0], ece_bins=12, alphas=[0.2], fit_fraction=0.5,
                  example_alpha=0.2)
tick = time.perf_counter()
results = [
    run_job(Job(
        phase="eval", seed=seed, method=method, hparams={"lr": 3e-3} if method.startswith("RNN") else {},
        dataset=str(path), split=dict(unseen_fraction=0.3, train_fraction=0.6), train=settings,
        evaluation=evaluation,
    ))
    for seed in EVAL_SEEDS
    for method in METHODS
]
print(f"{len(results)} jobs in {time.perf_counter() - tick:.0f} s")
for res in results[:: len(METHODS)]:
    print(f"seed {res.seed}: unseen tasks {[names[k] for k in res.unseen_tasks]}")

splits = ["val_seen", "unseen"]
print(table_markdown(metric_table(results, "brier_stop", METHODS, splits), splits,
                     title="Brier score at stop time (mean ± std over 3 seeds)", arrow="↓", best="min"))
print()
print(table_markdown(metric_table(results, "roc_auc", METHODS, splits, scale=100.0), splits,
                     title="ROC-AUC x 100 at the per-task minimum length (mean ± std over 3 seeds)",
                     arrow="↑", digits=1, best="max"))

# %%
# How to read them
# ----------------
#
# * **Seen** is val-seen: new episodes of the training tasks. Both calibrators should beat the
#   constant predictor's Brier there and rank failures well above chance.
# * **Unseen** tasks are the hard column: a task's base rate is not known in advance, and the
#   constant predictor (the seen tasks' rate) can be far off. A calibrator that has learnt how
#   the policy's token distribution looks when things go wrong transfers; one that has
#   learnt task identities does not.
# * The ``±`` is the spread over seeds. With 3 seeds of a 6-task, 180-episode dataset it is
#   as large as the gap between RNN-TDQC and RNN-BCE, whichever way that gap points here:
#   this configuration shows the workflow, not the paper's result (72 training episodes
#   from 4 tasks, a 32-unit GRU, a few hundred gradient steps). The default run
#   (``python trainers/offline_calibrate.py``: all ten MT10 tasks, 50 episodes each,
#   several seeds) is the one to read for conclusions.
# * The static max-prob. score shows the paper's other point: the policy's own token
#   confidence is a poor predictor of success until it is calibrated on labelled rollouts.

# %%
# A new task's level, learned as its outcomes come in
# ---------------------------------------------------
#
# On an unseen task a calibrator reads the episode but must guess how often the task succeeds,
# and that guess is most of its Brier there. A monitor deployed on the task sees each
# episode's outcome when it ends. :func:`~torchrl_tdqc.task_level.online_task_levels` replays
# that: the episodes of a task in the order they were played, each moved by one logit offset
# fitted to the outcomes of the task's episodes *before* it (read at its stop time, under a
# prior of 1 logit around the predictor's own level), never its own. In a rollout,
# :class:`~torchrl_tdqc.task_level.OnlineTaskLevel` holds the offsets,
# :class:`~torchrl_tdqc.modules.TaskLevelShift` after the predictor applies them, and
# ``level.update(task, p, success)`` after each episode moves them. Back to the split above
# (seed 1), RNN-TDQC's unseen episodes:

from torchrl_tdqc.metrics import stop_indices  # noqa: E402
from torchrl_tdqc.task_level import online_task_levels  # noqa: E402

task = unseen["task_id"][:, 0].numpy()
outcome = unseen["success"][:, 0, 0].numpy()
stop = stop_indices(unseen["mask"].numpy().sum(1), task)  # each task's stop time
own = predict_padded(predictors["RNN-TDQC"], unseen).numpy()
online = online_task_levels(own, task, stop, outcome, prior_std=1.0)
print(f"unseen Brier at stop time: RNN-TDQC {split_numbers(own, unseen)[0]:.3f}, "
      f"with each task's level learned online {split_numbers(online, unseen)[0]:.3f}")

# %%
# The offset moves most over a task's first few episodes, so a task's episodes are no longer on
# one scale: rank them (and stop early) with the predictor's own score, and read the
# probability with the learned level. On the default suite this takes RNN-TDQC's unseen Brier
# from 0.223 to 0.153 over seeds 1-5 (``RNN-TDQC-online`` in ``trainers/offline_calibrate.py``;
# the Results page).

print(f"tutorial ran in {time.perf_counter() - started:.0f} s")
