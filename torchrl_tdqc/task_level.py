"""A success predictor's level on each task: set to a known rate, or learned online from outcomes.

A predictor trained on some tasks reads an episode of another task with the order right (which
episodes look better) more often than the level (how often the task succeeds): its within-task
ROC-AUC can be good while its Brier is poor. Both tools here move a task's outputs by one logit
offset, the same at every step, so a task's episodes keep their order at every step (and their
within-task ROC-AUC) while the task's level moves:

- :func:`shift_to_task_levels`: to a given level per task (a seen task's training rate, a guess
  for an unseen one), when nothing of the task's outcomes is known;
- :class:`OnlineTaskLevel` (and :func:`online_task_levels` over a batch of episodes in the order
  they were played): learned from the outcomes of the task's finished episodes, as a monitor
  deployed on a new task sees them come in. The offset is the maximum a posteriori logistic fit
  of the finished episodes' outcomes on their read-out logits, under a Gaussian prior centred on
  a starting offset; each episode is predicted with the offset of the episodes before it only.
  With ``slope_std`` the fit also learns a slope per task (how far the predictor's reading of
  the task's episodes should spread them), under a prior centred on 1; a positive slope keeps
  the order of a task's episodes at every step;
- :func:`cross_fitted_task_levels`: learned from a labelled calibration set of the task, measured
  on every episode by cross-fitting (each episode's offset fitted on its task's other folds): what
  the reading of an episode is worth once the level is set from about ``0.8 n`` labelled episodes.
"""
from __future__ import annotations

from typing import Mapping

import numpy as np

__all__ = ["task_level_shifts", "shift_to_task_levels", "OnlineTaskLevel", "online_task_levels", "cross_fitted_task_levels"]

_PROB_CLIP = 1e-6
_LEVEL_CLIP = 1e-4


def _logits(prob: np.ndarray) -> np.ndarray:
    from scipy.special import logit

    return logit(np.clip(np.asarray(prob, dtype=np.float64), _PROB_CLIP, 1 - _PROB_CLIP))


def task_level_shifts(
    prob: np.ndarray, task_id: np.ndarray, read_index: np.ndarray, levels: Mapping[int, float]
) -> dict[int, float]:
    """``{task: d_k}``: the logit offset that puts each task's mean output at ``read_index`` on its level.

    ``d_k`` solves ``mean_i sigmoid(logit(prob[i, read_index[i]]) + d_k) = levels[k]`` over task
    ``k``'s episodes. Probabilities are clipped to ``[1e-6, 1 - 1e-6]`` before the logit and levels
    to ``[1e-4, 1 - 1e-4]`` (a task that always succeeded gets 0.9999).

    Args:
        prob: ``[B, T]`` P(success).
        task_id: ``[B]`` task ids; every one must have a level.
        read_index: ``[B]`` the step each episode's level is read at (its task's stop time).
        levels: ``{task: level in [0, 1]}``.

    Examples:
        >>> shifts = task_level_shifts(np.array([[0.5], [0.5]]), np.array([0, 1]), np.array([0, 0]), {0: 0.5, 1: 0.9})
        >>> abs(round(shifts[0], 6)), round(shifts[1], 4)   # logit(0.9) = 2.1972
        (0.0, 2.1972)
    """
    from scipy.optimize import brentq
    from scipy.special import expit

    missing = sorted(set(int(k) for k in np.unique(task_id)) - set(int(k) for k in levels))
    if missing:
        raise ValueError(f"task_level_shifts: tasks {missing} have no level")
    z = _logits(prob)
    read = z[np.arange(len(z)), read_index]
    shifts = {}
    for k in np.unique(task_id):
        rows = task_id == k
        target = float(np.clip(levels[int(k)], _LEVEL_CLIP, 1 - _LEVEL_CLIP))
        # the mean is increasing in d; at +-30 it is past every clipped target
        shifts[int(k)] = float(brentq(lambda d: expit(read[rows] + d).mean() - target, -30.0, 30.0, xtol=1e-12))
    return shifts


