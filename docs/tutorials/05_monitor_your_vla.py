"""
Monitor and steer your TorchRL VLA
==================================

**What you will learn**

* how any token-head TorchRL VLA (:class:`~torchrl.modules.vla.VLAWrapperBase`; here
  TorchRL's own ``TinyVLA``, no downloaded weights) gives the success predictors their
  inputs: :class:`~torchrl_tdqc.modules.VLATokenSignals` turns its logits into top-k
  token probabilities, entropies and chosen-token probabilities;
* how to collect labelled rollouts with a TorchRL collector, TorchRL's
  :class:`~torchrl.envs.transforms.SuccessReward` giving the sparse terminal reward, and
  store them in the library's dataset contract;
* how to train a recurrent predictor with :class:`~torchrl_tdqc.objectives.TDQCLoss`,
  monitor the VLA online with :class:`~torchrl_tdqc.conformal.EarlyStoppingMonitor`, and
  steer it with :class:`~torchrl_tdqc.search.ValueGuidedPolicy` and an exact lookahead.

The environment is :class:`~torchrl_tdqc.data.synthetic_env.GoalImageEnv`: a point must
reach a goal, seen on a 16 x 16 camera image and in a 4-d state, with a language
instruction, in TorchRL's VLA schema. It runs in well under a minute on a CPU.
"""

# %%
# A token-head VLA in a VLA-schema env
# ------------------------------------
#
# ``TinyVLA`` with a token head emits, for each of the 2 action dimensions, a categorical
# over 256 bins (TorchRL's :class:`~torchrl.data.vla.UniformActionTokenizer`, the
# RT-2/OpenVLA scheme), with chunk size 1. ``return_logits=True`` writes
# ``("vla_action", "logits")``, which is all the monitor needs from the model.

import time

import numpy as np
import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.collectors import Collector
from torchrl.data.vla import UniformActionTokenizer, validate_vla_tensordict
from torchrl.envs import Compose, InitTracker, StepCounter, TransformedEnv
from torchrl.envs.transforms import SuccessReward
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules.vla import TinyVLA

from torchrl_tdqc.conformal import EarlyStoppingMonitor, FunctionalConformalBand
from torchrl_tdqc.data import build_dataset, load_dataset, save_dataset, to_padded_episodes
from torchrl_tdqc.data.synthetic_env import GoalImageEnv
from torchrl_tdqc.modules import RecurrentSuccessPredictor, VLATokenSignals
from torchrl_tdqc.objectives import TDQCLoss
from torchrl_tdqc.search import ValueGuidedPolicy
from torchrl_tdqc.training import fit_predictor, predict_padded

torch.set_num_threads(1)
started = time.perf_counter()
MAX_STEPS = 15


def make_env(*transforms, seed=0):
    """GoalImageEnv with the sparse success reward, a step counter and episode starts."""
    env = TransformedEnv(
        GoalImageEnv(max_steps=MAX_STEPS), Compose(SuccessReward(success_key="success"), StepCounter(), InitTracker(), *transforms)
    )
    env.set_seed(seed)
    return env


torch.manual_seed(0)
vla = TinyVLA(
    action_dim=2, chunk_size=1, action_head="tokens", vocab_size=256, output_mode="both",
    action_tokenizer=UniformActionTokenizer(256, low=-1.0, high=1.0), return_logits=True, hidden_dim=32,
)
env = make_env()
signals = VLATokenSignals.from_vla(vla, top_k=10, write_action=True)
actor = TensorDictSequential(vla, signals)
step = actor(env.reset().unsqueeze(0))
print({key: tuple(step[key].shape) for key in ["token_probs", "token_entropy", "chosen_token_probs", "action"]})
print("VLA schema issues:", validate_vla_tensordict(step))

# %%
# Labelled rollouts
# -----------------
#
# A TorchRL collector samples the VLA (its default exploration type is ``RANDOM``; the
# VLA reads it, no temperature attribute is toggled). ``SuccessReward`` overwrites the
# env's dense shaping reward with the success flag; the episode ends at its first
# success, so the reward is exactly the dataset contract's terminal label. The full
# logits (256 floats per dimension and step) are dropped before storing: the top-k
# probabilities summarise them.

