"""The validation metrics that select hyperparameters and early-stop a predictor, with their direction.

A metric's direction (the Brier: lower is better; a ROC-AUC: higher) lives here and only here:
early stopping minimises :meth:`Metric.loss`, the tuning grid keeps :meth:`Metric.best`, the
paired test over seeds counts :meth:`Metric.better` and asks scipy for :attr:`Metric.alternative`.
Configs name a metric by :attr:`Metric.name` (``train.select_by: brier``), resolved once by
:func:`resolve_metric`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Iterable, Literal, Mapping

__all__ = ["Metric", "SELECTION_METRICS", "resolve_metric"]


@dataclass(frozen=True, kw_only=True)
class Metric:
    """A scalar validation metric of one split, and which way is better.

    Attributes:
        name: the name configs use (``train.select_by``, :attr:`~torchrl_tdqc.experiment.methods.Method.select_by`).
        key: the key of a split's metrics (:func:`~torchrl_tdqc.experiment.evaluation.split_metrics`) it reads;
            :class:`~torchrl_tdqc.experiment.evaluation.SelectionScore` computes that one number alone.
        higher_is_better: the direction.
        needs_probability: whether it reads P(success) (a method without one cannot be judged by it).

    Examples:
        >>> brier, auc = SELECTION_METRICS["brier"], SELECTION_METRICS["roc_auc"]
        >>> brier.key, brier.of({"brier_stop": 0.2, "roc_auc": 0.75}), brier.loss(0.2), auc.loss(0.75)
        ('brier_stop', 0.2, 0.2, -0.75)
        >>> auc.better(0.8, 0.7), brier.better(0.8, 0.7), auc.better(float("nan"), 0.7)
        (True, False, False)
        >>> auc.best([0.6, float("nan"), 0.9, 0.9]), brier.best([float("nan")])
        (2, None)
    """

    name: str
    key: str
    higher_is_better: bool
    needs_probability: bool = False

    @property
    def sign(self) -> float:
        """``1.0`` (lower is better) or ``-1.0``: ``sign * value`` is smaller for a better value."""
        return -1.0 if self.higher_is_better else 1.0

    @property
    def alternative(self) -> Literal["less", "greater"]:
        """scipy's one-sided ``alternative`` for "the first sample is better than the second"."""
        return "greater" if self.higher_is_better else "less"

    def of(self, split: Mapping[str, Any]) -> Any:
        """This metric's value in a split's metrics (``JobResult.splits[name]``)."""
        return split[self.key]

    def loss(self, value: float) -> float:
        """``value`` as a number to minimise (``sign * value``: exact, so a loss keeps every bit)."""
        return self.sign * value

    def from_loss(self, loss: float) -> float:
        """The metric's value back from :meth:`loss` (the sign is its own inverse)."""
        return self.sign * loss

    def better(self, a: float, b: float) -> bool:
        """Whether ``a`` is strictly better than ``b`` (``False`` if either is NaN)."""
        return self.loss(a) < self.loss(b)

    def best(self, values: Iterable[float]) -> int | None:
        """The index of the best value (the first of equals; NaN never wins); ``None`` if every value is NaN."""
        index, best = None, math.inf
        for i, value in enumerate(values):
            loss = self.loss(value)
            if not math.isnan(loss) and loss < best:
                index, best = i, loss
        return index


#: The metrics early stopping and the tuning grid can select on, by :attr:`Metric.name`.
SELECTION_METRICS: dict[str, Metric] = {
    m.name: m
    for m in (
        # the Brier at each task's minimum length (the tables' "stop time")
        Metric(name="brier", key="brier_stop", higher_is_better=False, needs_probability=True),
        # the pooled ROC-AUC of the max failure score before the stop time
        Metric(name="roc_auc", key="roc_auc", higher_is_better=True),
        # its mean over the tasks with both outcomes
        Metric(name="roc_auc_task_mean", key="roc_auc_task_mean", higher_is_better=True),
    )
}


def resolve_metric(metric: Metric | str, *, where: str = "metric", expected: str = "") -> Metric:
    """The :class:`Metric` named ``metric`` (a :class:`Metric` is returned as it is).

    Args:
        metric: a name of :data:`SELECTION_METRICS`, or a metric.

    Keyword Args:
        where: what the error names (``"train.select_by"``).
        expected: what else is accepted there, put before the names in the error.

    Raises:
        ValueError: ``<where>=<metric>; expected <expected>one of (...)``.

    Examples:
        >>> resolve_metric("roc_auc").higher_is_better
        True
        >>> resolve_metric("ece", where="train.select_by")
        Traceback (most recent call last):
        ...
        ValueError: train.select_by='ece'; expected one of ('brier', 'roc_auc', 'roc_auc_task_mean')
    """
    if isinstance(metric, Metric):
        return metric
    if not isinstance(metric, str) or metric not in SELECTION_METRICS:
        raise ValueError(f"{where}={metric!r}; expected {expected}one of {tuple(SELECTION_METRICS)}")
    return SELECTION_METRICS[metric]
