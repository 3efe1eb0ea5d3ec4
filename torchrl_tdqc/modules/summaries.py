"""Running summaries of per-step signals over an episode so far: inputs that mean the same on every task."""
from __future__ import annotations

import math
from typing import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

__all__ = ["RunningSummaries", "action_statistics", "running_summaries"]


def action_statistics(action: torch.Tensor, previous: torch.Tensor | None = None) -> torch.Tensor:
    """``[..., 2]``: the action's mean absolute value and its mean absolute change from ``previous``.

    ``action`` is ``[B, T, A]`` episodes (the change from the step before, 0 at step 0) or, with
    ``previous`` (the action of the step before, the same action at an episode's first step),
    one step ``[*batch, A]``.

    Examples:
        >>> action_statistics(torch.tensor([[[1.0, -1.0], [0.0, 1.0]]]))[0].tolist()
        [[1.0, 0.0], [0.5, 1.5]]
    """
    action = action.to(torch.float32)
    if previous is None:
        change = torch.zeros_like(action)
        change[:, 1:] = (action[:, 1:] - action[:, :-1]).abs()
    else:
        change = (action - previous.to(torch.float32)).abs()
    return torch.stack([action.abs().mean(-1), change.mean(-1)], dim=-1)


def _check_window_and_budget(window: int, budget: int, where: str) -> None:
    if isinstance(window, bool) or not isinstance(window, int) or window < 1:
        raise ValueError(f"{where}: window={window!r}; expected an int >= 1")
    if isinstance(budget, bool) or not isinstance(budget, int) or budget < 1:
        raise ValueError(f"{where}: budget={budget!r}; expected an int >= 1")


def _time_features(t: torch.Tensor, budget: int) -> torch.Tensor:
    """``[..., 2]`` from float64 steps ``t`` ``[..., 1]``: ``log(1 + t) / log(1 + budget)`` and ``t / budget``."""
    return torch.cat([torch.log1p(t) / math.log1p(budget), t / budget], dim=-1)


def running_summaries(
    signals: Sequence[torch.Tensor],
    step_count: torch.Tensor,
    *,
    window: int = 10,
    budget: int = 500,
) -> torch.Tensor:
    """Per step ``t`` of ``[B, T]`` episodes (each row one episode from its step 0): every signal's
    mean over steps ``0..t`` and over the last ``window`` steps, then the elapsed time as
    ``log(1 + t) / log(1 + budget)`` and ``t / budget``.

    A recurrent predictor on the raw signals can learn which task it is on (the token distribution of
    a task is its own), which does not carry to a task it never saw; these summaries keep only how
    sure the policy is, how much it moves and how long it has run, the same quantities on every task.
    Step ``t`` reads steps ``<= t`` only, so the summaries at a step are what a monitor knows there.

    Args:
        signals: ``[B, T, F_i]`` per-step signals (float), e.g. the per-dimension token entropy.
        step_count: ``[B, T]`` the step within the episode, ``0, 1, ...`` (padding after the end is
            ignored: each step's summaries read earlier steps only).

    Keyword Args:
        window: the trailing mean's length in steps.
        budget: the step budget the elapsed time is a fraction of.

    Returns:
        ``[B, T, 2 * sum_i F_i + 2]``: the running means, the trailing means, then the two time features.

    Examples:
        >>> x = torch.tensor([[[1.0], [3.0], [5.0], [7.0]]])
        >>> out = running_summaries([x], torch.arange(4)[None], window=2, budget=3)
        >>> out[0, :, 0].tolist(), out[0, :, 1].tolist(), [round(t, 4) for t in out[0, :, 3].tolist()]
        ([1.0, 2.0, 3.0, 4.0], [1.0, 2.0, 4.0, 6.0], [0.0, 0.3333, 0.6667, 1.0])
    """
    if not signals:
        raise ValueError("running_summaries: no signals; expected at least one [B, T, F] tensor")
    _check_window_and_budget(window, budget, "running_summaries")
    shapes = {tuple(x.shape[:2]) for x in signals} | {tuple(step_count.shape)}
    if len(shapes) != 1 or step_count.dim() != 2 or any(x.dim() != 3 for x in signals):
        raise ValueError(f"running_summaries: signals {[tuple(x.shape) for x in signals]} and step_count "
                         f"{tuple(step_count.shape)}; expected [B, T, F] signals over the step_count's [B, T]")
    per_step = torch.cat([x.to(torch.float64) for x in signals], dim=-1)
    # float64 sums: a difference of running sums over 500 steps keeps the trailing means exact enough
    total = per_step.cumsum(dim=1)
    steps = torch.arange(1, per_step.shape[1] + 1, dtype=torch.float64).view(1, -1, 1)
    running = total / steps
    lagged = torch.zeros_like(total)
    if per_step.shape[1] > window:
        lagged[:, window:] = total[:, :-window]
    trailing = (total - lagged) / steps.clamp(max=window)
    time = _time_features(step_count.to(torch.float64).unsqueeze(-1), budget)
    return torch.cat([running, trailing, time], dim=-1).to(torch.float32)


