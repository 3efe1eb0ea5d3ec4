"""Learned monitors on MetaWorld's task progress: RNN-TDQC and RNN-BCE reading distances, not the raw state.

The transfer study found that a GRU on the raw 39-dim observation (``RNN-TDQC-state``) ranks a
seen task's episodes well but not a new task's: the raw numbers carry each task's geometry (where
its object and goal lie). These methods read what the state says the same way on every task
(:func:`task_progress`): the object's distance to the goal, the hand's to the object and to the
goal, how much closer the object came since the episode began and how far it moved, all computed
causally (step ``t`` reads steps ``0`` and ``t``), offline from a dataset's observations and online
by the :class:`TaskProgress` transform. Importing this module registers them
(:func:`torchrl_tdqc.experiment.methods.register_methods`): ``methods=[RNN-TDQC-progress, RNN-BCE-progress]``.
"""
from __future__ import annotations

import dataclasses

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform

from torchrl_tdqc.experiment.methods import DerivedInputSpec, register_methods
from torchrl_tdqc.modules import join_signals

__all__ = ["PROGRESS_KEY", "PROGRESS_TOKENS_KEY", "PROGRESS_FEATURES", "task_progress", "progress_from_start",
           "progress_distances", "TaskProgress",
           "with_task_progress", "TaskProgressSpec", "PROGRESS_METHODS"]

#: The derived per-step key the progress methods' networks read.
PROGRESS_KEY = "task_progress"
#: The progress features and the policy's token probabilities, side by side (the ``-tokens`` methods).
PROGRESS_TOKENS_KEY = "task_progress_tokens"
#: Its features, in order (each in decimetres).
PROGRESS_FEATURES = ("object_goal_distance", "hand_object_distance", "hand_goal_distance",
                     "object_progress", "object_travel")
# MetaWorld's distances are a few centimetres to half a metre: in decimetres the GRU's inputs are
# O(1), as the token probabilities the black-box predictors read are
_SCALE = 10.0
# MetaWorld v3's 39-dim observation: hand xyz, gripper, object xyz and quaternion, a second
# object's, the previous frame (18:36) and the goal xyz
_HAND, _OBJECT, _GOAL = slice(0, 3), slice(4, 7), slice(36, 39)


def task_progress(observation: torch.Tensor) -> torch.Tensor:
    """``[..., T, 39]`` MetaWorld observations (step 0 first) to ``[..., T, 5]`` progress features.

    Step ``t``'s features read steps ``0`` and ``t`` only (:data:`PROGRESS_FEATURES`, in decimetres).

    Examples:
        >>> obs = torch.zeros(1, 2, 39)
        >>> obs[0, :, 36:39] = torch.tensor([0.3, 0.0, 0.0])   # the goal
        >>> obs[0, 1, 4:7] = torch.tensor([0.1, 0.0, 0.0])     # the object moves 10 cm towards it
        >>> [round(v, 4) for v in task_progress(obs)[0, 1].tolist()]
        [2.0, 1.0, 3.0, 1.0, 1.0]
    """
    if observation.shape[-1] != 39 or observation.dim() < 2:
        raise ValueError(f"task_progress: expected [..., T, 39] MetaWorld observations, got {tuple(observation.shape)}")
    return progress_from_start(observation, observation[..., :1, :])


def progress_from_start(observation: torch.Tensor, start: torch.Tensor) -> torch.Tensor:
    """:data:`PROGRESS_FEATURES` of ``observation`` ``[..., 39]`` given its episode's first observation
    ``start`` (broadcast against it): what :class:`TaskProgress` computes at each step."""
    return progress_distances(observation, start) * _SCALE


def progress_distances(observation: torch.Tensor, start: torch.Tensor) -> torch.Tensor:
    """:data:`PROGRESS_FEATURES` in metres (the transfer study's state signals read them at the
    window's end, :mod:`envs.signals`)."""
    obs, start = observation.float(), start.float()
    hand, obj, goal = obs[..., _HAND], obs[..., _OBJECT], obs[..., _GOAL]
    object_goal = torch.linalg.vector_norm(obj - goal, dim=-1)
    start_object_goal = torch.linalg.vector_norm(start[..., _OBJECT] - start[..., _GOAL], dim=-1)
    features = (
        object_goal,
        torch.linalg.vector_norm(hand - obj, dim=-1),
        torch.linalg.vector_norm(hand - goal, dim=-1),
        start_object_goal - object_goal,
        torch.linalg.vector_norm(obj - start[..., _OBJECT], dim=-1),
    )
    return torch.stack(features, dim=-1)


