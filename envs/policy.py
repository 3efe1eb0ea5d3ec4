"""A task-conditioned token policy as a TorchRL VLA: each action dimension is a categorical over 256 bins.

Like OpenVLA's action tokens, each of the 4 action dimensions is discretised into
``num_bins`` uniform bins on ``[-1, 1]`` (TorchRL's
:class:`~torchrl.data.vla.UniformActionTokenizer`, the RT-2/OpenVLA scheme); the policy
outputs one categorical per dimension, and the action executed is the chosen bin's
centre. It is a :class:`~torchrl.modules.vla.VLAWrapperBase` with a token head (chunk
size 1, state input, the task one-hot in place of a language instruction), so it
writes TorchRL's VLA schema (``("vla_action", "tokens")``, ``("vla_action", "logits")``,
``("vla_action", "log_probs")``, ``("vla_action", "chunk")``) and follows TorchRL's
exploration type: greedy (argmax) unless ``InteractionType.RANDOM`` is set. Its
per-step signals (top-k token probabilities, entropies, the chosen tokens'
probabilities, from :func:`torchrl_tdqc.modules.token_signals`, and its penultimate
activations) are what the calibrators read.
"""
from __future__ import annotations

import hashlib
import math
import os
import pickle
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import InteractionType
from tensordict.nn.probabilistic import interaction_type
from tensordict.utils import NestedKey
from torch import distributions as torch_dist
from torch import nn
from torchrl.data.vla import UniformActionTokenizer
from torchrl.modules.vla import VLAWrapperBase

from envs.cache import atomic_torch_save
from torchrl_tdqc.data.importers.safe_pickle import UnsafePickleError, check_zip_sizes
from torchrl_tdqc.modules.vla import token_signals

__all__ = ["TokenPolicy", "tokenize", "checkpoint_hash"]

_FORMAT = "envs.TokenPolicy/2"
#: The first format (a ``TensorDictModuleBase`` with a ``bin_centres`` buffer): still loaded.
_FORMAT_V1 = "envs.TokenPolicy/1"


def _tokenizer(num_bins: int) -> UniformActionTokenizer:
    return UniformActionTokenizer(num_bins, low=-1.0, high=1.0)


def tokenize(action: torch.Tensor, num_bins: int = 256) -> torch.Tensor:
    """Bin indices of actions in ``[-1, 1]``: ``clip(floor((a + 1) / 2 * num_bins), 0, num_bins - 1)``.

    The encoding of :class:`~torchrl.data.vla.UniformActionTokenizer` on ``[-1, 1]``
    (actions outside the range go to the end bins).

    Examples:
        >>> tokenize(torch.tensor([-1.0, 0.0, 1.0])).tolist()
        [0, 128, 255]
    """
    return _tokenizer(num_bins).encode(action)