def shift_to_task_levels(
    prob: np.ndarray, task_id: np.ndarray, read_index: np.ndarray, levels: Mapping[int, float]
) -> np.ndarray:
    """``[B, T]`` P(success) with one logit shift per task, so that each task's mean at ``read_index`` is its level.

    The shift of task ``k`` is :func:`task_level_shifts`' ``d_k`` and moves every step of its
    episodes: the order of a task's episodes at any step is kept (so is its within-task
    ROC-AUC), only the task's level moves. The arguments are :func:`task_level_shifts`'.

    Examples:
        >>> prob = np.array([[0.2, 0.3], [0.6, 0.7], [0.5, 0.5]])
        >>> out = shift_to_task_levels(prob, np.array([0, 0, 1]), np.array([1, 1, 0]), {0: 0.8, 1: 0.5})
        >>> round(float(out[:2, 1].mean()), 6), bool(out[0, 1] < out[1, 1]), round(float(out[2, 0]), 6)
        (0.8, True, 0.5)
    """
    from scipy.special import expit

    shifts = task_level_shifts(prob, task_id, read_index, levels)
    offset = np.array([shifts[int(k)] for k in task_id])
    return expit(_logits(prob) + offset[:, None])


class OnlineTaskLevel:
    """Per-task logit offsets of a success predictor, learned from the outcomes of finished episodes.

    For task ``k`` with finished episodes ``j`` (read-out logit ``z_j``, outcome ``y_j``) the
    offset is ``argmin_d sum_j -log Bernoulli(y_j; sigmoid(z_j + d)) + (d - d0_k)^2 / (2 s^2)``:
    a one-parameter logistic recalibration under a Gaussian prior of scale ``s = prior_std`` centred on
    ``d0_k = prior_shift[k]`` (0, the predictor's own level, for a task not in it). With no
    finished episode the offset is ``d0_k``; as episodes finish it moves to the level their
    outcomes say. The objective is strictly convex, and its minimiser lies within
    ``d0_k +- n s^2`` (``n`` finished episodes), so a bracketed root of its derivative finds it exactly.

    With ``slope_std = s_a`` the map is two-parameter, ``logit' = a_k (z - m_k) + m_k + d_k`` with
    ``m_k`` the mean read-out logit of the task's finished episodes (so that the slope spreads
    the task's episodes about their own centre and leaves the level to ``d_k``), fitted by the
    same maximum a posteriori logistic fit plus a prior ``(a_k - 1)^2 / (2 s_a^2)``: a predictor
    that reads a new task's episodes in the right order but too sharply (or too timidly) gets a
    slope below (above) 1. Learning two numbers costs more outcomes than one; it pays on tasks
    with some hundreds of episodes (the docs' Results page). The objective is strictly convex;
    a damped Newton method finds its minimiser to ``1e-10``.

    Keyword Args:
        prior_std (float): ``s > 0``: how far, in logits, the outcomes may move the level per
            unit of evidence (small: trust the starting level; large: follow the outcomes).
        prior_shift (dict[int, float], optional): ``{task: d0_k}``, e.g. from
            :func:`task_level_shifts` at a guessed level.
        slope_std (float, optional): ``s_a > 0``, the slope prior's scale; ``None`` (default):
            the slope is 1 and only the offset is learned.

    Examples:
        >>> level = OnlineTaskLevel(prior_std=2.0)
        >>> level.shift(3)                        # nothing finished yet: the prior centre
        0.0
        >>> for success in (1, 1, 1, 0, 1, 1, 1, 1):
        ...     level.update(3, 0.5, success)     # the predictor said 0.5; the task succeeds 7 times in 8
        >>> round(float(level.apply(np.array([0.5]), 3)[0]), 3)   # moved up, short of 7/8 by the prior
        0.826
        >>> sloped = OnlineTaskLevel(prior_std=1.0, slope_std=1.0)
        >>> for p, success in ((0.9, 1), (0.1, 1), (0.8, 0), (0.2, 0)) * 5:
        ...     sloped.update(0, p, success)     # its reading says nothing of these outcomes
        >>> round(sloped.slope(0), 3), round(float(sloped.apply(np.array([0.9]), 0)[0]), 3)   # flattened
        (0.056, 0.531)
    """

    def __init__(self, *, prior_std: float, prior_shift: Mapping[int, float] | None = None,
                 slope_std: float | None = None) -> None:
        _check_prior_std("OnlineTaskLevel", prior_std)
        if slope_std is not None:
            _check_prior_std("OnlineTaskLevel", slope_std, "slope_std")
        self.prior_std = float(prior_std)
        self.prior_shift = {int(k): float(v) for k, v in (prior_shift or {}).items()}
        self.slope_std = None if slope_std is None else float(slope_std)
        self._read: dict[int, list[float]] = {}
        self._outcome: dict[int, list[float]] = {}
        self._shift: dict[int, float] = {}
        self._slope: dict[int, tuple[float, float]] = {}

    def shift(self, task: int) -> float:
        """The task's current logit offset."""
        return self._shift.get(int(task), self.prior_shift.get(int(task), 0.0))

    def slope(self, task: int) -> float:
        """The task's current slope (1 without ``slope_std`` or before any finished episode)."""
        return self._slope.get(int(task), (1.0, 0.0))[0]

    def pivot(self, task: int) -> float:
        """The logit the slope turns about: the mean read-out logit of the task's finished episodes
        (0 without ``slope_std`` or before any finished episode, where the slope is 1)."""
        return self._slope.get(int(task), (1.0, 0.0))[1]

    def apply(self, prob: np.ndarray, task: int) -> np.ndarray:
        """``prob`` (any shape, one task's) moved by the task's current offset (and slope)."""
        from scipy.special import expit

        return expit(_affine(_logits(prob), self.slope(task), self.pivot(task), self.shift(task)))

    def update(self, task: int, prob_at_read: float, success: float) -> None:
        """Adds a finished episode of ``task``: its P(success) at the read-out step and its outcome in {0, 1}."""
        if success not in (0, 1, True, False):
            raise ValueError(f"OnlineTaskLevel.update: success must be 0 or 1, got {success!r}")
        task = int(task)
        self._read.setdefault(task, []).append(float(_logits(prob_at_read)))
        self._outcome.setdefault(task, []).append(float(success))
        slope, pivot, self._shift[task] = _map_fit(np.array(self._read[task]), np.array(self._outcome[task]),
                                                   self.prior_shift.get(task, 0.0), self.prior_std, self.slope_std)
        self._slope[task] = (slope, pivot)


