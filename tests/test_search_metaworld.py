"""Value-guided search on a real MetaWorld env: the lookahead leaves no trace."""
from __future__ import annotations

import torch

from envs.factory import make_env
from envs.policy import TokenPolicy
from envs.search import MetaWorldLookahead, value_guided_policy
from torchrl_tdqc.modules import RecurrentSuccessPredictor

TASK, VARIATION, STEPS = "reach-v3", 4, 12


class Spy:
    def __init__(self, lookahead):
        self.lookahead = lookahead
        self.calls = []

    def __call__(self, td, actions):
        out = self.lookahead(td, actions)
        self.calls.append((actions.clone(), out.clone()))
        return out


def test_guided_rollout_equals_a_replay_of_its_actions():
    torch.manual_seed(0)
    policy = TokenPolicy(num_tasks=10)
    predictor = RecurrentSuccessPredictor("token_probs", (4, 10), hidden_size=8)
    env = make_env(TASK, VARIATION, max_steps=STEPS)
    env.append_transform(predictor.make_tensordict_primer())
    search = value_guided_policy(env, policy, predictor, num_candidates=4, temperature=1.5)
    spy = Spy(search.lookahead)
    search.lookahead = spy
    guided = env.rollout(STEPS, search)
    assert guided["searched"].all() and guided["extra_sim_steps"].sum().item() == 4 * len(guided)

    # Each executed step is exactly the lookahead's preview of the chosen candidate.
    for t, (actions, preview) in enumerate(spy.calls):
        chosen = (actions == guided[t]["action"]).all(-1).nonzero()[0, 0]
        assert torch.equal(preview[chosen]["observation"], guided[t]["next", "observation"])
        assert torch.equal(preview[chosen]["reward"], guided[t]["next", "reward"])

    # A fresh env replaying the executed actions, never looking ahead, gives the same episode.
    replay_env = make_env(TASK, VARIATION, max_steps=STEPS)
    td = replay_env.reset()
    assert torch.equal(td["observation"], guided[0]["observation"])
    for t in range(len(guided)):
        td = replay_env.step(td.set("action", guided[t]["action"]))
        for key in ("observation", "reward", "success", "done", "step_count"):
            assert torch.equal(td["next", key], guided[t]["next", key]), (t, key)
        td = td["next"].clone()


def test_adapter_shapes():
    env = make_env(TASK, VARIATION, max_steps=STEPS)
    td = env.reset()
    nxt = MetaWorldLookahead(env)(td, torch.zeros(3, 4))
    assert nxt.batch_size == (3,) and nxt["observation"].dtype == torch.float32
    assert torch.equal(nxt["task_onehot"][0], td["task_onehot"])
