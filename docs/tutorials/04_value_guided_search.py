"""
Value-guided action search, and what it costs
=============================================

**What you will learn**

* how a calibrated success predictor can steer the policy at test time (the paper's
  Algorithm 3): sample candidate actions, try each one step ahead in the simulator, keep
  the one whose continuation the predictor likes best
  (:class:`~torchrl_tdqc.search.ValueGuidedPolicy`);
* how a threshold on the predicted failure limits the search to the steps that need it;
* how to count the cost: extra simulator steps per episode;
* how to search without a simulator: an action-conditioned guide Q(h_t, a)
  (:class:`~torchrl_tdqc.modules.RecurrentQGuide`) scores the candidates directly.

It reuses the cached MetaWorld rollouts of the :ref:`calibration tutorial <sphx_glr_auto_tutorials_02_metaworld_calibration.py>` and runs in about two
minutes.
"""

# %%
# A frozen calibrator
# -------------------
#
# RNN-TDQC on the token probabilities, trained as in the previous tutorials on split seed 2,
# whose unseen tasks are ``reach`` (the policy rarely succeeds there) and
# ``button-press-topdown``. The search runs on ``reach``: a task the predictor has never
# seen, where there is room to improve.

import multiprocessing

if multiprocessing.get_start_method(allow_none=True) is None:
    multiprocessing.set_start_method("fork")  # see the calibration tutorial

import time
import warnings

import matplotlib.pyplot as plt
import numpy as np
import torch
from torchrl.objectives.utils import ValueEstimators

from envs.bc import load_or_train_policy
from envs.datasets import rollout_dataset
from envs.factory import make_env, variation_seed
from envs.search import value_guided_policy
from envs.suites import suite_tasks
from torchrl_tdqc.data import load_dataset, split_by_task, to_padded_episodes
from torchrl_tdqc.modules import RecurrentSuccessPredictor
from torchrl_tdqc.objectives import TDQCLoss
from torchrl_tdqc.search import SamplingTokenPolicy
from torchrl_tdqc.training import fit_predictor

torch.set_num_threads(1)
started = time.perf_counter()

TASKS = ["reach-v3", "push-v3", "drawer-open-v3", "button-press-topdown-v3", "peg-insert-side-v3", "window-open-v3"]
MAX_STEPS = 120
td, metadata = load_dataset(rollout_dataset("mt10", tasks=TASKS, num_episodes=30, max_steps=MAX_STEPS, progress=False))
names = suite_tasks(metadata["suite"])
split = split_by_task(td, 2, unseen_fraction=0.3, train_fraction=0.6)
train, val_seen = to_padded_episodes(split.train), to_padded_episodes(split.val_seen)

torch.manual_seed(2)
predictor = RecurrentSuccessPredictor("token_probs", (4, 10), hidden_size=32)
loss = TDQCLoss(predictor, class_weights=None)
loss.make_value_estimator(ValueEstimators.TD0)
with warnings.catch_warnings():
    warnings.filterwarnings("ignore", message="No target network updater")
    fit_predictor(predictor, loss, train, val_seen, epochs=100, patience=10, lr=3e-3, batch_size=16,
                  target_update_interval=2, seed=2)
predictor.eval().requires_grad_(False)
policy, _ = load_or_train_policy()
TASK = "reach-v3"
assert names.index(TASK) in split.unseen_tasks