def _check_prior_std(fn: str, prior_std: float, name: str = "prior_std") -> None:
    if not (np.isfinite(prior_std) and prior_std > 0):
        raise ValueError(f"{fn}: {name} must be a finite number > 0, got {prior_std!r}")


def _affine(z: np.ndarray, slope: float, pivot: float, offset: float) -> np.ndarray:
    # slope 1 about 0 is exactly z + offset in floating point (1 * (z - 0) + 0 == z), so the
    # offset-only learner's outputs are bit for bit those of a plain shift
    return slope * (z - pivot) + pivot + offset


def _map_fit(z: np.ndarray, y: np.ndarray, centre: float, prior_std: float,
             slope_std: float | None) -> tuple[float, float, float]:
    """``(slope, pivot, offset)`` of the MAP map: :func:`_map_affine` with ``slope_std``, else
    :func:`_map_offset` with slope 1 about 0."""
    if slope_std is None:
        return 1.0, 0.0, _map_offset(z, y, centre, prior_std)
    return _map_affine(z, y, centre, prior_std, slope_std)


def _map_affine(z: np.ndarray, y: np.ndarray, centre: float, prior_std: float,
                slope_std: float) -> tuple[float, float, float]:
    """``(a, m, d)``: ``m = mean(z)`` and ``argmin_{a, d} sum_j -log Bernoulli(y_j; sigmoid(a (z_j - m) + m + d))
    + (d - centre)^2 / (2 prior_std^2) + (a - 1)^2 / (2 slope_std^2)``."""
    from scipy.special import expit

    pivot = float(z.mean())
    zc = z - pivot
    inv_var = np.array([1.0 / slope_std ** 2, 1.0 / prior_std ** 2])
    prior_centre = np.array([1.0, centre])

    def objective(theta: np.ndarray) -> float:
        logit = theta[0] * zc + pivot + theta[1]
        return float((np.logaddexp(0.0, logit) - y * logit).sum() + 0.5 * (inv_var * (theta - prior_centre) ** 2).sum())

    # strictly convex and smooth: Newton steps, halved until the objective falls, reach its minimiser
    theta = prior_centre.copy()
    value = objective(theta)
    for _ in range(100):
        p = expit(theta[0] * zc + pivot + theta[1])
        r, w = p - y, p * (1 - p)
        grad = np.array([(r * zc).sum(), r.sum()]) + inv_var * (theta - prior_centre)
        hess = np.array([[(w * zc * zc).sum(), (w * zc).sum()], [(w * zc).sum(), w.sum()]]) + np.diag(inv_var)
        step = np.linalg.solve(hess, grad)
        t = 1.0
        while t > 1e-12:
            trial = theta - t * step
            trial_value = objective(trial)
            if trial_value <= value:
                break
            t /= 2
        else:
            break
        theta, value = trial, trial_value
        if np.abs(t * step).max() < 1e-10:
            break
    return float(theta[0]), pivot, float(theta[1])


