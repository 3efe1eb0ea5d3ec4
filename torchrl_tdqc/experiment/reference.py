"""The first-step reference: a per-task classifier on an episode's first step alone.

Not a monitor (it never updates after step 0) but a yardstick for the within-task table: with
deterministic physics and a greedy policy an episode's outcome is a function of its initial
state, so a plain scikit-learn classifier on step-0 inputs shows how much within-task signal
there is to find. One classifier per task:

- a task with training episodes (a seen task) is fitted on them and predicts the evaluated
  episodes (val-seen): the same split as every other method;
- a task without training episodes (unseen, or any task of another suite, whose ids name
  other tasks: ``predict(padded, other_suite=True)``) is cross-validated within its
  evaluated episodes (``folds="stratified"``, the default: stratified ``k``-fold,
  ``k = min(5, smaller class size)``; ``folds="unstratified"``: plain ``k``-fold, ``k = min(5, n)``;
  both shuffled with the job's seed): it uses those tasks' labels, which no monitor has, so on
  unseen tasks the row is an upper reference, not a competitor.
  Stratification fixes each fold's fit part at the task's own rate, a choice made from the
  held-out labels: right for the within-task ROC-AUC (unstratified folds add fold-to-fold level
  differences that run against the held-out labels, a pessimistic AUC), but it flatters the
  Brier, since a constant per fold then ties the task's own rate instead of losing to it by about
  ``1 / n_fit + 1 / n``. So on unseen tasks read the stratified row's ROC-AUC and the unstratified
  row's Brier skill (the folds :func:`torchrl_tdqc.task_level.cross_fitted_task_levels` uses;
  ``evaluation.reference_folds`` in ``trainers/offline_calibrate.py``).

A task with one outcome only in training gets that outcome's rate, constant; so does, when
cross-validated on stratified folds, a task with fewer than two evaluated episodes of one outcome
(no stratified 2-fold split exists): its own evaluated rate, which ties the oracle rate there.
Unstratified folds need no such case: a fold whose fit part holds one outcome predicts it (only a
task with a single evaluated episode, with nothing else to fit on, gets its own outcome). The
prediction is held over the whole episode: ``[B, T]`` P(success) equal to the step-0 prediction.

The pooled first-step reference (:func:`fit_pooled_first_step_reference`) is the same classifier
fitted once across every training task's episodes and applied unchanged to every task: it reads no
label but the training episodes', so on an unseen task it is what a step-0 classifier carries over
from the seen tasks, the yardstick a monitor can actually be held to there. Where the per-task
reference is high on unseen tasks and the pooled one near chance, the step-0 signal is there but
is each task's own (which initial states fail differs from task to task).

The task-rate reference (:func:`fit_task_rate_reference`) is the other yardstick: how well a
task's *level* can be guessed when no episode of it was labelled. It outputs a constant per
task: a seen task's training rate, and for a task without training episodes the rate a straight
line fitted across the seen tasks (task rate against the task's mean signal) gives at that
task's mean signal. A constant within a task has no within-task skill, so its Brier skill over
the unseen tasks' own rates (:func:`~torchrl_tdqc.metrics.brier_skill_over_task_rate`) is
``-sum_k n_k (guess_k - rate_k)^2 / sum_k n_k rate_k (1 - rate_k)``: the price of the level
error alone, which a monitor's reading of the episode must pay back before its skill there can
be positive. :func:`torchrl_tdqc.task_level.shift_to_task_levels` gives a learned predictor such
a level while keeping its reading of the episode: one logit shift per task.
"""
from __future__ import annotations

from typing import Callable

import numpy as np
from sklearn.ensemble import RandomForestClassifier
from sklearn.linear_model import LogisticRegression
from sklearn.model_selection import KFold, StratifiedKFold
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import StandardScaler
from tensordict import TensorDictBase