# %%
# The search policy
# -----------------
#
# :class:`~torchrl_tdqc.search.ValueGuidedPolicy` is a TensorDict module that acts like the
# policy it wraps. At each step:
#
# 1. the policy acts greedily and the predictor scores the step;
# 2. if a ``threshold`` is set and the predicted failure ``1 - f(h_t)`` is at most the
#    threshold, the greedy action is executed (no search);
# 3. otherwise ``M`` token vectors are sampled at temperature 1.5, each is tried one step ahead
#    through a ``lookahead(td, actions) -> next observations`` callable, the policy is queried
#    greedily at each next observation, the predictor (advanced from a *copy* of its recurrent
#    state) scores each candidate's next step, and the best candidate is executed.
#
# The library never touches a simulator: :func:`envs.search.value_guided_policy` supplies the
# MetaWorld lookahead, an exact save/step/restore of the MuJoCo state that leaves the env and
# its counters untouched. Each searched step costs ``M`` extra simulator steps (and ``M``
# policy and predictor forwards, batched); the policy writes ``"searched"`` and
# ``"extra_sim_steps"`` so the cost can be read off the rollout.
#
# This tutorial runs the paper's one-step search. On this benchmark it loses to greedy: after
# one step every guide rates the candidates within about 0.004 of each other, so the argmax is
# noise. ``trainers/action_search.py`` therefore defaults to ``depth=80`` (each candidate, then
# 79 greedy steps, run for all candidates in lockstep; a lookahead that reaches success scores
# 1, one that ends without it 0), ``search_every=10`` and
# ``search_until_step=60``, ``include_greedy=True`` with ``margin=0.01`` (leave the greedy
# action only for a candidate rated more than 0.01 above it) and ``dedupe=True``; all are
# keyword arguments of :func:`envs.search.value_guided_policy`. With them RNN-TDQC-guided search
# beats greedy by 15.6 points on the unseen tasks (the *Results* page has the measurements).
#
# The baselines, with the same outputs (:class:`~torchrl_tdqc.search.SamplingTokenPolicy`):
# the greedy policy, and sampling at temperature 1.5 without search, to tell the effect of
# the *selection* from that of the added randomness.

M, TEMPERATURE, NUM_EPISODES = 10, 1.5, 6


def make_actor(method: str, env, generator: torch.Generator):
    if method == "greedy":
        return SamplingTokenPolicy(policy=policy)
    if method == "temperature 1.5":
        return SamplingTokenPolicy(policy=policy, temperature=TEMPERATURE, generator=generator)
    threshold = None if method == "RNN-TDQC guided" else float(method.rsplit(" ", 1)[-1])
    return value_guided_policy(env, policy, predictor, num_candidates=M, temperature=TEMPERATURE,
                               threshold=threshold, generator=generator)


@torch.no_grad()
def evaluate(method: str) -> dict[str, float]:
    """The same NUM_EPISODES seeded variations of TASK, played with ``method``."""
    successes, extra, searched, steps = [], [], [], []
    generator = torch.Generator().manual_seed(0)
    for episode in range(NUM_EPISODES):
        env = make_env(TASK, variation_seed(5000, TASK, episode), max_steps=MAX_STEPS)
        env.append_transform(predictor.make_tensordict_primer())
        rollout = env.rollout(MAX_STEPS, make_actor(method, env, generator), break_when_any_done=True)
        env.close()
        successes.append(float(rollout["next", "success"].max() > 0))
        extra.append(int(rollout["extra_sim_steps"].sum()))
        searched.append(int(rollout["searched"].sum()))
        steps.append(rollout.batch_size[0])
    return dict(success=np.mean(successes), extra_sim_steps=np.mean(extra),
                searched=np.sum(searched) / np.sum(steps), length=np.mean(steps))


METHODS = ["greedy", "temperature 1.5", "RNN-TDQC guided", "RNN-TDQC guided, threshold 0.35", "RNN-TDQC guided, threshold 0.6"]
results = {}
for method in METHODS:
    tick = time.perf_counter()
    results[method] = evaluate(method)
    r = results[method]
    print(f"{method:32s} success {r['success']:.2f}  extra sim steps/episode {r['extra_sim_steps']:6.0f}  "
          f"searched {100 * r['searched']:3.0f} % of steps  length {r['length']:5.1f}  "
          f"({time.perf_counter() - tick:.0f} s)")

# %%
# What it costs
# -------------
#
# Success against compute: the greedy policy and plain sampling cost nothing extra; full
# search costs ``M`` simulator steps at *every* step; with a threshold the predictor decides
# when the search is worth it, and spends the compute where the predicted failure is high.
# The threshold is a failure *level*, so it only means something on a calibrated scale: on a
# task where the policy mostly fails, a calibrated predictor says so at most steps, and the
# paper's 0.35 searches nearly everywhere (the "searched" column above); a higher threshold
# keeps the search for the steps that look worst. On a real robot the "simulator step" is a
# world-model or learned-dynamics call, and the trade-off is the same.

fig, ax = plt.subplots(figsize=(6.4, 4.0))
for method, marker in zip(METHODS, "sDooo"):
    r = results[method]
    ax.scatter(r["extra_sim_steps"], r["success"], marker=marker, s=60, label=method)
