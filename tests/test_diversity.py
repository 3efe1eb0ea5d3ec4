"""Training rollouts with action diversity (envs.diversity) on real MetaWorld episodes."""
from __future__ import annotations

import pytest
import torch

from envs.datasets import dataset_path
from envs.diversity import ActionDiversity, DiverseTokenPolicy
from envs.factory import make_env
from envs.policy import TokenPolicy
from envs.rollouts import collect_dataset
from torchrl_tdqc.data import load_dataset


@pytest.mark.parametrize(
    "kwargs, match",
    [(dict(share=1.5), "share"), (dict(share=-0.1), "share"), (dict(step_prob=0.0), "step_prob"),
     (dict(temperature=0.0), "temperature"), (dict(temperature=float("inf")), "temperature"), (dict(seed=1.0), "seed")],
)
def test_bad_settings_are_named(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ActionDiversity(**kwargs)


def test_the_cache_key_names_active_diversity_only():
    greedy = dataset_path("mt10")
    assert dataset_path("mt10", diversity=ActionDiversity()) == greedy
    diverse = dataset_path("mt10", diversity=ActionDiversity(share=0.5, step_prob=0.1))
    assert diverse != greedy and "div0.5-T1.5-p0.1-s0" in diverse.name
    assert dataset_path("mt10", diversity=ActionDiversity(share=0.5, step_prob=0.1, seed=1)) != diverse


def test_diverse_steps_are_sampled_seeded_and_described_consistently():
    torch.manual_seed(0)
    policy = TokenPolicy(num_tasks=10)
    diversity = ActionDiversity(share=1.0, temperature=2.0, step_prob=0.5, seed=3)
    actor = DiverseTokenPolicy(policy=policy, diversity=diversity)
    env = make_env("reach-v3", 0, max_steps=30)
    a, b = env.rollout(30, actor), make_env("reach-v3", 0, max_steps=30).rollout(30, actor)
    assert torch.equal(a["action"], b["action"])  # seeded by (seed, episode, step): reproducible
    sampled = torch.tensor([diversity.samples(0, t) for t in range(len(a))])
    greedy_tokens = policy.action_logits(a).argmax(-1)
    differs = (a["vla_action", "tokens"][..., 0, :] != greedy_tokens).any(-1)
    assert not differs[~sampled].any() and differs[sampled].float().mean() > 0.5
    torch.testing.assert_close(a["action"], policy.decode(a["vla_action", "tokens"][..., 0, :]))
    probs = policy.action_logits(a).softmax(-1)
    torch.testing.assert_close(a["chosen_token_probs"], probs.gather(-1, a["vla_action", "tokens"][..., 0, :].unsqueeze(-1)).squeeze(-1))
    assert "searched" not in a.keys()
    # share 0: exactly the greedy policy.
    plain = DiverseTokenPolicy(policy=policy, diversity=ActionDiversity())
    torch.testing.assert_close(make_env("reach-v3", 0, max_steps=30).rollout(30, plain)["action"],
                               make_env("reach-v3", 0, max_steps=30).rollout(30, policy)["action"])


def test_a_diverse_collection_is_deterministic_and_records_its_episodes(tmp_path):
    torch.manual_seed(0)
    policy = TokenPolicy(num_tasks=10)
    diversity = ActionDiversity(share=0.5, temperature=1.5, step_prob=1.0, seed=0)
    actor = DiverseTokenPolicy(policy=policy, diversity=diversity)
    kwargs = dict(tasks=["reach-v3"], num_episodes=4, max_steps=15, num_workers=1, progress=False,
                  metadata=dict(action_diversity=diversity.to_dict()))
    first = load_dataset(collect_dataset(actor, tmp_path / "a", **kwargs))
    second = load_dataset(collect_dataset(actor, tmp_path / "b", **kwargs))
    assert torch.equal(first[0]["action"], second[0]["action"])
    assert first[1]["action_diversity"]["share"] == 0.5
    greedy = policy.action_logits(first[0]).argmax(-1)
    off = (first[0]["vla_action", "tokens"][..., 0, :] != greedy).any(-1)
    episodes = first[0]["episode_index"].reshape(-1)
    assert off.any() and not off.all()  # some episodes sampled, the others greedy
    assert {diversity.is_diverse(e) for e in range(4)} == {True, False}
    for e in episodes.unique().tolist():
        assert bool(off[episodes == e].any()) == diversity.is_diverse(int(e))
