"""Branched rollouts for the Q-guide: one history, several actions, each with its exact outcome.

The off-greedy rollouts the Q-guide learns from (``q_guide.diversity``) deviate at random steps
of random episodes, so the guide almost never sees one history followed by two different
actions, which is what ranking the candidates of a searched step asks of it. A branched
collection plays a greedy episode of a task and, at steps ``0, k, 2k, ...`` up to
``max_probe_step``, draws the search's candidates (:func:`envs.action_ranking.probe_greedy_episode`),
continues each greedily to the episode's end from the saved simulator state (its exact outcome)
and records the greedy prefix, the candidate and the continuation's first ``horizon`` steps as
one labelled episode, labelled with that outcome. The greedy episode itself is kept whole.

Training data only: a simulator makes them once, offline, on the seen tasks' variations; the
guide they train scores a robot's candidates without one. ``q_guide.branches`` turns them on
(:func:`envs.search_experiment.q_guide_split` adds the seen tasks' branches to the Q-guide's
training episodes); they are cached under ``$TORCHRL_TDQC_HOME/datasets/``, keyed by their settings
and the policy's checkpoint.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Sequence

import torch
from tensordict import TensorDict, TensorDictBase

from envs.action_ranking import ProbedEpisode, probe_greedy_episode
from envs.factory import EpisodeSpec, make_schedule_env, variation_seed

__all__ = ["BranchSettings", "BRANCH_KEYS", "branch_episodes", "play_branches"]

#: The per-step keys a branch episode keeps: what the Q-guide reads (history and candidate).
BRANCH_KEYS = ("token_probs", "token_entropy", "action")


@dataclasses.dataclass(frozen=True)
class BranchSettings:
    """What a branched collection plays (``q_guide.branches``).

    Attributes:
        variations_per_task: greedy episodes per task (variations seeded by ``seed``, disjoint from
            the datasets' and the evaluation's).
        probe_every, max_probe_step: branch at steps ``0, probe_every, ...`` up to ``max_probe_step``
            (the search's ``search_every`` and ``search_until_step``).
        num_candidates, temperature: the candidates drawn at a branch point (the search's ``M``, ``tau``).
        horizon: continuation steps kept after the candidate (the outcome is the whole continuation's).
        max_steps: episode cap (the evaluation's ``max_steps``: the outcome the search is judged on).
        seed: seeds the variations and the candidate draws.
    """

    variations_per_task: int = 5
    probe_every: int = 10
    max_probe_step: int = 60
    num_candidates: int = 4
    temperature: float = 1.5
    horizon: int = 80
    max_steps: int = 200
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("variations_per_task", "probe_every", "num_candidates", "horizon", "max_steps"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"q_guide.branches.{name}={value!r}: expected an int >= 1")
        if isinstance(self.max_probe_step, bool) or not isinstance(self.max_probe_step, int) or self.max_probe_step < 0:
            raise ValueError(f"q_guide.branches.max_probe_step={self.max_probe_step!r}: expected an int >= 0")
        if not (isinstance(self.temperature, (int, float)) and 0 < float(self.temperature) < float("inf")):
            raise ValueError(f"q_guide.branches.temperature={self.temperature!r}: expected a finite float > 0")

    def name(self) -> str:
        """The cache-key fragment of these settings."""
        return (f"branches-v{self.variations_per_task}-every{self.probe_every}-until{self.max_probe_step}"
                f"-M{self.num_candidates}-T{float(self.temperature):g}-H{self.horizon}-max{self.max_steps}-s{self.seed}")

    def specs(self, tasks: Sequence[str]) -> list[EpisodeSpec]:
        """The greedy episodes, ``variations_per_task`` per task; the variation seeds are the collection
        hash's under a seed no dataset or evaluation uses (``10_000 + seed``)."""
        return [EpisodeSpec(task, variation_seed(10_000 + self.seed, task, i), i)
                for task in tasks for i in range(self.variations_per_task)]


def _steps(td: TensorDictBase, stop: int | None = None) -> dict[str, torch.Tensor]:
    return {key: td.get(key)[:stop] for key in BRANCH_KEYS}


def branch_episodes(probed: ProbedEpisode, policy: Any, horizon: int) -> list[tuple[TensorDict, float]]:
    """``(episode [T], label)`` pairs of one probed greedy episode: the greedy episode whole, then one
    per distinct non-greedy candidate of each probe (greedy prefix, the candidate's decoded action,
    the continuation's first ``horizon`` steps; its exact outcome as the label)."""
    greedy = probed.steps
    out = [(TensorDict(_steps(greedy), [greedy.shape[0]]), float(probed.success))]
    for probe in probed.probes:
        t = probe.step
        seen = {tuple(probe.tokens[0].tolist())}  # row 0: the greedy action, already the greedy episode
        for j in range(1, probe.tokens.shape[0]):
            row = probe.tokens[j]
            if tuple(row.tolist()) in seen:
                continue
            seen.add(tuple(row.tolist()))
            # the continuation records the state after each of its steps (the candidate is step t + 1 of
            # the episode, it ended at step end_step); actions were taken at all but an ended one's last
            taken = min(horizon, int(probe.end_step[j]) - t - 1)
            here = {key: greedy.get(key)[t:t + 1].clone() for key in BRANCH_KEYS}
            here["action"] = policy.decode(row).to(here["action"].dtype).reshape(1, -1)
            parts = [_steps(greedy, t), here, _steps(probe.lookahead[j], taken)]
            steps = {key: torch.cat([part[key] for part in parts], 0) for key in BRANCH_KEYS}
            out.append((TensorDict(steps, [steps["action"].shape[0]]), float(probe.outcome[j])))
    return out


def play_branches(policy: Any, suite: str, specs: Sequence[EpisodeSpec], settings: BranchSettings) -> list[tuple]:
    """``(task, episode, label)`` triples of every spec's branches (:func:`branch_episodes`), played here."""
    env = make_schedule_env(suite, list(specs), max_steps=settings.max_steps, repeat=False)
    generator = torch.Generator()
    out = []
    try:
        for spec in specs:
            generator.manual_seed(spec.variation_seed)
            probed = probe_greedy_episode(
                env, policy, num_candidates=settings.num_candidates, temperature=float(settings.temperature),
                probe_every=settings.probe_every, generator=generator, include_greedy=False, dedupe=True,
                depth=settings.horizon + 1, max_probe_step=settings.max_probe_step,
            )
            out += [(spec.task, episode, label) for episode, label in branch_episodes(probed, policy, settings.horizon)]
    finally:
        env.close()
    return out