def _map_offset(z: np.ndarray, y: np.ndarray, centre: float, prior_std: float) -> float:
    """``argmin_d sum_j -log Bernoulli(y_j; sigmoid(z_j + d)) + (d - centre)^2 / (2 prior_std^2)``."""
    from scipy.optimize import brentq
    from scipy.special import expit

    var = prior_std ** 2

    def slope(d: float) -> float:
        return float((expit(z + d) - y).sum() + (d - centre) / var)

    # the sum lies in [-n, n], so the slope's root lies within centre +- n * var
    bound = len(z) * var + 1.0
    return float(brentq(slope, centre - bound, centre + bound, xtol=1e-12))


def _episode_arrays(fn: str, prob, task_id, read_index, success) -> tuple[np.ndarray, ...]:
    """The arrays as numpy, after checking ``prob`` is ``[B, T]`` and the others ``[B]``."""
    prob = np.asarray(prob, dtype=np.float64)
    task_id, read_index, success = np.asarray(task_id), np.asarray(read_index), np.asarray(success)
    if not (prob.ndim == 2 and task_id.shape == read_index.shape == success.shape == (prob.shape[0],)):
        raise ValueError(
            f"{fn}: expected prob [B, T] and task_id, read_index, success [B], got {prob.shape}, "
            f"{task_id.shape}, {read_index.shape}, {success.shape}"
        )
    return prob, task_id, read_index, success


def online_task_levels(
    prob: np.ndarray,
    task_id: np.ndarray,
    read_index: np.ndarray,
    success: np.ndarray,
    *,
    prior_std: float,
    prior_shift: Mapping[int, float] | None = None,
    slope_std: float | None = None,
) -> np.ndarray:
    """``[B, T]`` P(success), each episode moved by the :class:`OnlineTaskLevel` offset of the episodes before it.

    The rows are taken as played, in order: episode ``i`` of task ``k`` gets the offset fitted to
    the outcomes of task ``k``'s rows before ``i`` (read at their ``read_index``), never its own,
    so the result is what a monitor updated after every finished episode would have output. Every
    step of an episode gets the same offset (its within-episode order is kept).

    Args:
        prob: ``[B, T]`` P(success), rows in the order the episodes were played.
        task_id: ``[B]`` task ids.
        read_index: ``[B]`` the step each finished episode is read at for the update.
        success: ``[B]`` outcomes in {0, 1}.

    Keyword Args:
        prior_std, prior_shift, slope_std: as :class:`OnlineTaskLevel`.

    Examples:
        >>> prob = np.full((4, 2), 0.5)
        >>> out = online_task_levels(prob, np.zeros(4, dtype=int), np.zeros(4, dtype=int), np.ones(4), prior_std=1.0)
        >>> [round(float(v), 3) for v in out[:, 0]]   # the first at the prior, then rising with each success
        [0.5, 0.599, 0.663, 0.707]
    """
    prob, task_id, read_index, success = _episode_arrays("online_task_levels", prob, task_id, read_index, success)
    level = OnlineTaskLevel(prior_std=prior_std, prior_shift=prior_shift, slope_std=slope_std)
    out = np.empty_like(prob)
    for i in range(len(prob)):
        out[i] = level.apply(prob[i], task_id[i])
        level.update(task_id[i], prob[i, read_index[i]], success[i])
    return out