def checkpoint_hash(path: str | os.PathLike) -> str:
    """The sha256 of a checkpoint file (first 16 hex digits), recorded in dataset metadata."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]


class TokenPolicy(VLAWrapperBase):
    """A multi-task MLP policy over discretised actions, as a TorchRL token-head VLA.

    The observation is normalised with the training mean and std, concatenated with
    the task one-hot, passed through an MLP (ReLU), and a linear head gives
    ``action_dim x num_bins`` logits (chunk size 1).

    With ``ensemble_size`` ``K > 1`` the policy is a deep ensemble of ``K`` such MLPs
    (members ``trunks[k]``, ``heads[k]``, sharing the normalisation). Its token
    distribution is the members' mixture, ``probs = mean_k softmax(logits_k)``, and the
    logits it exposes are ``log(probs)`` (computed as ``logsumexp_k log_softmax(logits_k) -
    log K``), so the greedy argmax, sampling, ``"token_probs"``, ``"token_entropy"`` and
    ``"chosen_token_probs"`` all read the mixture: members that disagree flatten it. Its
    ``"features"`` are the mean of the members' last hidden layers (same ``[hidden_sizes[-1]]``
    shape). ``K = 1`` is the single MLP (``trunk``, ``head``), with the same parameters,
    state dict and checkpoint config as before the knob existed.

    An ensemble also writes how much its members disagree, ``"token_disagreement"``
    ``[..., action_dim]``: per action dimension, the mutual information between the token and
    the member, ``H(mixture) - mean_k H(softmax(logits_k))`` in nats (>= 0; 0 where every
    member gives the same distribution). The mixture's entropy adds the members' own
    uncertainty to their disagreement; this is the disagreement alone (the epistemic part),
    the signal of an ensemble that tells a new task's failing episodes from its successful
    ones best (``trainers/transfer_signals.py``). A single policy does not write it.

    Keyword Args:
        num_tasks (int): size of the task one-hot.
        obs_dim (int): observation size. Defaults to 39 (MetaWorld).
        hidden_sizes (sequence of int): MLP widths. Defaults to ``(64, 64)``.
        action_dim (int): action dimensions. Defaults to 4.
        num_bins (int): bins per dimension. Defaults to 256.
        top_k (int): probabilities kept in ``"token_probs"``. Defaults to 10.
        temperature (float): sampling temperature under ``InteractionType.RANDOM``: tokens
            (and ``("vla_action", "log_probs")``) follow ``softmax(logits / temperature)``.
            Greedy readouts ignore it. Defaults to 1.
        default_interaction_type (InteractionType): the readout when no exploration
            context is set (:func:`torchrl.envs.utils.set_exploration_type`). Defaults to
            ``DETERMINISTIC`` (argmax per dimension).
        task_names (sequence of str, optional): names of the one-hot's tasks (checked on load).
        state_key, task_key (NestedKey): the observation and task one-hot keys. Default to
            ``"observation"`` and ``"task_onehot"``. The other keys are
            :class:`~torchrl.modules.vla.VLAWrapperBase`'s (``set_keys``).
        return_logits (bool): write ``("vla_action", "logits")``. Defaults to ``True``
            (the search reads them).
        ensemble_size (int): number of members ``K`` (see above). Defaults to 1.
        batch_invariant (bool): run the network one row at a time, so that every row's outputs
            are bit for bit the ones it gets alone, whatever shares its batch. A batched
            matmul rounds differently from a single row's, and a last-bit change can flip a
            near-tied greedy token and then a whole episode; collections over batched envs
            set it (:func:`envs.rollouts.collect_episodes`), so that a dataset does not depend
            on how many envs a worker steps at once. The attribute can be set after
            construction. Defaults to ``False`` (one batched matmul).

    Reads ``"observation"`` ``[..., obs_dim]`` and ``"task_onehot"`` ``[..., num_tasks]``;
    writes ``"action"`` ``[..., action_dim]`` (bin centres), ``("vla_action", "tokens")``
    ``[..., 1, action_dim]`` int64, ``("vla_action", "chunk")`` ``[..., 1, action_dim]``,
    ``("vla_action", "log_probs")`` ``[...]`` (summed over the chunk's tokens),
    ``("vla_action", "logits")`` ``[..., 1, action_dim, num_bins]``, ``"token_probs"``
    ``[..., action_dim, top_k]`` (the model's own probabilities at temperature 1, sorted
    descending), ``"token_entropy"`` ``[..., action_dim]``, ``"chosen_token_probs"``
    ``[..., action_dim]``, ``"features"`` ``[..., hidden_sizes[-1]]`` and, for ``K > 1``,
    ``"token_disagreement"`` ``[..., action_dim]``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> policy = TokenPolicy(num_tasks=10)
        >>> td = TensorDict({"observation": torch.randn(3, 39),
        ...                  "task_onehot": torch.eye(10)[:3]}, [3])
        >>> out = policy(td)
        >>> out["action"].shape, out["token_probs"].shape, out["features"].shape
        (torch.Size([3, 4]), torch.Size([3, 4, 10]), torch.Size([3, 64]))
        >>> out["vla_action", "tokens"].shape, out["vla_action", "logits"].shape
        (torch.Size([3, 1, 4]), torch.Size([3, 1, 4, 256]))
        >>> bool((out["token_probs"][..., :-1] >= out["token_probs"][..., 1:]).all())
        True
        >>> policy.batch_invariant = True
        >>> alone = policy(td[1].clone())
        >>> torch.equal(policy(td.clone())["features"][1], alone["features"])
        True
        >>> ensemble = TokenPolicy(num_tasks=10, ensemble_size=3)
        >>> ensemble.member_logits(td).shape  # [K, ..., action_dim, num_bins]
        torch.Size([3, 3, 4, 256])
        >>> mixture = ensemble.member_logits(td).softmax(-1).mean(0)
        >>> torch.allclose(ensemble.action_logits(td).exp(), mixture, atol=1e-6)
        True
        >>> disagreement = ensemble(td.clone())["token_disagreement"]  # [..., action_dim], nats
        >>> disagreement.shape, bool((disagreement >= 0).all())
        (torch.Size([3, 4]), True)
    """

    @dataclass
    class _AcceptedKeys(VLAWrapperBase._AcceptedKeys):
        """:class:`~torchrl.modules.vla.VLAWrapperBase`'s keys, the task one-hot and the signals."""

        task: NestedKey = "task_onehot"
        features: NestedKey = "features"
        token_probs: NestedKey = "token_probs"
        token_entropy: NestedKey = "token_entropy"
        chosen_token_probs: NestedKey = "chosen_token_probs"
        token_disagreement: NestedKey = "token_disagreement"

    def __init__(
        self,
        *,
        num_tasks: int,
        obs_dim: int = 39,
        hidden_sizes: Sequence[int] = (64, 64),
        action_dim: int = 4,
        num_bins: int = 256,
        top_k: int = 10,
        temperature: float = 1.0,
        default_interaction_type: InteractionType = InteractionType.DETERMINISTIC,
        task_names: Sequence[str] | None = None,
        state_key: NestedKey = "observation",
        task_key: NestedKey = "task_onehot",
        return_logits: bool = True,
        ensemble_size: int = 1,
        batch_invariant: bool = False,
    ) -> None:
        if num_tasks < 1 or obs_dim < 1 or action_dim < 1 or num_bins < 2 or not hidden_sizes:
            raise ValueError(
                f"TokenPolicy: bad sizes num_tasks={num_tasks}, obs_dim={obs_dim}, action_dim={action_dim}, "
                f"num_bins={num_bins}, hidden_sizes={hidden_sizes}"
            )
        if not 1 <= top_k <= num_bins:
            raise ValueError(f"TokenPolicy: top_k={top_k}; expected in [1, num_bins={num_bins}]")
        if task_names is not None and len(task_names) != num_tasks:
            raise ValueError(f"TokenPolicy: {len(task_names)} task_names for num_tasks={num_tasks}")
        if isinstance(temperature, bool) or not isinstance(temperature, (int, float)) or not (
            math.isfinite(temperature) and temperature > 0
        ):
            raise ValueError(f"TokenPolicy: temperature={temperature!r}; expected a finite float > 0")
        if isinstance(ensemble_size, bool) or not isinstance(ensemble_size, int) or ensemble_size < 1:
            raise ValueError(f"TokenPolicy: ensemble_size={ensemble_size!r}; expected an int >= 1 (1: one MLP)")
        super().__init__(
            action_dim=action_dim,
            chunk_size=1,
            action_head="tokens",
            output_mode="both",
            return_vla_action_container=False,
            vocab_size=num_bins,
            action_tokenizer=_tokenizer(num_bins),
            return_logits=return_logits,
            default_interaction_type=default_interaction_type,
            image_key=None,
            wrist_image_key=None,
            state_key=state_key,
        )
        self.set_keys(task=task_key)
        self.config: dict[str, Any] = dict(
            num_tasks=int(num_tasks),
            obs_dim=int(obs_dim),
            hidden_sizes=[int(h) for h in hidden_sizes],
            action_dim=int(action_dim),
            num_bins=int(num_bins),
            top_k=int(top_k),
            task_names=list(task_names) if task_names is not None else None,
        )
        if ensemble_size != 1:
            # only an ensemble records its size, so a single policy's checkpoint is the one it always was
            self.config["ensemble_size"] = int(ensemble_size)
            self._update_keys()  # now with the ensemble's "token_disagreement"
        self.temperature = float(temperature)
        self.batch_invariant = bool(batch_invariant)
        self.register_buffer("obs_mean", torch.zeros(obs_dim))
        self.register_buffer("obs_std", torch.ones(obs_dim))
        # members are built in order (trunk, head, next trunk, ...): K=1 draws today's initial weights
        members = [self._member(obs_dim + num_tasks, hidden_sizes, action_dim * num_bins) for _ in range(ensemble_size)]
        if ensemble_size == 1:
            self.trunk, self.head = members[0]
        else:
            self.trunks = nn.ModuleList(trunk for trunk, _ in members)
            self.heads = nn.ModuleList(head for _, head in members)
        # Not part of the state dict: the tokenizer's bin centres, for a one-op decode per step.
        self.register_buffer(
            "_bin_centres", self.action_tokenizer.decode(torch.arange(num_bins)), persistent=False
        )

    @staticmethod
    def _member(width: int, hidden_sizes: Sequence[int], out: int) -> tuple[nn.Sequential, nn.Linear]:
        layers: list[nn.Module] = []
        for hidden in hidden_sizes:
            layers += [nn.Linear(width, hidden), nn.ReLU()]
            width = hidden
        return nn.Sequential(*layers), nn.Linear(width, out)

    @property
    def ensemble_size(self) -> int:
        """The number of members ``K`` (1: a single MLP)."""
        return int(self.config.get("ensemble_size", 1))

    def members(self) -> list[tuple[nn.Sequential, nn.Linear]]:
        """The ``(trunk, head)`` of each member, in order (one pair for ``K = 1``)."""
        if self.ensemble_size == 1:
            return [(self.trunk, self.head)]
        return list(zip(self.trunks, self.heads))

    @classmethod
    def ensemble(cls, members: Sequence[TokenPolicy], **kwargs) -> TokenPolicy:
        """A ``K = len(members)`` ensemble holding copies of single policies' weights.

        The members must share their config (sizes, task names) and observation
        normalisation. Keyword arguments are the constructor's (keys, ``temperature``, ...).

        Examples:
            >>> singles = [TokenPolicy(num_tasks=2, hidden_sizes=[8]) for _ in range(3)]
            >>> TokenPolicy.ensemble(singles).ensemble_size
            3
        """
        if len(members) < 2:
            raise ValueError(f"TokenPolicy.ensemble: {len(members)} members; expected at least 2")
        first = members[0]
        for k, member in enumerate(members):
            if member.ensemble_size != 1:
                raise ValueError(f"TokenPolicy.ensemble: member {k} is itself an ensemble "
                                 f"(ensemble_size={member.ensemble_size}); pass single policies")
            if member.config != first.config:
                raise ValueError(f"TokenPolicy.ensemble: member {k}'s config {member.config} differs from "
                                 f"member 0's {first.config}")
            if not (torch.equal(member.obs_mean, first.obs_mean) and torch.equal(member.obs_std, first.obs_std)):
                raise ValueError(f"TokenPolicy.ensemble: member {k}'s observation normalisation differs from "
                                 "member 0's; the members share one normalisation (train them on the same demos)")
        config = {k: v for k, v in first.config.items() if k != "ensemble_size"}
        policy = cls(**config, ensemble_size=len(members), **kwargs)
        policy.set_normalization(first.obs_mean, first.obs_std, min_std=0.0)
        for (trunk, head), member in zip(policy.members(), members):
            trunk.load_state_dict(member.trunk.state_dict())
            head.load_state_dict(member.head.state_dict())
        return policy.train(first.training)

    def _update_keys(self) -> None:
        # No image and no language instruction: the state and the task one-hot are the
        # inputs (the base would list its image key), and the outputs are fixed by the
        # token head with output_mode="both".
        keys = self._tensor_keys
        self.in_keys = [keys.state, keys.task]
        self.out_keys = (
            [keys.action, keys.action_chunk, keys.action_tokens]
            + ([keys.log_probs] if self.return_log_probs else [])
            + ([keys.action_logits] if self.return_logits else [])
            + [keys.token_probs, keys.token_entropy, keys.chosen_token_probs, keys.features]
            # the base class calls this before the config exists; __init__ calls it again after
            + ([keys.token_disagreement] if "config" in self.__dict__ and self.ensemble_size > 1 else [])
        )

    # -- core --------------------------------------------------------------------------
    def set_normalization(self, mean: torch.Tensor, std: torch.Tensor, *, min_std: float = 1e-2) -> None:
        """Sets the observation normalisation; ``std`` is floored at ``min_std`` (constant padding dims)."""
        self.obs_mean.copy_(mean)
        self.obs_std.copy_(std.clamp_min(min_std))

    def _layer(self, layer: nn.Module, x: torch.Tensor) -> torch.Tensor:
        if not self.batch_invariant or x.dim() < 2:
            return layer(x)
        # each row as a vector: the matrix-vector kernel of an unbatched call (see batch_invariant)
        rows = [layer(row) for row in x.reshape(-1, x.shape[-1]).unbind(0)]
        return torch.stack(rows, 0).reshape(*x.shape[:-1], -1)

    def _member_outputs(self, observation: torch.Tensor, task_onehot: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Each member's ``(features [..., hidden], logits [..., action_dim, num_bins])``."""
        obs = (observation.to(self.obs_mean.dtype) - self.obs_mean) / self.obs_std
        x = torch.cat([obs, task_onehot.to(obs.dtype)], -1)
        shape = (self.config["action_dim"], self.config["num_bins"])
        outputs = []
        for trunk, head in self.members():
            features = self._layer(trunk, x)
            outputs.append((features, self._layer(head, features).unflatten(-1, shape)))
        return outputs

    def _outputs(self, observation: torch.Tensor, task_onehot: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The policy's ``(features, logits)``: a single member's, or the ensemble's mean and mixture."""
        return self._outputs_and_disagreement(observation, task_onehot, disagreement=False)[:2]

    def _outputs_and_disagreement(
        self, observation: torch.Tensor, task_onehot: torch.Tensor, *, disagreement: bool = True
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """``(features, logits, disagreement [..., action_dim])`` (see the class docstring); the
        disagreement is ``None`` for ``K = 1`` or when not asked for (``action_logits`` and the
        lookaheads read the logits alone)."""
        outputs = self._member_outputs(observation, task_onehot)
        if len(outputs) == 1:
            return (*outputs[0], None)
        features = torch.stack([f for f, _ in outputs]).mean(0)
        log_probs = torch.stack([torch.log_softmax(logits, -1) for _, logits in outputs])
        # log of the mean of the members' softmaxes, without underflowing a bin that one member rules out
        mixture = torch.logsumexp(log_probs, 0) - math.log(len(outputs))
        if not disagreement:
            return features, mixture, None
        # xlogy: a bin a member rules out (probability 0) adds 0, not 0 * -inf
        member_probs, mixture_probs = log_probs.exp(), mixture.exp()
        member_entropy = -torch.special.xlogy(member_probs, member_probs).sum(-1).mean(0)
        mixture_entropy = -torch.special.xlogy(mixture_probs, mixture_probs).sum(-1)
        # the difference is >= 0 (Jensen); rounding can leave -1e-7 where the members agree
        return features, mixture, (mixture_entropy - member_entropy).clamp_min(0.0)

    def _td_outputs(self, td: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        return self._outputs(td.get(self._tensor_keys.state), td.get(self._tensor_keys.task))

    def _action_logits(self, tensordict: TensorDictBase) -> torch.Tensor:
        return self._td_outputs(tensordict)[1].unsqueeze(-3)

    def _dist_from_logits(self, logits: torch.Tensor, mask: torch.Tensor | None = None) -> torch_dist.Distribution:
        # Sampling (and the log-probs of what is sampled) follows softmax(logits / temperature);
        # greedy readouts take the argmax of the raw logits, which the temperature does not move.
        return super()._dist_from_logits(logits if self.temperature == 1.0 else logits / self.temperature, mask)

    def action_logits(self, td: TensorDictBase) -> torch.Tensor:
        """Logits ``[..., action_dim, num_bins]`` for the observations and tasks of ``td``.

        For an ensemble, the log of the members' mean softmax (see the class docstring).
        """
        return self._td_outputs(td)[1]

    def member_logits(self, td: TensorDictBase) -> torch.Tensor:
        """Each member's own logits ``[K, ..., action_dim, num_bins]`` (``K = 1``: ``action_logits`` unsqueezed)."""
        outputs = self._member_outputs(td.get(self._tensor_keys.state), td.get(self._tensor_keys.task))
        return torch.stack([logits for _, logits in outputs])

    def decode(self, tokens: torch.Tensor) -> torch.Tensor:
        """Actions ``[..., action_dim]`` (bin centres) for tokens ``[..., action_dim]``."""
        return self.action_tokenizer.decode(tokens)

    def forward(
        self,
        tensordict: TensorDictBase,
        *,
        tensordict_out: TensorDictBase | None = None,
        logits_only: bool = False,
        **kwargs,
    ) -> TensorDictBase:
        keys = self._tensor_keys
        if (
            logits_only
            or self.logits_only
            or tensordict_out is not None
            or self.inplace is not True
            or self.num_samples is not None
            or tensordict.get(keys.action_mask, None) is not None
        ):
            # The base class's general path (masks, several samples, out-of-place outputs).
            out = super().forward(tensordict, tensordict_out=tensordict_out, logits_only=logits_only, **kwargs)
            if logits_only or self.logits_only:
                return out
            features, logits, disagreement = self._outputs_and_disagreement(tensordict.get(keys.state),
                                                                            tensordict.get(keys.task))
            return self._write_signals(out, out.get(keys.action_tokens), features, logits=logits.unsqueeze(-3),
                                       disagreement=disagreement)
        # The per-step path: the same entries as the base class writes in place, without
        # its intermediate output TensorDict (the policy runs at every env step).
        features, logits, disagreement = self._outputs_and_disagreement(tensordict.get(keys.state),
                                                                        tensordict.get(keys.task))
        logits = logits.unsqueeze(-3)
        interaction = interaction_type()
        if (self.default_interaction_type if interaction is None else interaction) == InteractionType.RANDOM:
            dist = self._dist_from_logits(logits)
            tokens = self._sample_tokens(dist, logits)
            log_probs = self._log_prob_tokens(dist, tokens, logits) if self.return_log_probs else None
        else:
            tokens = logits.argmax(-1)
            log_probs = None
        # One log-softmax gives the signals and, at temperature 1, the greedy tokens' log-probs.
        signals = token_signals(logits[..., 0, :, :], tokens[..., 0, :], top_k=self.config["top_k"])
        if log_probs is None and self.return_log_probs:
            if self.temperature == 1.0:
                log_probs = signals.chosen_token_log_probs.unsqueeze(-2)
            else:
                tempered = torch.log_softmax(logits / self.temperature, -1)
                log_probs = tempered.gather(-1, tokens.unsqueeze(-1)).squeeze(-1)
            if self.log_probs_mode == "sequence":
                log_probs = log_probs.sum((-2, -1))
        chunk = self._bin_centres[tokens]  # the tokenizer's decode, tabulated
        tensordict.set(keys.action_chunk, chunk)
        tensordict.set(keys.action_tokens, tokens)
        if log_probs is not None:
            tensordict.set(keys.log_probs, log_probs)
        if self.return_logits:
            tensordict.set(keys.action_logits, logits)
        return self._write_signals(tensordict, tokens, features, signals=signals, disagreement=disagreement)

    def _write_signals(self, td: TensorDictBase, tokens: torch.Tensor, features: torch.Tensor, *, logits=None,
                       signals=None, disagreement=None):
        """Writes the env action and the predictors' signals next to the schema entries."""
        keys = self._tensor_keys
        if signals is None:
            logits = td.get(keys.action_logits) if self.return_logits else logits
            signals = token_signals(logits[..., 0, :, :], tokens[..., 0, :], top_k=self.config["top_k"])
        td.set(keys.action, td.get(keys.action_chunk)[..., 0, :])
        td.set(keys.token_probs, signals.token_probs)
        td.set(keys.token_entropy, signals.token_entropy)
        td.set(keys.chosen_token_probs, signals.chosen_token_probs)
        td.set(keys.features, features)
        if disagreement is not None:
            td.set(keys.token_disagreement, disagreement)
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
        payload = _bounded_torch_load(path)
        found = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        if found == _FORMAT_V1:
            payload = dict(payload, state_dict=_state_dict_from_v1(payload["state_dict"], payload["config"], path))
        elif found != _FORMAT:
            raise ValueError(
                f"TokenPolicy: {path} is not a TokenPolicy checkpoint (format {found!r}, expected {_FORMAT!r} "
                f"or {_FORMAT_V1!r}); delete it and rebuild it with `python trainers/train_policy.py`"
            )
        return payload

    def load_checkpoint(self, path: str | os.PathLike) -> "TokenPolicy":
        """Loads weights saved by :meth:`save` (this format or the first one) into this policy.

        Raises:
            ValueError: naming each config field (sizes, task names) or weight whose
                shape differs between the checkpoint and this policy.
        """
        payload = self._read(path)
        # a single policy's config has no ensemble_size (checkpoints from before the knob included)
        stored = {"ensemble_size": 1, **payload["config"]}
        mismatched = [
            f"{key}: checkpoint {stored.get(key)!r}, policy {value!r}"
            for key, value in dict(self.config, ensemble_size=self.ensemble_size).items()
            if stored.get(key) != value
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
    def from_checkpoint(cls, path: str | os.PathLike, **kwargs) -> "TokenPolicy":
        """A policy built from the config stored in ``path``, with its weights.

        Keyword arguments set what a checkpoint does not fix (``temperature``,
        ``default_interaction_type``, keys, ``return_logits``).
        """
        config = dict(cls._read(path)["config"])
        return cls(**config, **kwargs).load_checkpoint(path)


def _rebuild_hint(path: Path) -> str:
    return (f"delete {path} (or its cache folder {path.parent}) and it is rebuilt on the next run, or now with "
            "`python trainers/train_policy.py`")


def _bounded_torch_load(path: Path) -> Any:
    """``torch.load(path, weights_only=True)`` with sizes bounded by the file's and errors naming it.

    A damaged or truncated checkpoint otherwise gives torch's message without the path (and
    its advice to retry with ``weights_only=False``, which would run whatever the file names);
    a small file can declare more than it holds (deflated zip members, zero-stride tensors).
    """
    size = path.stat().st_size
    try:
        check_zip_sizes(path, limit_bytes=size, what=str(path))
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except UnsafePickleError as err:
        raise ValueError(f"TokenPolicy: checkpoint {err}; {_rebuild_hint(path)}") from None
    except (RuntimeError, ValueError, EOFError, OSError, pickle.UnpicklingError, zipfile.BadZipFile) as err:
        # torch's weights-only message is advice to disable the check; keep only what it found
        reason = (str(err).rpartition("WeightsUnpickler error:")[2].strip().splitlines() or [""])[0]
        raise ValueError(f"TokenPolicy: {path} is not a readable checkpoint (truncated or damaged: "
                         f"{type(err).__name__}: {reason.removeprefix(f'{path}: ')}); {_rebuild_hint(path)}") from None
    tensors = payload.get("state_dict", {}).values() if isinstance(payload, dict) and isinstance(
        payload.get("state_dict"), dict) else []
    for value in tensors:
        nbytes = value.numel() * value.element_size() if isinstance(value, torch.Tensor) else 0
        if nbytes > size:
            raise ValueError(
                f"TokenPolicy: checkpoint {path} holds a weight of shape {tuple(value.shape)} ({nbytes} bytes), "
                f"more than the file's {size} bytes (a damaged file); {_rebuild_hint(path)}")
    return payload


def _state_dict_from_v1(state: dict[str, torch.Tensor], config: dict[str, Any], path: Path) -> dict[str, torch.Tensor]:
    """Maps a first-format state dict to this one.

    The first format kept its own ``bin_centres`` buffer; the bins are now the
    :class:`~torchrl.data.vla.UniformActionTokenizer`'s, whose centres are the same numbers
    (checked here, exactly), so the buffer is replaced by the tokenizer's bounds.
    """
    state = dict(state)
    centres = state.pop("bin_centres", None)
    tokenizer = _tokenizer(int(config["num_bins"]))
    if centres is None or not torch.equal(centres, tokenizer.decode(torch.arange(tokenizer.num_bins))):
        raise ValueError(
            f"TokenPolicy: {path} ({_FORMAT_V1}) has bin centres that are not the uniform bins on [-1, 1]; "
            "delete it and rebuild it with `python trainers/train_policy.py`"
        )
    state.update({f"action_tokenizer.{name}": value for name, value in tokenizer.state_dict().items()})
    return state
