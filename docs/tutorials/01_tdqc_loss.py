"""
TDQCLoss in a plain TorchRL training loop
=========================================

**What you will learn**

* what a calibration dataset looks like (the trajectory contract) and how to batch it as
  ``[B, T]`` whole episodes;
* how :class:`~torchrl_tdqc.objectives.TDQCLoss` turns a success predictor into a TorchRL
  ``LossModule`` whose targets come from TorchRL's value estimators;
* how to train it in an ordinary TorchRL loop (replay buffer, optimiser, ``HardUpdate``);
* TD(0) against the Monte-Carlo target, both judged against the *Bayes-optimal* sequential
  Brier score, which this task lets us compute exactly.

It runs on a CPU in about a minute.
"""

# %%
# A task whose answer we know
# ---------------------------
#
# :class:`~torchrl_tdqc.data.synthetic.HiddenProgressTask` is a small partially observed
# process: a hidden progress state (on track, struggling, lost) evolves as a Markov chain,
# the "policy" sees a noisy observation of it and emits action tokens, and each episode
# ends in success or failure. Because the chain is known, the exact
# ``P(success | o_0..o_t)`` of every step follows from an HMM filter: it is stored under
# ``"true_value"``. No learned predictor can have a lower sequential Brier score than that
# one, so it is the line to measure against.
#
# ``sample`` returns a flat ``[N_steps]`` TensorDict in the trajectory contract of
# :mod:`torchrl_tdqc.data` (episodes contiguous, the label on the last step's
# ``("next", "reward")``, ``"is_init"`` on the first), and
# :func:`~torchrl_tdqc.data.to_padded_episodes` turns it into ``[B, T]`` whole episodes with
# a ``"mask"`` of the real steps.

import time

import matplotlib.pyplot as plt
import torch
from torchrl.objectives import HardUpdate
from torchrl.objectives.utils import ValueEstimators

from torchrl_tdqc.data import episode_replay_buffer, to_padded_episodes
from torchrl_tdqc.data.synthetic import HiddenProgressTask
from torchrl_tdqc.metrics import sequential_brier
from torchrl_tdqc.modules import RecurrentSuccessPredictor
from torchrl_tdqc.objectives import TDQCLoss
from torchrl_tdqc.plotting import plot_brier_by_quantile
from torchrl_tdqc.training import predict_padded, stepwise_brier

torch.set_num_threads(1)  # small networks: one thread is the fastest on a shared CPU
started = time.perf_counter()

task = HiddenProgressTask(num_tasks=4)
train = to_padded_episodes(task.sample(200, seed=0))
test = to_padded_episodes(task.sample(1000, seed=2, first_episode_id=10**6))
print("padded episodes:", tuple(train.batch_size), "(episodes, longest episode)")
for key in ("features", "token_probs", "is_init", "mask", "success", ("next", "reward"), "true_value"):
    print(f"  {str(key):20s} {str(tuple(train[key].shape)):16s} {train[key].dtype}")

# %%
# 200 training episodes (a realistic calibration budget: a few hundred labelled rollouts) and
# 1000 test episodes. Two reference numbers, both on the test episodes:
#
# * the Bayes-optimal predictor, ``"true_value"`` itself;
# * the constant predictor, the training success rate at every step (what a calibrator that
#   learnt nothing about the history would say).
#
# :func:`~torchrl_tdqc.training.stepwise_brier` averages ``(f(h_t) - y)^2`` over every real
# step; it is a proper score, minimised in expectation by the true ``P(success | h_t)``.

train_rate = float(train["success"][:, 0].mean())
bayes_brier = stepwise_brier(test["true_value"].squeeze(-1), test)
constant_brier = stepwise_brier(torch.full(test.batch_size, train_rate), test)
print(f"training success rate {train_rate:.3f}")
print(f"test Brier: Bayes-optimal {bayes_brier:.4f}, constant predictor {constant_brier:.4f}")

