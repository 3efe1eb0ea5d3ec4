"""A success predictor's output moved to each task's level, as a TensorDict module."""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from torchrl_tdqc.task_level import OnlineTaskLevel

__all__ = ["TaskLevelShift"]

_EPS = 1e-6


class TaskLevelShift(TensorDictModuleBase):
    """Moves ``"state_value"`` = P(success) by each task's current logit offset.

    Put it after a success predictor (in a ``TensorDictSequential``, or as the ``predictor`` of an
    :class:`~torchrl_tdqc.conformal.EarlyStoppingMonitor`) to give the predictor's reading of the
    episode the level of the task being played: ``P' = sigmoid(logit(P) + d_task)``, with
    ``d_task`` read from ``level`` at every call (with a ``slope_std`` level, ``P' = sigmoid(a_task
    (logit(P) - m_task) + m_task + d_task)``, its slope and pivot too). With an
    :class:`~torchrl_tdqc.task_level.OnlineTaskLevel`, call ``level.update(task, p, success)`` when
    an episode ends (``p`` the *unshifted* P(success) at its read-out step): the next episodes of
    that task get the level the outcomes so far say. The map is monotone within a task, so the
    order of a task's episodes at a step is the predictor's own.

    Keyword Args:
        level (OnlineTaskLevel): the per-task offsets.
        task_key (NestedKey): the task id, ``[...]`` or ``[..., 1]`` integers. Defaults to ``"task_id"``.
        in_key (NestedKey): P(success) ``[..., 1]``. Defaults to ``"state_value"``.
        out_key (NestedKey): Defaults to ``in_key`` (overwritten in place).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_tdqc.task_level import OnlineTaskLevel
        >>> level = OnlineTaskLevel(prior_std=1.0, prior_shift={1: 2.0})
        >>> shift = TaskLevelShift(level=level, out_key="shifted")
        >>> td = TensorDict({"state_value": torch.full((3, 1), 0.5), "task_id": torch.tensor([0, 1, 1])}, [3])
        >>> [round(v, 4) for v in shift(td)["shifted"].squeeze(-1).tolist()]   # task 1 sits 2 logits up
        [0.5, 0.8808, 0.8808]
        >>> level.update(0, 0.5, 1)                                        # an episode of task 0 succeeded
        >>> round(shift(td)["shifted"][0].item(), 4)
        0.5989
    """

    def __init__(
        self,
        *,
        level: OnlineTaskLevel,
        task_key: NestedKey = "task_id",
        in_key: NestedKey = "state_value",
        out_key: NestedKey | None = None,
    ) -> None:
        super().__init__()
        self.level = level
        self.task_key, self.in_key = task_key, in_key
        self.in_keys = [in_key, task_key]
        self.out_keys = [in_key if out_key is None else out_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        missing = [k for k in self.in_keys if k not in tensordict.keys(include_nested=True)]
        if missing:
            raise KeyError(f"TaskLevelShift: keys {missing} not in the input")
        prob = tensordict.get(self.in_key)
        task = tensordict.get(self.task_key)
        if task.is_floating_point():
            raise TypeError(f"TaskLevelShift: {self.task_key!r} must hold integer task ids, got {task.dtype}")
        task = task.reshape(prob.shape[:-1]) if task.numel() == prob.shape[:-1].numel() else task
        if task.shape != prob.shape[:-1]:
            raise ValueError(
                f"TaskLevelShift: {self.task_key!r} of shape {tuple(task.shape)} does not match "
                f"{self.in_key!r} of shape {tuple(prob.shape)} (expected [...] against [..., 1])"
            )
        offset = torch.zeros(task.shape, dtype=torch.float64, device=prob.device)
        slope, pivot = torch.ones_like(offset), torch.zeros_like(offset)
        for k in torch.unique(task).tolist():
            offset[task == k] = self.level.shift(int(k))
            slope[task == k], pivot[task == k] = self.level.slope(int(k)), self.level.pivot(int(k))
        # the level's own map (task_level._affine): with slope 1 about 0, exactly logit(P) + d_task
        logits = torch.logit(prob.double().clamp(_EPS, 1 - _EPS))
        logits = slope.unsqueeze(-1) * (logits - pivot.unsqueeze(-1)) + pivot.unsqueeze(-1) + offset.unsqueeze(-1)
        tensordict.set(self.out_keys[0], torch.sigmoid(logits).to(prob.dtype))
        return tensordict