class RunningSummaries(TensorDictModuleBase):
    """Writes :func:`running_summaries` of the policy's signals one step at a time, as a monitor reads them.

    The online twin of a summary method's input (``torchrl_tdqc.experiment.methods.SummaryInputsSpec``):
    at each step it adds the step's signals (each flattened, then the :func:`action_statistics` of
    ``action_key`` if given) to a running sum and a buffer of the last ``window`` steps, carried
    between steps as ``("next", state)`` entries, so it goes after the policy (e.g. as
    ``EarlyStoppingMonitor(signals=...)``) in an env with ``InitTracker``, ``StepCounter`` and
    :meth:`make_tensordict_primer` (the monitor's own primer includes it).

    Args:
        in_keys: the per-step signals, in the order the predictor was trained on.
        sizes: each signal's number of values per step (``"token_entropy"`` ``[D]``: ``D``).
        out_key: the summaries' key, ``[*batch, 2 * F + 2]``.

    Keyword Args:
        action_key: the action whose statistics follow the signals (``None``: none).
        action_size: its number of values per step (needed with ``action_key``).
        window: the trailing mean's length in steps.
        budget: the step budget the elapsed time is a fraction of.
        step_count_key, is_init_key: the env's ``StepCounter`` and ``InitTracker`` entries.
        state_key: the prefix of the carried state's entries.

    Examples:
        >>> from tensordict import TensorDict
        >>> summaries = RunningSummaries(["x"], [1], "s", window=2, budget=3)
        >>> td = TensorDict({"x": torch.tensor([1.0]), "step_count": torch.tensor([0]),
        ...                  "is_init": torch.tensor([True])}, [])
        >>> summaries(td)["s"].tolist()
        [1.0, 1.0, 0.0, 0.0]
    """

    def __init__(
        self,
        in_keys: Sequence[NestedKey],
        sizes: Sequence[int],
        out_key: NestedKey,
        *,
        action_key: NestedKey | None = None,
        action_size: int | None = None,
        window: int = 10,
        budget: int = 500,
        step_count_key: NestedKey = "step_count",
        is_init_key: NestedKey = "is_init",
        state_key: str = "running_summaries",
    ) -> None:
        super().__init__()
        if not in_keys or len(in_keys) != len(sizes) or any(
            isinstance(n, bool) or not isinstance(n, int) or n < 1 for n in sizes
        ):
            raise ValueError(f"RunningSummaries: in_keys={list(in_keys)}, sizes={list(sizes)}; expected at least one "
                             "signal and one size >= 1 per signal")
        if (action_key is None) != (action_size is None):
            raise ValueError(f"RunningSummaries: action_key={action_key!r}, action_size={action_size!r}; give both "
                             "or neither")
        _check_window_and_budget(window, budget, "RunningSummaries")
        self.signal_keys, self.sizes = list(in_keys), [int(n) for n in sizes]
        self.action_key, self.action_size = action_key, action_size
        self.window, self.budget = int(window), int(budget)
        self.step_count_key, self.is_init_key = step_count_key, is_init_key
        self.num_features = sum(self.sizes) + (2 if action_key is not None else 0)
        self.state_keys = {name: (state_key, name) for name in ("sum", "recent", "previous_action")}
        if action_key is None:
            del self.state_keys["previous_action"]
        state = list(self.state_keys.values())
        # every step needs these; the state only past an episode's first step
        self._step_keys = self.signal_keys + ([action_key] if action_key is not None else []) + [
            step_count_key, is_init_key]
        self.in_keys = self._step_keys + state
        self.out_keys = [out_key] + [("next", *key) for key in state]

    def make_tensordict_primer(self):
        """The env transform that creates the carried state's entries (zeros) at reset."""
        from torchrl.data import Composite, Unbounded
        from torchrl.envs import TensorDictPrimer

        specs = {self.state_keys["sum"]: Unbounded(shape=(self.num_features,), dtype=torch.float64),
                 self.state_keys["recent"]: Unbounded(shape=(self.window, self.num_features), dtype=torch.float64)}
        if self.action_key is not None:
            specs[self.state_keys["previous_action"]] = Unbounded(shape=(self.action_size,))
        return TensorDictPrimer(Composite(specs), expand_specs=True)

    def _state(self, tensordict: TensorDictBase, name: str, like: torch.Tensor) -> torch.Tensor:
        """The carried entry ``name``, or zeros of ``like``'s shape and dtype at an episode's first step
        (the only step it may be missing)."""
        value = tensordict.get(self.state_keys[name], None)
        return torch.zeros_like(like) if value is None else value

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        missing = [key for key in self._step_keys if tensordict.get(key, None) is None]
        if not missing:
            step = tensordict.get(self.step_count_key)
            batch = step.shape[:-1] if step.shape[-1:] == (1,) else step.shape
            is_init = tensordict.get(self.is_init_key).reshape(*batch, 1)
            # an episode's first step needs no state; a later one without it would restart the sums
            if not bool(is_init.all()):
                missing = [key for key in self.state_keys.values() if tensordict.get(key, None) is None]
        if missing:
            raise KeyError(f"RunningSummaries: the tensordict lacks {missing} (put it after the policy, in an env with "
                           "InitTracker, StepCounter and this module's make_tensordict_primer())")
        parts = [tensordict.get(k).reshape(*batch, -1).to(torch.float32) for k in self.signal_keys]
        if self.action_key is not None:
            action = tensordict.get(self.action_key).reshape(*batch, -1)
            previous = self._state(tensordict, "previous_action", action).to(action.dtype)
            previous = torch.where(is_init, action, previous)
            parts.append(action_statistics(action, previous))
        per_step = torch.cat(parts, dim=-1).to(torch.float64)
        if per_step.shape[-1] != self.num_features:
            raise ValueError(f"RunningSummaries: the signals give {per_step.shape[-1]} values a step, the sizes "
                             f"{self.sizes} (and the action's 2) {self.num_features}")
        buffer_shape = per_step.unsqueeze(-2).expand(*batch, self.window, self.num_features)
        total = torch.where(is_init, 0.0, self._state(tensordict, "sum", per_step)) + per_step
        recent = torch.where(is_init.unsqueeze(-1), 0.0, self._state(tensordict, "recent", buffer_shape))
        recent = torch.cat([recent[..., 1:, :], per_step.unsqueeze(-2)], dim=-2)
        t = step.reshape(*batch, 1).to(torch.float64)
        summaries = torch.cat([total / (t + 1), recent.sum(-2) / (t + 1).clamp(max=self.window),
                               _time_features(t, self.budget)], dim=-1)
        tensordict.set(self.out_keys[0], summaries.to(torch.float32))
        tensordict.set(("next", *self.state_keys["sum"]), total)
        tensordict.set(("next", *self.state_keys["recent"]), recent)
        if self.action_key is not None:
            tensordict.set(("next", *self.state_keys["previous_action"]), action.to(torch.float32))
        return tensordict