collector = Collector(env, actor, frames_per_batch=2400, total_frames=2400)
data = next(iter(collector)).exclude(("vla_action", "logits"))
collector.shutdown()
ends = data["next", "done"].squeeze(-1).nonzero().squeeze(-1).tolist()
episodes = [data[a : b + 1] for a, b in zip([0] + [e + 1 for e in ends[:-1]], ends)]
labels = [float(ep["next", "success"][-1]) for ep in episodes]
keep = [("observation", "state"), "token_probs", "token_entropy", "chosen_token_probs"]
episodes = [ep.select(*keep).set("task_id", torch.zeros(len(ep), dtype=torch.long)) for ep in episodes]
dataset = build_dataset(episodes, labels=labels)
assert torch.equal(data["next", "reward"][: len(dataset)], dataset["next", "reward"])  # SuccessReward = contract
path = save_dataset(dataset, "/tmp/torchrl_tdqc-tinyvla-rollouts", {"tasks": ["reach the goal"]})
dataset, _ = load_dataset(path)
print(f"{len(episodes)} episodes, success rate {np.mean(labels):.2f}")

# %%
# A TDQC predictor
# ----------------
#
# Two recurrent predictors trained with TD(0) (``TDQCLoss``) on the first 60% of the
# episodes, scored on the rest: a black-box one on the VLA's token probabilities and one
# on the state. This TinyVLA is untrained, so its confidence says little about where the
# goal is; the state (point and goal) does.

padded = to_padded_episodes(dataset)
n = padded.batch_size[0]
train, test = padded[: int(0.6 * n)], padded[int(0.6 * n) :]
mask, label = test["mask"], test["success"].squeeze(-1)
base_rate = float(train["success"][:, 0].mean())
print(f"base-rate Brier: {float(((base_rate - label) ** 2)[mask].mean()):.3f}")
predictors = {}
for name, key, shape in [("token probs", "token_probs", (2, 10)), ("state", ("observation", "state"), (4,))]:
    torch.manual_seed(0)
    predictor = RecurrentSuccessPredictor(key, shape, hidden_size=16)
    fit_predictor(predictor, TDQCLoss(predictor, class_weights=None), train, test, epochs=30, lr=3e-3,
                  batch_size=16, patience=None, seed=0)
    score = predict_padded(predictor, test)
    print(f"RNN-TDQC on {name}: Brier {float(((score - label) ** 2)[mask].mean()):.3f}")
    predictors[name] = predictor.eval()

# %%
# Online monitoring inside a rollout
# ----------------------------------
#
# A functional conformal band on the failure score of the successful held-out episodes
# (``alpha = 0.2``; they also served as the predictor's validation set, a shortcut of
# this small example), then the monitor runs after the VLA and its signals, step by step,
# on new episodes, its GRU state carried by the env's primer.

predictor = predictors["state"]
failure = 1 - predict_padded(predictor, test)
band = FunctionalConformalBand(0.2, seed=0).fit(failure, mask, success=test["success"][:, 0, 0])
monitor = EarlyStoppingMonitor(predictor=predictor, band=band)
monitored_env = make_env(monitor.make_tensordict_primer(), seed=1)
with set_exploration_type(ExplorationType.RANDOM), torch.no_grad():
    for episode in range(4):
        rollout = monitored_env.rollout(MAX_STEPS, TensorDictSequential(vla, signals, monitor))
        stops = rollout["stop"].squeeze(-1).nonzero().squeeze(-1).tolist()
        print(f"episode {episode}: success {bool(rollout['next', 'success'][-1])}, "
              f"first alarm at step {stops[0] if stops else None} of {rollout.batch_size[0]}")

# %%
# Steering with an exact lookahead
# --------------------------------
#
# ``ValueGuidedPolicy`` takes the VLA itself: at each step it samples 8 candidate token
# vectors from the VLA's logits, tries each one step ahead in the simulator
# (``GoalImageEnv.lookahead``: save, step, restore) and executes the one the predictor
# rates most likely to succeed. The greedy VLA is the reference.

guided_env, greedy_env = make_env(predictor.make_tensordict_primer(), seed=2), make_env(seed=2)
search = ValueGuidedPolicy(policy=vla, lookahead=guided_env.base_env.lookahead, predictor=predictor,
                           num_candidates=8, top_k=10, generator=torch.Generator().manual_seed(0))
with torch.no_grad():
    guided = [bool(guided_env.rollout(MAX_STEPS, search)["next", "success"][-1]) for _ in range(10)]
    greedy = [bool(greedy_env.rollout(MAX_STEPS, actor)["next", "success"][-1]) for _ in range(10)]
print(f"success over 10 episodes: greedy VLA {sum(greedy)}, value-guided {sum(guided)}")
print(f"tutorial ran in {time.perf_counter() - started:.0f} s")
