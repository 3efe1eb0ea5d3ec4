"""Training rollouts with action diversity: a share of episodes played off the greedy policy.

A predictor trained only on greedy rollouts has never seen what a non-greedy action
leads to, yet value-guided search asks it exactly that. :class:`ActionDiversity` marks a
seeded share of a collection's episodes as *diverse*; in those, each step samples the
executed tokens at a temperature with probability ``step_prob`` (``1.0``: temperature
sampling throughout; small: occasional perturbed tokens in an otherwise greedy episode)
and acts greedily otherwise. Every draw is seeded by (seed, episode, step), so the
dataset stays a function of its settings whatever the worker scheduling.
"""
from __future__ import annotations

import hashlib
import math
from dataclasses import asdict, dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_tdqc.search import SamplingTokenPolicy

__all__ = ["ActionDiversity", "DiverseTokenPolicy"]


def _uniform(*parts: int) -> float:
    digest = hashlib.sha256("/".join(["tdqc-diversity", *map(str, parts)]).encode()).digest()
    return int.from_bytes(digest[:8], "little") / 2**64


@dataclass(frozen=True)
class ActionDiversity:
    """Which episodes of a collection are diverse, and how they leave the greedy policy.

    Attributes:
        share: fraction of episodes played diversely, in ``[0, 1]``; 0 (default) is the
            plain greedy collection.
        temperature: sampling temperature of the diverse steps (> 0).
        step_prob: probability that a step of a diverse episode is sampled, in ``(0, 1]``.
        seed: seeds which episodes are diverse and every draw.

    Examples:
        >>> d = ActionDiversity(share=0.5, temperature=1.5, step_prob=0.1)
        >>> d.name()
        'div0.5-T1.5-p0.1-s0'
        >>> sum(d.is_diverse(i) for i in range(1000)) / 1000  # about half
        0.476
    """

    share: float = 0.0
    temperature: float = 1.5
    step_prob: float = 1.0
    seed: int = 0

    def __post_init__(self) -> None:
        for field, low, high, closed_low in (("share", 0.0, 1.0, True), ("step_prob", 0.0, 1.0, False)):
            value = getattr(self, field)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (
                (low <= value if closed_low else low < value) and value <= high
            ):
                raise ValueError(f"ActionDiversity: {field}={value!r}; expected a float in {'[' if closed_low else '('}{low}, {high}]")
        if isinstance(self.temperature, bool) or not isinstance(self.temperature, (int, float)) or not (
            math.isfinite(self.temperature) and self.temperature > 0
        ):
            raise ValueError(f"ActionDiversity: temperature={self.temperature!r}; expected a finite float > 0")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int):
            raise ValueError(f"ActionDiversity: seed={self.seed!r}; expected an int")

    @property
    def active(self) -> bool:
        return self.share > 0

    def name(self) -> str:
        """The cache-key part of these settings."""
        return f"div{self.share:g}-T{self.temperature:g}-p{self.step_prob:g}-s{self.seed}"

    def is_diverse(self, episode: int) -> bool:
        """Whether the collection's episode ``episode`` (its plan id) is played diversely."""
        return _uniform(self.seed, "episode", int(episode)) < self.share

    def samples(self, episode: int, step: int) -> bool:
        """Whether step ``step`` of episode ``episode`` samples its tokens."""
        return self.is_diverse(episode) and _uniform(self.seed, "step", int(episode), int(step)) < self.step_prob

    def to_dict(self) -> dict:
        return asdict(self)


class DiverseTokenPolicy(TensorDictModuleBase):
    """A token policy acting greedily, except on the steps :class:`ActionDiversity` samples.

    On a sampled step the executed tokens are drawn from ``softmax(logits / temperature)``
    with a generator seeded by (seed, episode, step), and ``"action"``, ``("vla_action", "tokens")``
    and ``"chosen_token_probs"`` describe them (as :class:`~torchrl_tdqc.search.SamplingTokenPolicy`
    writes them); the distribution-level outputs (``"token_probs"``, ``"features"``, ...)
    are the policy's at that observation either way.

    Args:
        (keyword only)
        policy: the token policy (``envs.policy.TokenPolicy`` interface).
        diversity: the settings.
        episode_key, step_key: where the collection's episode id and the step count are read.

    Reads the policy's inputs, ``"episode_index"`` ``[1]`` and ``"step_count"`` ``[1]``
    (batch ``[]``); writes the policy's outputs.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from envs.policy import TokenPolicy
        >>> actor = DiverseTokenPolicy(policy=TokenPolicy(num_tasks=10), diversity=ActionDiversity(share=1.0))
        >>> td = TensorDict({"observation": torch.zeros(39), "task_onehot": torch.eye(10)[0],
        ...                  "episode_index": torch.tensor([3]), "step_count": torch.tensor([0])}, [])
        >>> actor(td)["action"].shape
        torch.Size([4])
    """

    def __init__(self, *, policy, diversity: ActionDiversity, episode_key="episode_index", step_key="step_count") -> None:
        super().__init__()
        if not isinstance(diversity, ActionDiversity):
            raise TypeError(f"DiverseTokenPolicy: diversity must be an ActionDiversity; got {type(diversity).__name__}")
        self.policy = policy
        self.diversity = diversity
        self.episode_key, self.step_key = episode_key, step_key
        self._sampler = SamplingTokenPolicy(policy=policy, temperature=diversity.temperature)
        self.in_keys = [*policy.in_keys, episode_key, step_key]
        self.out_keys = list(policy.out_keys)
        self.config = getattr(policy, "config", {})

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        episode = int(tensordict.get(self.episode_key).reshape(-1)[0])
        step = int(tensordict.get(self.step_key).reshape(-1)[0])
        if not self.diversity.samples(episode, step):
            # Greedy whatever exploration type the caller (a collector) set.
            with set_exploration_type(ExplorationType.DETERMINISTIC):
                return self.policy(tensordict)
        seed = int(_uniform(self.diversity.seed, "draw", episode, step) * 2**62)
        self._sampler.generator = torch.Generator().manual_seed(seed)
        out = self._sampler(tensordict)
        # The sampler's search bookkeeping is not part of a rollout dataset.
        return out.exclude(self._sampler.searched_key, self._sampler.extra_sim_steps_key, inplace=True)
