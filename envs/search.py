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
    and its counters are untouched. A deeper lookahead advances the M candidates in
    lockstep, with one batched policy forward per depth step
    (:meth:`envs.lookahead.Lookahead.deep_batch`).

    Args:
        env: a TorchRL env from :func:`envs.factory.make_env` or
            :func:`envs.factory.make_schedule_env` (extra transforms such as a predictor's
            primer may be appended).
        policy: the token policy playing the greedy steps of a deeper lookahead.
        depth: lookahead depth H: each candidate, then ``H - 1`` greedy steps. Default 1.

    Returns (when called): a TensorDict ``[M]`` (``[M, H]`` when ``depth = H > 1``) with the
    entries the env would write under ``"next"`` for each candidate (and step):
    ``"observation"`` ``[39]`` float32, ``"task_onehot"``, ``"reward"``, ``"success"``,
    ``"done"``, ``"step_count"``, ...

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

    def __init__(self, env: EnvBase, *, policy: TensorDictModuleBase | None = None, depth: int = 1) -> None:
        if isinstance(depth, bool) or not isinstance(depth, int) or depth < 1:
            raise ValueError(f"MetaWorldLookahead: depth={depth!r}; expected an int >= 1")
        if depth > 1 and policy is None:
            raise ValueError(f"MetaWorldLookahead: depth={depth} needs the policy that plays the greedy steps")
        self._lookahead = Lookahead(env)
        self.policy = policy
        self.depth = depth

    def __call__(self, td: TensorDictBase, actions: torch.Tensor) -> TensorDictBase:
        return self._lookahead.batch(actions, policy=self.policy, depth=self.depth)


def value_guided_policy(
    env: EnvBase,
    policy: TensorDictModuleBase,
    predictor: TensorDictModuleBase | None = None,
    *,
    depth: int = 1,
    **kwargs,
) -> ValueGuidedPolicy:
    """A :class:`~torchrl_tdqc.search.ValueGuidedPolicy` looking ahead ``depth`` steps in ``env``.

    Keyword arguments go to :class:`~torchrl_tdqc.search.ValueGuidedPolicy`
    (``num_candidates``, ``temperature``, ``threshold``, ``selection``, ``include_greedy``,
    ``dedupe``, ``margin``, ``search_until_step``, ``search_every``, ``generator``).
    A recurrent predictor needs its primer on ``env``
    (``env.append_transform(predictor.make_tensordict_primer())``).
    """
    lookahead = MetaWorldLookahead(env, policy=policy, depth=depth)
    return ValueGuidedPolicy(policy=policy, predictor=predictor, lookahead=lookahead, **kwargs)
