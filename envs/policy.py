"""A task-conditioned token policy: each action dimension is a categorical over 256 bins.

Like OpenVLA's action tokens, each of the 4 action dimensions is discretised into
``num_bins`` uniform bins on ``[-1, 1]``; the policy outputs one categorical per
dimension, and the action executed is the chosen bin's centre. Its per-step signals —
top-k token probabilities, entropies, the chosen tokens' probabilities, its penultimate
activations — are what the calibrators read.
"""
from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Any, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from envs.cache import atomic_torch_save

__all__ = ["TokenPolicy", "tokenize", "checkpoint_hash"]

_FORMAT = "envs.TokenPolicy/1"


def tokenize(action: torch.Tensor, num_bins: int = 256) -> torch.Tensor:
    """Bin indices of actions in ``[-1, 1]``: ``clip(floor((a + 1) / 2 * num_bins), 0, num_bins - 1)``.

    Examples:
        >>> tokenize(torch.tensor([-1.0, 0.0, 1.0])).tolist()
        [0, 128, 255]
    """
    return torch.clamp(torch.floor((action.clamp(-1, 1) + 1) / 2 * num_bins), 0, num_bins - 1).to(torch.int64)


def checkpoint_hash(path: str | os.PathLike) -> str:
    """The sha256 of a checkpoint file (first 16 hex digits), recorded in dataset metadata."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]


class TokenPolicy(TensorDictModuleBase):
    """A multi-task MLP policy over discretised actions, as a TensorDict module.

    The observation is normalised with the training mean and std, concatenated with
    the task one-hot, passed through an MLP (ReLU), and a linear head gives
    ``action_dim x num_bins`` logits.

    Keyword Args:
        num_tasks (int): size of the task one-hot.
        obs_dim (int): observation size. Defaults to 39 (MetaWorld).
        hidden_sizes (sequence of int): MLP widths. Defaults to ``(64, 64)``.
        action_dim (int): action dimensions. Defaults to 4.
        num_bins (int): bins per dimension. Defaults to 256.
        top_k (int): probabilities kept in ``"token_probs"``. Defaults to 10.
        temperature (float, optional): 0 or ``None`` acts greedily (argmax per dimension);
            ``> 0`` samples each dimension from ``softmax(logits / temperature)``.
        task_names (sequence of str, optional): names of the one-hot's tasks (checked on load).

    Reads ``"observation"`` ``[..., obs_dim]`` and ``"task_onehot"`` ``[..., num_tasks]``;
    writes ``"action"`` ``[..., action_dim]`` (bin centres), ``"action_tokens"``
    ``[..., action_dim]`` int64, ``"token_probs"`` ``[..., action_dim, top_k]`` (the model's
    own probabilities at temperature 1, sorted descending), ``"token_entropy"``
    ``[..., action_dim]``, ``"chosen_token_probs"`` ``[..., action_dim]`` and ``"features"``
    ``[..., hidden_sizes[-1]]``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> policy = TokenPolicy(num_tasks=10)
        >>> td = TensorDict({"observation": torch.randn(3, 39),
        ...                  "task_onehot": torch.eye(10)[:3]}, [3])
        >>> out = policy(td)
        >>> out["action"].shape, out["token_probs"].shape, out["features"].shape
        (torch.Size([3, 4]), torch.Size([3, 4, 10]), torch.Size([3, 64]))
        >>> bool((out["token_probs"][..., :-1] >= out["token_probs"][..., 1:]).all())
        True
    """

    in_keys = ["observation", "task_onehot"]
    out_keys = ["action", "action_tokens", "token_probs", "token_entropy", "chosen_token_probs", "features"]

    def __init__(
        self,
        *,
        num_tasks: int,
        obs_dim: int = 39,
        hidden_sizes: Sequence[int] = (64, 64),
        action_dim: int = 4,
        num_bins: int = 256,
        top_k: int = 10,
        temperature: float | None = None,
        task_names: Sequence[str] | None = None,
    ) -> None:
        super().__init__()
        if num_tasks < 1 or obs_dim < 1 or action_dim < 1 or num_bins < 2 or not hidden_sizes:
            raise ValueError(
                f"TokenPolicy: bad sizes num_tasks={num_tasks}, obs_dim={obs_dim}, action_dim={action_dim}, "
                f"num_bins={num_bins}, hidden_sizes={hidden_sizes}"
            )
        if not 1 <= top_k <= num_bins:
            raise ValueError(f"TokenPolicy: top_k={top_k}; expected in [1, num_bins={num_bins}]")
        if task_names is not None and len(task_names) != num_tasks:
            raise ValueError(f"TokenPolicy: {len(task_names)} task_names for num_tasks={num_tasks}")
        self.config: dict[str, Any] = dict(
            num_tasks=int(num_tasks),
            obs_dim=int(obs_dim),
            hidden_sizes=[int(h) for h in hidden_sizes],
            action_dim=int(action_dim),
            num_bins=int(num_bins),
            top_k=int(top_k),
            task_names=list(task_names) if task_names is not None else None,
        )
        self.temperature = temperature
        self.register_buffer("obs_mean", torch.zeros(obs_dim))
        self.register_buffer("obs_std", torch.ones(obs_dim))
        layers: list[nn.Module] = []
        width = obs_dim + num_tasks
        for hidden in hidden_sizes:
            layers += [nn.Linear(width, hidden), nn.ReLU()]
            width = hidden
        self.trunk = nn.Sequential(*layers)
        self.head = nn.Linear(width, action_dim * num_bins)
        centres = -1 + (2 * torch.arange(num_bins, dtype=torch.float32) + 1) / num_bins
        self.register_buffer("bin_centres", centres)

    # -- core --------------------------------------------------------------------------
    def set_normalization(self, mean: torch.Tensor, std: torch.Tensor, *, min_std: float = 1e-2) -> None:
        """Sets the observation normalisation; ``std`` is floored at ``min_std`` (constant padding dims)."""
        self.obs_mean.copy_(mean)
        self.obs_std.copy_(std.clamp_min(min_std))

    def _features(self, observation: torch.Tensor, task_onehot: torch.Tensor) -> torch.Tensor:
        obs = (observation.to(self.obs_mean.dtype) - self.obs_mean) / self.obs_std
        return self.trunk(torch.cat([obs, task_onehot.to(obs.dtype)], -1))

    def _logits(self, features: torch.Tensor) -> torch.Tensor:
        return self.head(features).unflatten(-1, (self.config["action_dim"], self.config["num_bins"]))

    def action_logits(self, td: TensorDictBase) -> torch.Tensor:
        """Logits ``[..., action_dim, num_bins]`` for the observations and tasks of ``td``."""
        return self._logits(self._features(td.get("observation"), td.get("task_onehot")))

    def decode(self, tokens: torch.Tensor) -> torch.Tensor:
        """Actions ``[..., action_dim]`` (bin centres) for tokens ``[..., action_dim]``."""
        return self.bin_centres[tokens]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        features = self._features(td.get("observation"), td.get("task_onehot"))
        logits = self._logits(features)
        log_probs = torch.log_softmax(logits, -1)
        probs = log_probs.exp()
        if self.temperature:
            sample_probs = torch.softmax(logits / self.temperature, -1)
            tokens = torch.multinomial(sample_probs.reshape(-1, sample_probs.shape[-1]), 1)
            tokens = tokens.reshape(logits.shape[:-1])
        else:
            tokens = logits.argmax(-1)
        td.set("action", self.decode(tokens))
        td.set("action_tokens", tokens)
        td.set("token_probs", probs.topk(self.config["top_k"], dim=-1).values)
        td.set("token_entropy", -(probs * log_probs).sum(-1))
        td.set("chosen_token_probs", probs.gather(-1, tokens.unsqueeze(-1)).squeeze(-1))
        td.set("features", features)
        return td

    # -- checkpoints -------------------------------------------------------------------
    def save(self, path: str | os.PathLike, *, extra: dict[str, Any] | None = None) -> Path:
        """Writes the config and weights atomically (readable with ``weights_only=True``)."""
        payload = {"format": _FORMAT, "config": self.config, "state_dict": self.state_dict(), "extra": extra or {}}
        return atomic_torch_save(payload, path)

    @staticmethod
    def _read(path: str | os.PathLike) -> dict[str, Any]:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"TokenPolicy: no checkpoint at {path}")
        payload = torch.load(path, map_location="cpu", weights_only=True)
        if not isinstance(payload, dict) or payload.get("format") != _FORMAT:
            found = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
            raise ValueError(f"TokenPolicy: {path} is not a TokenPolicy checkpoint (format {found!r}, expected {_FORMAT!r})")
        return payload

    def load_checkpoint(self, path: str | os.PathLike) -> "TokenPolicy":
        """Loads weights saved by :meth:`save` into this policy.

        Raises:
            ValueError: naming each config field (sizes, task names) or weight whose
                shape differs between the checkpoint and this policy.
        """
        payload = self._read(path)
        mismatched = [
            f"{key}: checkpoint {payload['config'].get(key)!r}, policy {value!r}"
            for key, value in self.config.items()
            if payload["config"].get(key) != value
        ]
        state = payload["state_dict"]
        own = self.state_dict()
        mismatched += [f"missing weight {key!r}" for key in own if key not in state]
        mismatched += [f"unexpected weight {key!r}" for key in state if key not in own]
        mismatched += [
            f"weight {key!r}: checkpoint shape {tuple(state[key].shape)}, policy {tuple(own[key].shape)}"
            for key in own
            if key in state and state[key].shape != own[key].shape
        ]
        if mismatched:
            raise ValueError(f"TokenPolicy: checkpoint {path} does not match this policy: " + "; ".join(mismatched))
        self.load_state_dict(state)
        return self

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike, *, temperature: float | None = None) -> "TokenPolicy":
        """A policy built from the config stored in ``path``, with its weights."""
        config = dict(cls._read(path)["config"])
        return cls(**config, temperature=temperature).load_checkpoint(path)
