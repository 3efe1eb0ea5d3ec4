"""Value-guided action search on MetaWorld: the simulator side of ``torchrl_tdqc.search``.

:class:`~torchrl_tdqc.search.ValueGuidedPolicy` reaches the simulator only through a
``lookahead(td, actions [M, A]) -> TensorDict [M]`` callable. Here that callable is the
exact save/step/restore :class:`envs.lookahead.Lookahead` of a TorchRL MetaWorld env;
this module only adapts its signature and builds the guided policies of the search
experiment.
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase

from envs.lookahead import Lookahead
from torchrl_tdqc.search import ValueGuidedPolicy

__all__ = ["MetaWorldLookahead", "value_guided_policy"]


class MetaWorldLookahead:
    """``lookahead(td, actions)`` for :class:`~torchrl_tdqc.search.ValueGuidedPolicy` on MetaWorld.

    Steps the unwrapped MetaWorld env once per candidate from its current state and
    restores it after each (bit for bit, see :mod:`envs.lookahead`), so the TorchRL env
    and its counters are untouched.

    Args:
        env: a TorchRL env from :func:`envs.factory.make_env` or
            :func:`envs.factory.make_schedule_env` (extra transforms such as a predictor's
            primer may be appended).

    Returns (when called): a TensorDict ``[M]`` with the entries the env would write under
    ``"next"`` for each candidate: ``"observation"`` ``[39]`` float32, ``"task_onehot"``,
    ``"reward"``, ``"success"``, ``"done"``, ``"step_count"``, ...

    Examples:
        >>> import torch
        >>> from envs.factory import make_env
        >>> env = make_env("reach-v3", 0, max_steps=20)
        >>> td = env.reset()
        >>> lookahead = MetaWorldLookahead(env)
        >>> nxt = lookahead(td, torch.zeros(3, 4))
        >>> nxt.batch_size, nxt["observation"].shape
        (torch.Size([3]), torch.Size([3, 39]))
    """

    def __init__(self, env: EnvBase) -> None:
        self._lookahead = Lookahead(env)

    def __call__(self, td: TensorDictBase, actions: torch.Tensor) -> TensorDictBase:
        return self._lookahead.batch(actions)


def value_guided_policy(
    env: EnvBase,
    policy: TensorDictModuleBase,
    predictor: TensorDictModuleBase | None = None,
    **kwargs,
) -> ValueGuidedPolicy:
    """A :class:`~torchrl_tdqc.search.ValueGuidedPolicy` looking ahead in ``env``.

    Keyword arguments go to :class:`~torchrl_tdqc.search.ValueGuidedPolicy`
    (``num_candidates``, ``temperature``, ``threshold``, ``selection``, ``generator``).
    A recurrent predictor needs its primer on ``env``
    (``env.append_transform(predictor.make_tensordict_primer())``).
    """
    return ValueGuidedPolicy(policy=policy, predictor=predictor, lookahead=MetaWorldLookahead(env), **kwargs)