# %%
# The predictor
# -------------
#
# :class:`~torchrl_tdqc.modules.RecurrentSuccessPredictor` is a TensorDict module: input
# projection, a TorchRL :class:`~torchrl.modules.GRUModule`, an MLP head, and a sigmoid that
# writes ``"state_value"`` = P(success) ``[..., 1]``. It reads the per-step ``"features"``
# (here the observation and the task one-hot) and ``"is_init"``, which resets its hidden
# state at the first step of an episode. The same module trains over ``[B, T]`` batches and
# runs step by step inside a collector.
#
# The loss
# --------
#
# With the label as the only reward, paid at the last step, and ``gamma = 1``, the value of
# the policy *is* P(success | h_t). :class:`~torchrl_tdqc.objectives.TDQCLoss` regresses the
# predictor on a value target produced by one of TorchRL's value estimators:
#
# * ``ValueEstimators.TD0`` (TDQC): the target of step ``t`` is a *target network*'s
#   prediction at ``t + 1``, and the label at the last step;
# * ``ValueEstimators.TD1`` (Monte-Carlo): the target of every step is the episode's label.
#   With ``loss_function="bce"`` this is the per-step binary cross-entropy of SAFE and of the
#   paper's RNN-BCE baseline; here we keep the squared error for both, so only the target
#   differs.
#
# ``class_weights=None``: the paper reweights the classes by their frequency, which moves the
# minimiser away from P(success); for a calibration study we keep the plain average.


def make_learner(estimator: ValueEstimators, seed: int = 0):
    """A fresh predictor, its loss and, for TD(0), the updater of its target network.

    TorchRL's ``HardUpdate`` copies the online parameters into the target ones every
    ``value_network_update_interval + 1`` steps: here every 10, as in the paper. The
    Monte-Carlo target never reads a network, so it needs no target copy.
    """
    torch.manual_seed(seed)
    predictor = RecurrentSuccessPredictor("features", train["features"].shape[2:], hidden_size=16)
    bootstraps = estimator != ValueEstimators.TD1
    loss = TDQCLoss(predictor, class_weights=None, delay_value=bootstraps)
    loss.make_value_estimator(estimator)  # gamma = 1 unless told otherwise
    updater = HardUpdate(loss, value_network_update_interval=9) if bootstraps else None
    return predictor, loss, updater


predictor, td_loss, _ = make_learner(ValueEstimators.TD0)
print("reads:", td_loss.in_keys)
print("value estimator:", type(td_loss.value_estimator).__name__, "gamma =", float(td_loss.value_estimator.gamma))

# %%
# The loss reads a ``[B, T]`` batch and returns a TensorDict of ``loss_*`` entries and a few
# detached diagnostics, exactly like TorchRL's own losses. ``value_targets`` shows what it
# regresses on: for TD(0), the (untrained) target network's predictions at the next step,
# and the label where the episode ends; padding gets nothing.

batch = train[:2]
batch = batch[:, : int(batch["mask"].sum(-1).max())]  # drop the padding both rows share
print({key: round(float(value), 4) for key, value in td_loss(batch).items()})
print("TD(0) targets of the first episode:", td_loss.value_targets(batch)[0, :, 0])

# %%
# A plain TorchRL training loop
# -----------------------------
#
# Nothing here is specific to this package except the loss: whole episodes sampled
# uniformly from a TorchRL replay buffer (:func:`~torchrl_tdqc.data.episode_replay_buffer`,
# Algorithm 1 of the paper), AdamW, gradient clipping, and TorchRL's
# :class:`~torchrl.objectives.HardUpdate`, which copies the online parameters into the
# target network every 10 steps. Every 50 steps we record the test Brier.
# :func:`~torchrl_tdqc.training.predict_padded` scores whole episodes in one packed
# recurrent pass (inside ``set_recurrent_mode(True)``).
#
# :func:`~torchrl_tdqc.training.fit_predictor` is this loop with early stopping on a
# validation set; here it is written out, to show where ``TDQCLoss`` plugs in.

NUM_STEPS, EVAL_EVERY = 600, 50


def train_and_track(estimator: ValueEstimators) -> tuple[torch.nn.Module, list[float]]:
    predictor, loss, updater = make_learner(estimator)
    optimizer = torch.optim.AdamW(predictor.parameters(), lr=1e-3, weight_decay=0.01)
    buffer = episode_replay_buffer(train, batch_size=32, generator=torch.Generator().manual_seed(0))
    curve = []
    for step in range(1, NUM_STEPS + 1):
        batch = buffer.sample()
        batch = batch[:, : int(batch["mask"].sum(-1).max())]  # trim the padding all rows share
        loss_td = loss(batch)
        optimizer.zero_grad()
        loss_td["loss_value"].backward()
        torch.nn.utils.clip_grad_norm_(predictor.parameters(), 1.0)
        optimizer.step()
        if updater is not None:
            updater.step()
        if step % EVAL_EVERY == 0:
            curve.append(stepwise_brier(predict_padded(predictor, test), test))
    return predictor, curve


