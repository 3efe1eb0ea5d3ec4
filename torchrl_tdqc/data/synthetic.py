"""Synthetic calibration tasks whose exact P(success | history) is known.

:class:`HiddenProgressTask` is a small partially observed process: a hidden progress state
(on track / struggling / lost) evolves as a per-task Markov chain, the policy sees a noisy
observation of it and emits tokens from a softmax over a fixed random projection of that
observation, the episode ends with success at a per-state hazard or fails at the task's
horizon. The exact value ``P(success | o_0..o_t)`` follows from an HMM forward filter and
a backward recursion of the per-state success probability, so every learned predictor
can be compared with the Bayes-optimal sequential Brier.

:func:`two_step_example` is the paper's two-step MDP (Example "pi not calibrated"):
action probabilities carry no information about success.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from tensordict import TensorDict, TensorDictBase

from torchrl_tdqc.data.trajectories import build_dataset, to_padded_episodes

__all__ = ["HiddenProgressTask", "two_step_example"]

_NUM_STATES = 3  # 0 on track, 1 struggling, 2 lost (absorbing, never succeeds)


def _categorical(probs: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """One draw per row of ``probs`` ``[..., n]`` by inverse CDF (much cheaper than multinomial)."""
    u = torch.rand(probs.shape[:-1], generator=generator, dtype=probs.dtype).unsqueeze(-1)
    return (probs.cumsum(-1) < u * probs.sum(-1, keepdim=True)).sum(-1).clamp_max(probs.shape[-1] - 1)


def _task_table(num_tasks: int) -> dict[str, torch.Tensor]:
    """Per-task chain parameters, spread evenly between an easy and a hard task."""
    level = torch.linspace(0.0, 1.0, num_tasks) if num_tasks > 1 else torch.zeros(1)
    init = torch.stack([0.8 - 0.4 * level, 0.2 + 0.3 * level, 0.1 * level], -1)
    slip = 0.04 + 0.06 * level  # on track -> struggling
    lose = 0.005 + 0.015 * level  # on track -> lost
    recover = 0.15 - 0.07 * level  # struggling -> on track
    fall = 0.04 + 0.04 * level  # struggling -> lost
    transition = torch.zeros(num_tasks, _NUM_STATES, _NUM_STATES)
    transition[:, 0, 0] = 1 - slip - lose
    transition[:, 0, 1] = slip
    transition[:, 0, 2] = lose
    transition[:, 1, 0] = recover
    transition[:, 1, 1] = 1 - recover - fall
    transition[:, 1, 2] = fall
    transition[:, 2, 2] = 1.0
    hazard = torch.stack([0.15 - 0.05 * level, 0.03 - 0.015 * level, torch.zeros_like(level)], -1)
    # a lost episode is eventually abandoned (a failure ending before the horizon), so lengths
    # vary for both classes and the value depends mostly on the belief, not on the clock
    give_up = torch.stack([torch.zeros_like(level), torch.zeros_like(level), 0.12 - 0.04 * level], -1)
    return {"init": init, "transition": transition, "hazard": hazard, "give_up": give_up}


@dataclass
class HiddenProgressTask:
    """A partially observed success process with an exact value function.

    Per episode of task ``k``: ``s_0 ~ init[k]``; at each step ``t`` the observation is
    ``o_t ~ N(means[s_t], noise^2 I)``, the policy's token distribution in each of ``D``
    action dimensions is ``softmax(W_d o_t)`` over ``vocab`` tokens, a token is sampled per
    dimension; then the episode succeeds with probability ``hazard[k, s_t]`` (label 1, it
    ends at ``t``), else fails if abandoned or if ``t = horizon[k] - 1`` (label 0), else moves to
    ``s_{t+1} ~ transition[k, s_t]``; in the lost state the episode is also abandoned (a
    failure) with probability ``give_up[k]`` per step, so both classes have variable
    lengths. Actions do not change the dynamics, so the tokens
    carry only what ``o_t`` carries, noisily.

    Keyword Args:
        num_tasks (int): number of tasks (easy to hard). Defaults to 4.
        horizons (tuple of int, optional): per-task maximum length. Defaults to
            ``60, 70, ...`` (10 more per task).
        obs_dim (int): observation size. Defaults to 4.
        noise (float): observation noise std. Defaults to 1.0.
        action_dims (int): ``D``. Defaults to 3.
        vocab (int): tokens per dimension. Defaults to 16.
        top_k (int): ``K`` of ``"token_probs"``. Defaults to 5.
        policy_seed (int): seed of the fixed token projection ``W``. Defaults to 0.
        abandon_lost (bool): lost episodes end early (``give_up``); ``False`` makes every
            failure run to the horizon, as MetaWorld failures run to 500 steps. Defaults to True.

    Per-step keys of :meth:`sample`'s dataset (besides the trajectory contract):
        ``"features"`` ``[obs_dim + num_tasks]`` (observation and task one-hot),
        ``"observation"`` ``[obs_dim]``, ``"token_probs"`` ``[D, K]`` (sorted descending),
        ``"token_entropy"`` ``[D]``, ``"chosen_token_probs"`` ``[D]``, ``"action_tokens"``
        ``[D]``, ``"action"`` ``[D]`` (bin centres in [-1, 1]), ``"true_value"`` ``[1]``
        (exact P(success | o_0..o_t)), ``"hidden_state"`` ``[]``.

    Examples:
        >>> task = HiddenProgressTask()
        >>> td = task.sample(50, seed=0)
        >>> td["token_probs"].shape[1:], bool(((td["true_value"] >= 0) & (td["true_value"] <= 1)).all())
        (torch.Size([3, 5]), True)
    """

    num_tasks: int = 4
    horizons: tuple[int, ...] | None = None
    obs_dim: int = 4
    noise: float = 1.0
    action_dims: int = 3
    vocab: int = 16
    top_k: int = 5
    policy_seed: int = 0
    abandon_lost: bool = True
    _table: dict[str, torch.Tensor] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if self.num_tasks < 1:
            raise ValueError(f"HiddenProgressTask: num_tasks={self.num_tasks}; expected >= 1")
        if self.horizons is None:
            self.horizons = tuple(60 + 10 * k for k in range(self.num_tasks))
        self.horizons = tuple(int(h) for h in self.horizons)
        if len(self.horizons) != self.num_tasks or min(self.horizons) < 1:
            raise ValueError(
                f"HiddenProgressTask: horizons={self.horizons}; expected {self.num_tasks} positive ints"
            )
        if self.top_k > self.vocab:
            raise ValueError(f"HiddenProgressTask: top_k={self.top_k} > vocab={self.vocab}")
        self._table = _task_table(self.num_tasks)
        if not self.abandon_lost:
            self._table["give_up"] = torch.zeros_like(self._table["give_up"])
        means = torch.zeros(_NUM_STATES, self.obs_dim)
        means[0, 0] = 1.0
        means[1, 1 % self.obs_dim] = 1.0
        means[2, :] = -1.0 / math.sqrt(self.obs_dim)
        self.means = 1.5 * means
        gen = torch.Generator().manual_seed(self.policy_seed)
        self.projection = 1.5 * torch.randn(self.action_dims, self.vocab, self.obs_dim, generator=gen)
        self._state_value = self._backward_values()

    # ------------------------------------------------------------------ exact values
    def _backward_values(self) -> torch.Tensor:
        """``V[k, t, s]`` = P(success | s_t = s, alive at t), zero past the horizon."""
        h_max = max(self.horizons)
        values = torch.zeros(self.num_tasks, h_max + 1, _NUM_STATES, dtype=torch.float64)
        q = self._table["hazard"].double()
        r = self._table["give_up"].double()
        p = self._table["transition"].double()
        for k, horizon in enumerate(self.horizons):
            for t in range(horizon - 1, -1, -1):
                cont = 0.0 if t == horizon - 1 else p[k] @ values[k, t + 1]
                values[k, t] = q[k] + (1 - q[k]) * (1 - r[k]) * cont
        return values

    def _log_likelihood(self, obs: torch.Tensor) -> torch.Tensor:
        """``log N(obs; means[s], noise^2 I)`` up to a constant, ``[..., S]``."""
        diff = obs.double().unsqueeze(-2) - self.means.double()
        return -0.5 * diff.pow(2).sum(-1) / self.noise**2

    def success_probability(self, td: TensorDictBase) -> torch.Tensor:
        """The exact ``P(success | o_0..o_t)`` ``[N_steps, 1]`` of a flat dataset from :meth:`sample`.

        Computed from ``"observation"``, ``"task_id"`` and ``"step_count"`` alone by the
        HMM forward filter (conditioning on not having ended before ``t``) and the backward
        per-state values.
        """
        for key in ("observation", "task_id", "is_init", "episode"):
            if key not in td.keys():
                raise ValueError(f"HiddenProgressTask.success_probability: key {key!r} missing")
        padded = to_padded_episodes(td.select("observation", "task_id", "is_init", "episode", "success",
                                              ("next", "reward"), ("next", "done"), ("next", "terminated"),
                                              ("next", "truncated"), "step_count"))
        value = self._filter_values(padded["observation"], padded["task_id"][:, 0])
        return value[padded["mask"]].unsqueeze(-1).to(torch.float32)

    def _filter_values(self, obs: torch.Tensor, task: torch.Tensor) -> torch.Tensor:
        """Exact values ``[B, T]`` of ``[B, T, obs_dim]`` observations of episodes of tasks ``[B]``."""
        batch, time = obs.shape[:2]
        q = self._table["hazard"].double()[task]
        r = self._table["give_up"].double()[task]
        p = self._table["transition"].double()[task]
        log_lik = self._log_likelihood(obs)
        belief = self._table["init"].double()[task]
        out = torch.zeros(batch, time, dtype=torch.float64)
        steps = min(time, self._state_value.shape[1] - 1)
        for t in range(steps):
            if t > 0:
                survived = belief * (1 - q) * (1 - r)
                belief = torch.einsum("bs,bsr->br", survived / survived.sum(-1, keepdim=True), p)
            weighted = belief * torch.exp(log_lik[:, t] - log_lik[:, t].amax(-1, keepdim=True))
            belief = weighted / weighted.sum(-1, keepdim=True)
            out[:, t] = (belief * self._state_value[task, t]).sum(-1)
        return out

    # ------------------------------------------------------------------ sampling
    def sample(self, num_episodes: int, seed: int, *, first_episode_id: int = 0) -> TensorDict:
        """Samples ``num_episodes`` labelled episodes (task ids uniform); the same seed gives the same data.

        Returns:
            a flat ``[N_steps]`` dataset in the trajectory contract (``build_dataset``), with
            the exact value at ``"true_value"``.
        """
        if num_episodes < 1:
            raise ValueError(f"HiddenProgressTask.sample: num_episodes={num_episodes}; expected >= 1")
        gen = torch.Generator().manual_seed(int(seed))
        task = torch.randint(self.num_tasks, (num_episodes,), generator=gen)
        horizon = torch.tensor(self.horizons)[task]
        h_max = int(horizon.max())
        q = self._table["hazard"][task]
        r = self._table["give_up"][task]
        p = self._table["transition"][task]
        state = _categorical(self._table["init"][task], gen)
        alive = torch.ones(num_episodes, dtype=torch.bool)
        length = torch.zeros(num_episodes, dtype=torch.long)
        label = torch.zeros(num_episodes)
        rows = torch.arange(num_episodes)
        obs = torch.zeros(num_episodes, h_max, self.obs_dim)
        states = torch.zeros(num_episodes, h_max, dtype=torch.long)
        for t in range(h_max):
            obs[:, t] = self.means[state] + self.noise * torch.randn(num_episodes, self.obs_dim, generator=gen)
            states[:, t] = state
            success = alive & (torch.rand(num_episodes, generator=gen) < q[rows, state])
            give_up = alive & ~success & (torch.rand(num_episodes, generator=gen) < r[rows, state])
            timeout = alive & ~success & (t == horizon - 1)
            ended = success | give_up | timeout
            length[ended] = t + 1
            label[success] = 1.0
            alive = alive & ~ended
            if not alive.any():
                break
            state = _categorical(p[rows, state], gen)
        logits = torch.einsum("dvo,bto->btdv", self.projection, obs)
        probs = torch.softmax(logits, -1)
        tokens = _categorical(probs, gen)
        chosen = probs.gather(-1, tokens.unsqueeze(-1)).squeeze(-1)
        entropy = -(probs * torch.log(probs.clamp_min(1e-12))).sum(-1)
        top = probs.sort(-1, descending=True).values[..., : self.top_k]
        action = (tokens.float() + 0.5) / self.vocab * 2 - 1
        onehot = torch.nn.functional.one_hot(task, self.num_tasks).float()
        features = torch.cat([obs, onehot.unsqueeze(1).expand(-1, h_max, -1)], -1)
        true_value = self._filter_values(obs, task).float()
        episodes = []
        for i in range(num_episodes):
            n = int(length[i])
            episodes.append(
                TensorDict(
                    {
                        "observation": obs[i, :n],
                        "features": features[i, :n],
                        "token_probs": top[i, :n],
                        "token_entropy": entropy[i, :n],
                        "chosen_token_probs": chosen[i, :n],
                        "action_tokens": tokens[i, :n],
                        "action": action[i, :n],
                        "true_value": true_value[i, :n].unsqueeze(-1),
                        "hidden_state": states[i, :n],
                    },
                    [n],
                )
            )
        return build_dataset(episodes, labels=label.tolist(), task_ids=task.tolist(), first_episode_id=first_episode_id)


def two_step_example(num_episodes: int, *, seed: int, first_action_prob: float = 1.0) -> TensorDict:
    """The paper's two-step MDP, where action probabilities say nothing about success.

    At ``s_0`` the policy takes ``a'`` with probability ``first_action_prob`` (the paper: 1)
    and ``a`` otherwise; ``a'`` earns the only reward, so ``success = 1[a_0 = a']``. At
    ``s_1`` it takes ``a'`` or ``a`` with probability 0.5 each, irrelevant to success. With
    ``first_action_prob=0.5`` every chosen-token probability is 0.5 whatever happens, so
    static scores are uninformative, while the executed action at ``t = 0`` decides the label.

    Per-step keys: ``"features"`` ``[4]`` (one-hot executed action, one-hot step),
    ``"action"`` ``[1]``, ``"token_probs"`` ``[1, 2]``, ``"token_entropy"`` ``[1]``,
    ``"chosen_token_probs"`` ``[1]``, ``"true_value"`` ``[1]`` (P(success | h_t), with
    ``h_t`` including the executed action ``a_t``). Two episodes of length 2 per task id 0.

    Examples:
        >>> td = two_step_example(4, seed=0)
        >>> td["success"].unique().tolist(), td["chosen_token_probs"][1::2].squeeze(-1).tolist()
        ([1.0], [0.5, 0.5, 0.5, 0.5])
    """
    if not 0.0 <= first_action_prob <= 1.0:
        raise ValueError(f"two_step_example: first_action_prob={first_action_prob}; expected in [0, 1]")
    if num_episodes < 1:
        raise ValueError(f"two_step_example: num_episodes={num_episodes}; expected >= 1")
    gen = torch.Generator().manual_seed(int(seed))
    step_probs = torch.tensor([first_action_prob, 0.5])  # P(a') at s_0, s_1
    episodes, labels = [], []
    for _ in range(num_episodes):
        took_prime = torch.rand(2, generator=gen) < step_probs  # a' at each step
        p_chosen = torch.where(took_prime, step_probs, 1 - step_probs)
        dist = torch.stack([step_probs, 1 - step_probs], -1)
        entropy = -(dist * torch.log(dist.clamp_min(1e-12))).sum(-1)
        action_onehot = torch.stack([took_prime.float(), (~took_prime).float()], -1)
        features = torch.cat([action_onehot, torch.eye(2)], -1)
        label = float(took_prime[0])
        labels.append(label)
        episodes.append(
            TensorDict(
                {
                    "features": features,
                    "action": took_prime.float().unsqueeze(-1),
                    "token_probs": dist.sort(-1, descending=True).values.unsqueeze(1),
                    "token_entropy": entropy.unsqueeze(-1),
                    "chosen_token_probs": p_chosen.unsqueeze(-1),
                    "true_value": torch.full((2, 1), label),
                },
                [2],
            )
        )
    return build_dataset(episodes, labels=labels, task_ids=[0] * num_episodes)