__all__ = [
    "REFERENCE_MODELS",
    "REFERENCE_FOLDS",
    "reference_folds",
    "make_classifier",
    "first_step_inputs",
    "fit_first_step_reference",
    "fit_pooled_first_step_reference",
    "early_signal_mean",
    "fit_task_rate_reference",
]

#: The classifiers a reference method can name.
REFERENCE_MODELS = ("logistic", "forest")
#: How a task without training episodes is cut into folds (see the module docstring), the default first.
REFERENCE_FOLDS = ("stratified", "unstratified")


def reference_folds(folds: str | None = None) -> str:
    """``folds`` checked (``evaluation.reference_folds``), ``None`` for the default.

    Examples:
        >>> reference_folds(), reference_folds("unstratified")
        ('stratified', 'unstratified')
    """
    folds = REFERENCE_FOLDS[0] if folds is None else folds
    if folds not in REFERENCE_FOLDS:
        raise ValueError(f"evaluation.reference_folds={folds!r}; expected one of {REFERENCE_FOLDS}")
    return folds


def _check_model(model: str) -> None:
    if model not in REFERENCE_MODELS:
        raise ValueError(f"reference model {model!r}; expected one of {REFERENCE_MODELS}")


def _held_over_episode(prob: np.ndarray, padded: TensorDictBase) -> np.ndarray:
    """``[B]`` predictions as ``[B, T]``: every step of an episode gets the episode's value."""
    return np.repeat(prob[:, None], padded.batch_size[1], axis=1)


def make_classifier(model: str, seed: int):
    """A fresh scikit-learn classifier: standardised L2 logistic regression, or a random forest."""
    _check_model(model)
    if model == "logistic":
        return make_pipeline(StandardScaler(), LogisticRegression(C=1.0, max_iter=2000))
    return RandomForestClassifier(n_estimators=200, min_samples_leaf=2, random_state=seed, n_jobs=1)


def first_step_inputs(padded: TensorDictBase, in_key: str) -> np.ndarray:
    """``[B, D]``: ``padded[in_key]`` at step 0, flattened (padded episodes start at step 0)."""
    values = padded.get(in_key)[:, 0]
    return values.reshape(values.shape[0], -1).double().numpy()


def _labels_tasks(padded: TensorDictBase) -> tuple[np.ndarray, np.ndarray]:
    return (padded.get("success")[:, 0].reshape(-1).numpy().astype(np.int64),
            padded.get("task_id")[:, 0].reshape(-1).numpy().astype(np.int64))