def cross_fitted_task_levels(
    prob: np.ndarray,
    task_id: np.ndarray,
    read_index: np.ndarray,
    success: np.ndarray,
    *,
    prior_std: float,
    prior_shift: Mapping[int, float] | None = None,
    folds: int = 5,
    seed: int = 0,
    slope_std: float | None = None,
) -> np.ndarray:
    """``[B, T]`` P(success), each episode moved by the offset fitted on its task's other folds.

    The level a small labelled calibration set of a task gives, measured on every episode: each
    task's episodes are cut into ``min(folds, n_k)`` folds (shuffled with ``seed``); an episode's
    offset is the :class:`OnlineTaskLevel` fit (same prior) of the outcomes of its task's other
    folds, never of its own fold. The folds are not stratified by outcome on purpose: stratified
    folds give every fold's fit part the task's own rate, a choice made from the held-out labels,
    so a constant predictor scored that way ties the task's rate where it should lose to it by
    about ``1 / n_fit + 1 / n_k`` of Brier skill. A task with one episode gets the prior centre.

    Args:
        prob: ``[B, T]`` P(success).
        task_id: ``[B]`` task ids.
        read_index: ``[B]`` the step each episode is read at for the fit.
        success: ``[B]`` outcomes in {0, 1}.

    Keyword Args:
        prior_std, prior_shift, slope_std: as :class:`OnlineTaskLevel` (with ``slope_std`` each
            fold's slope is fitted too).
        folds (int): folds per task, at least 2.
        seed (int): seeds each task's shuffle.

    Examples:
        >>> prob = np.full((10, 2), 0.5)
        >>> success = np.array([1, 1, 1, 1, 1, 1, 1, 1, 0, 0])
        >>> out = cross_fitted_task_levels(prob, np.zeros(10, dtype=int), np.zeros(10, dtype=int), success,
        ...                                prior_std=100.0, folds=10)
        >>> round(float(out[0, 0]), 3), round(float(out[-1, 0]), 3)   # 7/9 without a success, 8/9 without a failure
        (0.778, 0.889)
    """
    from scipy.special import expit
    from sklearn.model_selection import KFold

    prob, task_id, read_index, success = _episode_arrays("cross_fitted_task_levels", prob, task_id, read_index,
                                                         success)
    if not set(np.unique(success).tolist()) <= {0, 1}:
        raise ValueError(f"cross_fitted_task_levels: success must be 0 or 1, got values {sorted(set(success.tolist()))}")
    if int(folds) != folds or folds < 2:
        raise ValueError(f"cross_fitted_task_levels: folds must be an integer >= 2, got {folds!r}")
    _check_prior_std("cross_fitted_task_levels", prior_std)
    if slope_std is not None:
        _check_prior_std("cross_fitted_task_levels", slope_std, "slope_std")
    centres = {int(k): float(v) for k, v in (prior_shift or {}).items()}
    z = _logits(prob)
    read = z[np.arange(len(z)), read_index]
    offset = np.empty(len(z))
    slope, pivot = np.ones(len(z)), np.zeros(len(z))
    for k in np.unique(task_id):
        rows = np.flatnonzero(task_id == k)
        centre = centres.get(int(k), 0.0)
        if len(rows) < 2:
            offset[rows] = centre
            continue
        for fit, held in KFold(min(int(folds), len(rows)), shuffle=True, random_state=seed).split(rows):
            slope[rows[held]], pivot[rows[held]], offset[rows[held]] = _map_fit(
                read[rows[fit]], success[rows[fit]].astype(np.float64), centre, prior_std, slope_std)
    return expit(_affine(z, slope[:, None], pivot[:, None], offset[:, None]))