class TaskProgress(Transform):
    """A TorchRL transform that writes :data:`PROGRESS_KEY` ``[..., 5]`` at every reset and step.

    What the progress monitors read online: the features of :func:`task_progress`, from the
    current observation and the episode's first one, which it keeps at ``start_key`` (set at
    reset, carried through the steps; a partial reset of a batched env renews only the envs it
    resets).

    Examples:
        >>> from envs.factory import make_env
        >>> env = make_env("reach-v3", 3, max_steps=20).append_transform(TaskProgress())
        >>> td = env.rollout(4)
        >>> td[PROGRESS_KEY].shape, bool((td[PROGRESS_KEY][0, 3:] == 0).all())
        (torch.Size([4, 5]), True)
    """

    def __init__(self, *, in_key: NestedKey = "observation", out_key: NestedKey = PROGRESS_KEY,
                 start_key: NestedKey = "observation_start") -> None:
        super().__init__(in_keys=[in_key], out_keys=[out_key, start_key])

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        in_key, (out_key, start_key) = self.in_keys[0], self.out_keys
        # every env in tensordict_reset starts here; on a partial reset TorchRL's reset then keeps
        # the other envs' entries (their start included) from the tensordict it was given
        obs = tensordict_reset.get(in_key)
        tensordict_reset.set(start_key, obs.clone())
        tensordict_reset.set(out_key, progress_from_start(obs, obs))
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        in_key, (out_key, start_key) = self.in_keys[0], self.out_keys
        start = tensordict.get(start_key, None)
        if start is None:
            raise ValueError(f"TaskProgress: {start_key!r} missing from the step's input; it is written at "
                             "reset: reset the env through the transform first")
        next_tensordict.set(start_key, start)
        next_tensordict.set(out_key, progress_from_start(next_tensordict.get(in_key), start))
        return next_tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        in_spec = observation_spec[self.in_keys[0]]
        if in_spec.shape[-1:] != torch.Size([39]):
            raise ValueError(f"TaskProgress: {self.in_keys[0]!r} has shape {tuple(in_spec.shape)}; expected "
                             "MetaWorld's [..., 39] observation")
        out_key, start_key = self.out_keys
        observation_spec[start_key] = in_spec.clone()
        observation_spec[out_key] = Unbounded(shape=(*in_spec.shape[:-1], len(PROGRESS_FEATURES)),
                                              dtype=torch.float32, device=in_spec.device)
        return observation_spec


def with_task_progress(padded: TensorDictBase, *, tokens_key: str | None = None) -> TensorDictBase:
    """A shallow copy of ``[B, T]`` episodes with :data:`PROGRESS_KEY` added from ``"observation"``.

    With ``tokens_key`` (e.g. ``"token_probs"``, ``[B, T, *shape]``), :data:`PROGRESS_TOKENS_KEY`
    too: the progress features followed by that signal, flattened, ``[B, T, 5 + prod(shape)]``.
    """
    needed = ["observation"] + ([tokens_key] if tokens_key else [])
    missing = [k for k in needed if k not in padded.keys()]
    if missing:
        raise ValueError(f"the task-progress methods read {needed} ('observation': MetaWorld's 39-dim state); the "
                         f"episodes lack {missing} and have {sorted(map(str, padded.keys()))}")
    out = padded.copy()
    progress = task_progress(padded.get("observation"))
    out.set(PROGRESS_KEY, progress)
    if tokens_key:
        tokens = padded.get(tokens_key)
        out.set(PROGRESS_TOKENS_KEY, join_signals([progress, tokens], [1, tokens.dim() - 2]))
    return out


@dataclasses.dataclass(frozen=True)
class TaskProgressSpec(DerivedInputSpec):
    """A learned method whose network reads :data:`PROGRESS_KEY`, derived from the loaded ``"observation"``
    (with ``tokens_key``: :data:`PROGRESS_TOKENS_KEY`, the features and that recorded signal side by side)."""

    tokens_key: str | None = None

    @property
    def source_keys(self) -> tuple[str, ...]:
        return ("observation",) + ((self.tokens_key,) if self.tokens_key else ())

    def derive(self, padded: TensorDictBase) -> TensorDictBase:
        return with_task_progress(padded, tokens_key=self.tokens_key)


_GROUP = "Learned predictors (task progress in the state)"


def _progress(name: str, display: str, **kwargs) -> TaskProgressSpec:
    kwargs.setdefault("in_key", PROGRESS_KEY)
    return TaskProgressSpec(name=name, display=display, family="learned", group=_GROUP, predictor="gru",
                            loss="tdqc", **kwargs)


#: RNN-BCE and RNN-TDQC on the progress features (opt-in by name, as the raw-state pair).
PROGRESS_METHODS: tuple[TaskProgressSpec, ...] = (
    _progress("RNN-BCE-progress", "RNN-BCE on task progress", estimator="td1", loss_function="bce"),
    _progress("RNN-TDQC-progress", "RNN-TDQC on task progress (Ours)", estimator="td0", loss_function="l2",
              twin="RNN-BCE-progress"),
    # both inputs: does the policy's uncertainty add to the state's progress on a new task?
    _progress("RNN-BCE-progress-tokens", "RNN-BCE on task progress and tokens", in_key=PROGRESS_TOKENS_KEY,
              tokens_key="token_probs", estimator="td1", loss_function="bce"),
    _progress("RNN-TDQC-progress-tokens", "RNN-TDQC on task progress and tokens (Ours)", in_key=PROGRESS_TOKENS_KEY,
              tokens_key="token_probs", estimator="td0", loss_function="l2", twin="RNN-BCE-progress-tokens"),
)

register_methods(*PROGRESS_METHODS)