def _fit(model: str, seed: int, x_fit: np.ndarray, y_fit: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
    """``x -> P(success)`` of a classifier fitted on one task (its rate when one outcome only)."""
    if y_fit.min() == y_fit.max():
        rate = float(y_fit[0])
        return lambda x: np.full(len(x), rate)
    clf = make_classifier(model, seed).fit(x_fit, y_fit)
    column = list(clf.classes_).index(1)
    return lambda x: clf.predict_proba(x)[:, column]


def _cross_validated(model: str, seed: int, x: np.ndarray, y: np.ndarray, folds: str) -> np.ndarray:
    if folds == "unstratified":
        if len(y) < 2:
            return np.full(len(y), float(y.mean()))
        # the folds are a function of the episode count and the seed alone, never of the labels
        splitter = KFold(n_splits=min(5, len(y)), shuffle=True, random_state=seed)
    else:
        smaller = int(min(y.sum(), len(y) - y.sum()))
        if smaller < 2:
            return np.full(len(y), float(y.mean()))
        splitter = StratifiedKFold(n_splits=min(5, smaller), shuffle=True, random_state=seed)
    out = np.empty(len(y))
    for fit, held in splitter.split(x, y):
        out[held] = _fit(model, seed, x[fit], y[fit])(x[held])
    return out


def fit_first_step_reference(
    model: str, in_key: str, train: TensorDictBase, *, seed: int, folds: str = "stratified"
) -> Callable[[TensorDictBase], np.ndarray]:
    """Fits one classifier per training task; returns ``padded -> [B, T] P(success)``.

    Args:
        model: ``"logistic"`` or ``"forest"`` (:func:`make_classifier`).
        in_key: the per-step input read at step 0 (``"features"``, ``"token_probs"``, ``"observation"``).
        train: ``[B, T]`` padded training episodes.

    Keyword Args:
        seed: seeds the forest and the cross-validation folds.
        folds: ``"stratified"`` (the default) or ``"unstratified"``: how a task without training
            episodes is cut into folds (see the module docstring).

    ``predict(padded, *, other_suite=False)``: with ``other_suite=True`` the episodes come from
    another suite, whose task ids name other tasks even where they equal a training task's, so
    every task is cross-validated within its evaluated episodes.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> x = torch.randn(40, 3, 2); y = (x[:, 0, 0] > 0).float()
        >>> td = TensorDict({"features": x, "success": y[:, None].expand(40, 3),
        ...                  "task_id": torch.zeros(40, 3, dtype=torch.int64)}, [40, 3])
        >>> predict = fit_first_step_reference("logistic", "features", td[:30], seed=0)
        >>> prob = predict(td[30:])
        >>> prob.shape, bool(((prob[:, 0] > 0.5) == (y[30:].numpy() > 0)).mean() >= 0.8)
        ((10, 3), True)
    """
    _check_model(model)
    folds = reference_folds(folds)
    x_train = first_step_inputs(train, in_key)
    y_train, t_train = _labels_tasks(train)
    fitted = {int(k): _fit(model, seed, x_train[t_train == k], y_train[t_train == k]) for k in np.unique(t_train)}

    def predict(padded: TensorDictBase, *, other_suite: bool = False) -> np.ndarray:
        x = first_step_inputs(padded, in_key)
        y, tasks = _labels_tasks(padded)
        prob = np.empty(len(y))
        for k in np.unique(tasks):
            rows = tasks == k
            if int(k) in fitted and not other_suite:
                prob[rows] = fitted[int(k)](x[rows])
            else:
                prob[rows] = _cross_validated(model, seed, x[rows], y[rows], folds)
        return _held_over_episode(prob, padded)

    return predict


def fit_pooled_first_step_reference(
    model: str, in_key: str, train: TensorDictBase, *, seed: int
) -> Callable[[TensorDictBase], np.ndarray]:
    """Fits one classifier across all training tasks; returns ``padded -> [B, T] P(success)``.

    The classifier reads step 0's ``in_key`` (no task id) of every training episode and predicts
    every evaluated episode from its own step 0 alone, whatever its task or suite: the evaluated
    episodes' labels are never read (training on one outcome only gives that outcome's rate).

    Args:
        model: ``"logistic"`` or ``"forest"`` (:func:`make_classifier`).
        in_key: the per-step input read at step 0 (``"features"``, ``"token_probs"``, ``"observation"``).
        train: ``[B, T]`` padded training episodes.

    Keyword Args:
        seed: seeds the forest.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> x = torch.randn(40, 3, 2); y = (x[:, 0, 0] > 0).float()
        >>> task = torch.arange(40)[:, None].expand(40, 3) % 4     # one rule shared by 4 tasks
        >>> td = TensorDict({"features": x, "success": y[:, None].expand(40, 3), "task_id": task}, [40, 3])
        >>> seen = task[:, 0] < 3
        >>> predict = fit_pooled_first_step_reference("logistic", "features", td[seen], seed=0)
        >>> prob = predict(td[~seen])                                 # task 3: no training episode
        >>> prob.shape, bool(((prob[:, 0] > 0.5) == (y[~seen].numpy() > 0)).mean() >= 0.8)
        ((10, 3), True)
    """
    _check_model(model)
    y_train, _ = _labels_tasks(train)
    fitted = _fit(model, seed, first_step_inputs(train, in_key), y_train)

    def predict(padded: TensorDictBase, *, other_suite: bool = False) -> np.ndarray:
        # other_suite changes nothing: no task's own fit or labels are used
        prob = fitted(first_step_inputs(padded, in_key))
        return _held_over_episode(prob, padded)

    return predict


def early_signal_mean(padded: TensorDictBase, in_key: str, steps: int) -> np.ndarray:
    """``[B]``: the mean of ``padded[in_key]`` over its entries and each episode's first ``steps`` real steps.

    For ``"token_entropy"`` (``[B, T, D]``) it is the episode's mean token entropy early on: how
    unsure the policy is at the start, a signal any black-box monitor has.
    """
    if steps < 1:
        raise ValueError(f"early_signal_mean: steps={steps}; expected >= 1")
    values = padded.get(in_key)[:, :steps].double()
    values = values.reshape(*values.shape[:2], -1).mean(-1)
    mask = padded.get("mask")[:, :steps].double()
    return ((values * mask).sum(1) / mask.sum(1)).numpy()


def fit_task_rate_reference(
    in_key: str, train: TensorDictBase, *, steps: int = 10
) -> Callable[[TensorDictBase], np.ndarray]:
    """Fits the task-rate line across the training tasks; returns ``padded -> [B, T] P(success)``.

    Each training task ``k`` gives one point ``(m_k, r_k)``: its episodes' mean
    :func:`early_signal_mean` and its success rate; an ordinary least-squares line is fitted to
    them (flat at the training episodes' rate when there is one training task, or all share one
    mean). ``predict`` gives a training task its rate ``r_k``, and any other task ``j`` the line
    at ``m_j``, the mean over *its evaluated episodes* (their inputs, never their labels),
    clipped to [0, 1]; every step of an episode gets its task's value.

    Args:
        in_key: the per-step signal averaged (``"token_entropy"`` for the black-box reference).
        train: ``[B, T]`` padded training episodes.

    Keyword Args:
        steps: the early steps averaged (each episode's first ``steps`` real steps).

    ``predict(padded, *, other_suite=False)``: with ``other_suite=True`` every task gets the
    line (another suite's task ids name other tasks even where they equal a training task's).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> task = torch.arange(4).repeat_interleave(10)             # 4 tasks x 10 episodes
        >>> signal = (task.float() / 4)[:, None, None].expand(40, 3, 2)  # task k: mean signal k / 4
        >>> label = (torch.arange(40) % 10 < 2 * task + 2).float()   # task k: rate (2k + 2) / 10
        >>> td = TensorDict({"token_entropy": signal, "success": label[:, None].expand(40, 3),
        ...                  "task_id": task[:, None].expand(40, 3), "mask": torch.ones(40, 3, dtype=torch.bool)}, [40, 3])
        >>> predict = fit_task_rate_reference("token_entropy", td[:30])  # tasks 0-2 seen
        >>> [round(float(v), 2) for v in predict(td)[::10, 0]]         # task 3 from the line: 0.8
        [0.2, 0.4, 0.6, 0.8]
    """
    y_train, t_train = _labels_tasks(train)
    tasks = [int(k) for k in np.unique(t_train)]
    signal = early_signal_mean(train, in_key, steps)
    rates = {k: float(y_train[t_train == k].mean()) for k in tasks}
    points = np.array([signal[t_train == k].mean() for k in tasks])
    if len(tasks) < 2 or np.ptp(points) == 0:
        # one point (or all at one signal) fixes no slope: the line is flat at the training rate
        slope, intercept = 0.0, float(y_train.mean())
    else:
        slope, intercept = np.polyfit(points, np.array([rates[k] for k in tasks]), 1)

    def predict(padded: TensorDictBase, *, other_suite: bool = False) -> np.ndarray:
        _, task_ids = _labels_tasks(padded)
        values = early_signal_mean(padded, in_key, steps)
        prob = np.empty(len(task_ids))
        for k in np.unique(task_ids):
            rows = task_ids == k
            guess = float(np.clip(slope * values[rows].mean() + intercept, 0.0, 1.0))
            prob[rows] = rates[int(k)] if int(k) in rates and not other_suite else guess
        return _held_over_episode(prob, padded)

    return predict
