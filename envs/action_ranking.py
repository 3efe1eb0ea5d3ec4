"""Exact continuation outcomes of candidate actions along greedy MetaWorld episodes.

The simulator side of :mod:`torchrl_tdqc.search_diagnostics`: a greedy episode is
played with the token policy and, every ``probe_every`` steps, the greedy action and
the search's candidates (drawn as :class:`~torchrl_tdqc.search.ValueGuidedPolicy` draws
them, :func:`~torchrl_tdqc.search.candidate_tokens`) are each continued greedily to the
episode's end from the saved simulator state (:meth:`envs.lookahead.Lookahead.continuation`),
giving each its exact 0/1 outcome, and the env is restored before the greedy step.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict
from torchrl.envs import EnvBase
from torchrl.envs.utils import step_mdp

from envs.lookahead import Lookahead
from torchrl_tdqc.search import SamplingTokenPolicy, candidate_tokens

__all__ = ["Probe", "ProbedEpisode", "probe_greedy_episode"]


@dataclass(frozen=True)
class Probe:
    """One probed state of a greedy episode.

    Attributes:
        step: the state's step index in the episode (0 = after reset).
        tokens: ``[1 + M, D]`` int64: row 0 the greedy action, rows ``1..M`` the candidates.
        outcome: ``[1 + M]`` float, 1 if that action followed by greedy play succeeds.
        end_step: ``[1 + M]`` int64, the env step count at which that continuation ends.
        lookahead: ``1 + M`` TensorDicts ``[h]`` (``h <= depth``): the policy's greedy
            outputs (``"token_probs"``, ``"features"``, ``"token_entropy"``, ...) at the first
            ``depth`` steps of each continuation, what a guide reads.
    """

    step: int
    tokens: torch.Tensor
    outcome: torch.Tensor
    end_step: torch.Tensor
    lookahead: list[TensorDict]


@dataclass(frozen=True)
class ProbedEpisode:
    """A greedy episode and its probes.

    Attributes:
        steps: ``[T]`` the episode as the env and the greedy policy wrote it (policy
            outputs at each step, ``("next", ...)`` entries).
        success: the greedy episode's outcome.
        probes: one :class:`Probe` per probed state, in step order.
    """

    steps: TensorDict
    success: bool
    probes: list[Probe]


@torch.no_grad()
def probe_greedy_episode(
    env: EnvBase,
    policy,
    *,
    num_candidates: int,
    temperature: float,
    probe_every: int,
    generator: torch.Generator | None = None,
    include_greedy: bool = False,
    dedupe: bool = False,
    depth: int = 1,
    max_probe_step: int | None = None,
) -> ProbedEpisode:
    """Plays one greedy episode of ``env`` (from its next reset), probing every ``probe_every`` steps.

    Args:
        env: a TorchRL env from :func:`envs.factory.make_env` / :func:`envs.factory.make_schedule_env`.
        policy: the token policy (``action_logits``, ``decode``, TensorDict forward).
        num_candidates: M, candidates drawn per probed state.
        temperature: their sampling temperature.
        probe_every: probe the states at steps ``0, k, 2k, ...``.
        generator: seeds the candidate draws.
        include_greedy, dedupe: as :func:`~torchrl_tdqc.search.candidate_tokens`.
        depth: continuation steps recorded per action for the guides (lookahead depth H).
        max_probe_step: no probes after this step (``None``: up to the end).
    """
    for name, value in (("num_candidates", num_candidates), ("probe_every", probe_every), ("depth", depth)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"probe_greedy_episode: {name}={value!r}; expected an int >= 1")
    actor = SamplingTokenPolicy(policy=policy)
    lookahead = Lookahead(env)
    td = env.reset()
    steps, probes, t = [], [], 0
    while True:
        td = actor(td)
        if t % probe_every == 0 and (max_probe_step is None or t <= max_probe_step):
            probes.append(_probe(td, t, policy, lookahead, num_candidates, temperature, generator,
                                 include_greedy, dedupe, depth))
        td = env.step(td)
        steps.append(td.clone())
        if bool(td["next", "done"]):
            break
        td = step_mdp(td)
        t += 1
    episode = torch.stack(steps, 0)
    return ProbedEpisode(steps=episode, success=bool(episode["next", "success"].max() > 0), probes=probes)


def _probe(td, t, policy, lookahead, num_candidates, temperature, generator, include_greedy, dedupe, depth) -> Probe:
    logits = policy.action_logits(td)
    tokens = torch.cat(
        [logits.argmax(-1, keepdim=True).T,
         candidate_tokens(logits, num_candidates, temperature, generator=generator,
                          include_greedy=include_greedy, dedupe=dedupe)],
        0,
    )
    # Identical token vectors have identical continuations (determinism): compute each once.
    done: dict[tuple[int, ...], object] = {}
    results = []
    for row in tokens:
        key = tuple(row.tolist())
        if key not in done:
            done[key] = lookahead.continuation(policy.decode(row), policy, record=depth)
        results.append(done[key])
    return Probe(
        step=t,
        tokens=tokens,
        outcome=torch.tensor([float(r.success) for r in results]),
        end_step=torch.tensor([r.end_step for r in results], dtype=torch.int64),
        lookahead=[policy(r.first_steps.clone()) for r in results],
    )