ax.set_xlabel("extra simulator steps per episode (lookahead)")
ax.set_ylabel(f"success rate ({NUM_EPISODES} episodes)")
ax.set_title(f"Unseen task {TASK}, M = {M}, temperature {TEMPERATURE:g}")
ax.set_ylim(-0.05, 1.05)
ax.grid(alpha=0.3)
ax.legend(fontsize="small")
fig.tight_layout()

# %%
# Six episodes of one task are a smoke test, not a measurement: a success rate over six
# episodes moves in steps of 1/6, and the search is random (the candidates are sampled). The
# paper reports +13 % absolute success on three unseen LIBERO-10 tasks with ``M = 10``;
# ``python trainers/action_search.py`` runs the MetaWorld version over several seeds and
# tasks and reports mean and standard error, against the extra simulator steps.

# %%
# Without a simulator: a Q-guide
# ------------------------------
#
# Everything above scores a candidate through the state it leads to, so it needs a simulator
# to get there; a real robot has none. An *action-conditioned* success predictor
# :class:`~torchrl_tdqc.modules.RecurrentQGuide` estimates Q(h_t, a) = P(success | history,
# take ``a`` now) directly: a recurrent summary of the history (here the token probabilities)
# and an embedding of the candidate's token ids go through one head. With
# ``selection="q"``, :class:`~torchrl_tdqc.search.ValueGuidedPolicy` scores the ``M``
# candidates of a step with it, in one batched call on copies of the current history, and
# takes **zero** simulator steps (no ``lookahead`` is needed, and one given is never called).
# The ``threshold`` keeps its meaning: search where the predicted failure of the greedy action,
# ``1 - Q(h_t, a_greedy)`` (or ``1 - f(h_t)`` of a ``predictor``, if one is given), is high.
#
# It trains with the same :class:`~torchrl_tdqc.objectives.TDQCLoss`, told where the guide
# writes its value: the loss runs the guide over each episode with the actions actually
# taken, so the TD(0) target of step ``t`` is ``Q(h_{t+1}, a_{t+1})`` (SARSA: through the
# next *taken* action) and the success label at the last step. Its fixed point is the value of
# the policy that collected the rollouts, so a useful Q-guide needs rollouts with off-greedy
# actions: collect them with ``rollout_dataset(..., diversity=ActionDiversity(share=0.5,
# step_prob=0.1))`` (:mod:`envs.diversity`). The rollouts of this tutorial are greedy, so the
# guide below has never seen another action: the cell shows the calls, it measures nothing.

from torchrl_tdqc.modules import RecurrentQGuide
from torchrl_tdqc.search import ValueGuidedPolicy
from torchrl_tdqc.training import predict_padded, stepwise_brier

torch.manual_seed(2)
q_guide = RecurrentQGuide(history_shape=tuple(train["token_probs"].shape[2:]), action_shape=(1, policy.action_dim),
                          num_tokens=policy.vocab_size, hidden_size=32)  # reads ("vla_action", "tokens") [1, D]
q_loss = TDQCLoss(q_guide, class_weights=None)
q_loss.set_keys(value="state_action_value", value_logits="state_action_value_logits")
with warnings.catch_warnings():
    warnings.filterwarnings("ignore", message="No target network updater")
    fit_predictor(q_guide, q_loss, train, val_seen, epochs=30, patience=5, lr=3e-3, batch_size=16,
                  target_update_interval=2, seed=2,
                  # the Brier of Q(h_t, a_t) at the taken actions against the label
                  val_score=lambda net, padded: stepwise_brier(
                      predict_padded(net, padded, out_key="state_action_value"), padded))
q_guide.eval().requires_grad_(False)

env = make_env(TASK, variation_seed(5000, TASK, 0), max_steps=MAX_STEPS)
env.append_transform(q_guide.make_tensordict_primer())  # the guide's recurrent state rides in the rollout
q_search = ValueGuidedPolicy(policy=policy, q_guide=q_guide, selection="q", num_candidates=M,
                             temperature=TEMPERATURE, threshold=0.6, generator=torch.Generator().manual_seed(0))
with torch.no_grad():
    rollout = env.rollout(MAX_STEPS, q_search, break_when_any_done=True)
env.close()
print(f"Q-guided, no simulator: success {float(rollout['next', 'success'].max() > 0):.0f}  "
      f"extra sim steps {int(rollout['extra_sim_steps'].sum())}  "
      f"searched {int(rollout['searched'].sum())} of {rollout.batch_size[0]} steps")

print(f"tutorial ran in {time.perf_counter() - started:.0f} s")