results = {}
for name, estimator in (("TD(0) (TDQC)", ValueEstimators.TD0), ("Monte-Carlo", ValueEstimators.TD1)):
    tick = time.perf_counter()
    results[name] = train_and_track(estimator)
    curve = results[name][1]
    print(f"{name:13s} best test Brier {min(curve):.4f}, final {curve[-1]:.4f} ({time.perf_counter() - tick:.0f} s)")

# %%
# Brier against the Bayes-optimal line
# ------------------------------------
#
# Both targets have the same minimiser, P(success | h_t), but not the same variance. The
# Monte-Carlo target of an early step is the episode's 0/1 outcome, which depends on
# everything that happens later; the TD(0) target is the predictor's own, smoother, estimate
# one step ahead. With 200 episodes, the Monte-Carlo learner starts fitting the noise of the
# individual outcomes after a few hundred steps and its test Brier climbs back towards the
# constant predictor's, while TD(0) settles a few thousandths above the Bayes-optimal score.

steps = [EVAL_EVERY * (i + 1) for i in range(NUM_STEPS // EVAL_EVERY)]
fig, ax = plt.subplots(figsize=(6.4, 4.0))
for name, (_, curve) in results.items():
    ax.plot(steps, curve, marker="o", label=name)
ax.axhline(bayes_brier, color="black", label=f"Bayes-optimal ({bayes_brier:.3f})")
ax.axhline(constant_brier, color="black", linestyle=":", label=f"constant predictor ({constant_brier:.3f})")
ax.set_xlabel("gradient steps (32 episodes each)")
ax.set_ylabel("test Brier score (every step)")
ax.set_title("HiddenProgressTask, 200 training episodes, seed 0")
ax.legend(fontsize="small")
fig.tight_layout()

# %%
# The paper's view: Brier by time quantile
# ----------------------------------------
#
# The paper reads the sequential Brier score at time quantiles ``q`` of each episode
# (:func:`~torchrl_tdqc.metrics.sequential_brier`: episode ``i`` contributes its score at
# ``t = floor(q T_i)``), and at each task's shortest episode length, the *stop time*. Early
# in an episode little is known and every predictor is close to the constant one; towards
# the end the history says a lot. :func:`~torchrl_tdqc.plotting.plot_brier_by_quantile`
# draws one line per predictor (it writes a file; here under ``figures/``).

arrays = dict(
    mask=test["mask"].numpy(),
    success=test["success"][:, 0, 0].numpy().astype(int),
    task_id=test["task_id"][:, 0].numpy(),
)
quantile_brier = {
    name: sequential_brier(predict_padded(net, test).numpy(), **arrays) for name, (net, _) in results.items()
}
quantile_brier["Bayes-optimal"] = sequential_brier(test["true_value"].squeeze(-1).numpy(), **arrays)
for name, res in quantile_brier.items():
    cells = "  ".join(f"q={q:.1f}: {v:.3f}" for q, v in res.pooled.items())
    print(f"{name:13s} {cells}  | stop time: {res.stop_time:.3f}")
plot_brier_by_quantile(
    quantile_brier, "figures/brier_by_quantile.png", constant=constant_brier,
    title="Test Brier by time quantile (final weights)",
)

# %%
# Two remarks. The Brier at one quantile is not a proper score (which step is read depends on
# the episode's length, that is, on its future), so a learned predictor can dip below the
# exact value at some quantiles; the every-step Brier above is the one to trust. And these
# are the *final* weights: the Monte-Carlo learner is shown after it has overfitted.
# Early stopping on a validation set (what :func:`~torchrl_tdqc.training.fit_predictor`
# does) narrows the gap but does not close it: TD(0)'s best point is also the lower one. On
# the real benchmark (the :ref:`next tutorial <sphx_glr_auto_tutorials_02_metaworld_calibration.py>`) the same
# comparison is RNN-TDQC against RNN-BCE.

print(f"tutorial ran in {time.perf_counter() - started:.0f} s")
