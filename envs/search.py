"""Value-guided action search on MetaWorld: the simulator side of ``torchrl_tdqc.search``.

:class:`~torchrl_tdqc.search.ValueGuidedPolicy` reaches the simulator only through a
``lookahead(td, actions [M, A]) -> TensorDict [M]`` callable. Here that callable is the
exact save/step/restore :class:`envs.lookahead.Lookahead` of a TorchRL MetaWorld env;
this module only adapts its signature and builds the guided policies of the search
experiment.
"""
from __future__ import annotations

import hashlib
import pickle
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase

from envs.lookahead import Lookahead, save_state
from torchrl_tdqc.search import ValueGuidedPolicy

__all__ = ["LookaheadCache", "MetaWorldLookahead", "value_guided_policy"]


class LookaheadCache:
    """Exact lookahead results shared by the searches of one experiment block.

    Every method of the search experiment replays the same variations with the same
    candidate stream, so two methods that have not yet left each other's path reach the
    same simulator state and look ahead from it with the same candidates: the same
    deterministic physics and greedy continuation give the same entries. The cache keys a
    result by everything it depends on (the playing policy, the depth, the episode being
    played, MuJoCo's integration state and MetaWorld's step attributes, the candidate
    actions, bit for bit) and hands back a copy, so a hit returns exactly what simulating
    again would. The extra simulator steps a method is charged are unchanged: the cache
    saves the experiment's time, not the method's cost.

    Attributes:
        hits, misses (int): lookups answered from the cache, and simulated.
    """

    def __init__(self) -> None:
        self._results: dict[bytes, TensorDictBase] = {}
        self.hits = 0
        self.misses = 0

    def key(self, lookahead: Lookahead, policy: Any, depth: int, actions: torch.Tensor) -> bytes:
        schedule = lookahead.schedule
        state = save_state(schedule.current.unwrapped)
        digest = hashlib.blake2b(digest_size=32)
        for part in (id(policy), depth, schedule.current_task, schedule.current_index, schedule._spec.variation_seed,
                     lookahead.max_steps):
            digest.update(repr(part).encode())
        digest.update(state.physics.tobytes())
        digest.update(pickle.dumps(sorted(state.attributes.items(), key=lambda kv: kv[0]), protocol=4))
        actions = torch.as_tensor(actions).contiguous()
        digest.update(repr((actions.dtype, tuple(actions.shape))).encode())
        digest.update(actions.numpy().tobytes())
        return digest.digest()

    def get(self, key: bytes) -> TensorDictBase | None:
        result = self._results.get(key)
        if result is None:
            self.misses += 1
            return None
        self.hits += 1
        return result.clone()

    def put(self, key: bytes, result: TensorDictBase) -> None:
        self._results[key] = result.clone()

    def __len__(self) -> int:
        return len(self._results)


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
        cache: a :class:`LookaheadCache` shared with other searches over the same episodes
            (``None``: every call simulates).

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

    def __init__(self, env: EnvBase, *, policy: TensorDictModuleBase | None = None, depth: int = 1,
                 cache: LookaheadCache | None = None) -> None:
        if isinstance(depth, bool) or not isinstance(depth, int) or depth < 1:
            raise ValueError(f"MetaWorldLookahead: depth={depth!r}; expected an int >= 1")
        if depth > 1 and policy is None:
            raise ValueError(f"MetaWorldLookahead: depth={depth} needs the policy that plays the greedy steps")
        self._lookahead = Lookahead(env)
        self.policy = policy
        self.depth = depth
        self.cache = cache

    def __call__(self, td: TensorDictBase, actions: torch.Tensor) -> TensorDictBase:
        if self.cache is None:
            return self._lookahead.batch(actions, policy=self.policy, depth=self.depth)
        key = self.cache.key(self._lookahead, self.policy, self.depth, actions)
        result = self.cache.get(key)
        if result is None:
            result = self._lookahead.batch(actions, policy=self.policy, depth=self.depth)
            self.cache.put(key, result)
        return result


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
