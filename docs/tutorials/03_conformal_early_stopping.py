"""
Early stopping with a functional conformal band
===============================================

**What you will learn**

* how to turn a calibrated success predictor into an *alarm* with a guarantee: a
  one-sided functional conformal band on the failure score
  (:class:`~torchrl_tdqc.conformal.FunctionalConformalBand`);
* how to run the predictor and the band step by step inside a TorchRL rollout
  (:class:`~torchrl_tdqc.conformal.EarlyStoppingMonitor`) and stop an episode early;
* how the detection rates on unseen tasks move with the miscoverage level ``alpha``.

It reuses the labelled MetaWorld rollouts of the :ref:`calibration tutorial <sphx_glr_auto_tutorials_02_metaworld_calibration.py>` (built on the first run,
then read from the cache) and runs in about a minute.
"""

# %%
# Setup, data and a calibrator
# ----------------------------
#
# As in the :ref:`calibration tutorial <sphx_glr_auto_tutorials_02_metaworld_calibration.py>`: the cached rollouts, a task split, and RNN-TDQC trained on
# the seen tasks' token probabilities. Split seed 2 holds out ``reach`` and
# ``button-press-topdown``, so the unseen episodes have both outcomes.

import multiprocessing

if multiprocessing.get_start_method(allow_none=True) is None:
    multiprocessing.set_start_method("fork")  # see the calibration tutorial

import time
import warnings

import numpy as np
import torch
from tensordict.nn import TensorDictSequential
from torchrl.objectives.utils import ValueEstimators

from envs.bc import load_or_train_policy
from envs.datasets import rollout_dataset
from envs.factory import make_env, variation_seed
from envs.suites import suite_tasks
from torchrl_tdqc.conformal import EarlyStoppingMonitor, FunctionalConformalBand, evaluate_band, sweep_alpha
from torchrl_tdqc.data import load_dataset, split_by_task, to_padded_episodes
from torchrl_tdqc.modules import RecurrentSuccessPredictor
from torchrl_tdqc.objectives import TDQCLoss
from torchrl_tdqc.plotting import plot_detection_vs_alpha, plot_episode_band
from torchrl_tdqc.training import fit_predictor, predict_padded

torch.set_num_threads(1)
started = time.perf_counter()

TASKS = ["reach-v3", "push-v3", "drawer-open-v3", "button-press-topdown-v3", "peg-insert-side-v3", "window-open-v3"]
MAX_STEPS = 120
td, metadata = load_dataset(rollout_dataset("mt10", tasks=TASKS, num_episodes=30, max_steps=MAX_STEPS, progress=False))
names = suite_tasks(metadata["suite"])
split = split_by_task(td, 2, unseen_fraction=0.3, train_fraction=0.6)
train, val_seen, unseen = (to_padded_episodes(part) for part in (split.train, split.val_seen, split.unseen))
print("unseen tasks:", [names[k] for k in split.unseen_tasks])

torch.manual_seed(2)
predictor = RecurrentSuccessPredictor("token_probs", (4, 10), hidden_size=32)
loss = TDQCLoss(predictor, class_weights=None)
loss.make_value_estimator(ValueEstimators.TD0)
with warnings.catch_warnings():
    warnings.filterwarnings("ignore", message="No target network updater")
    fit = fit_predictor(predictor, loss, train, val_seen, epochs=100, patience=10, lr=3e-3, batch_size=16,
                        target_update_interval=2, seed=2)
predictor.eval().requires_grad_(False)
print(f"RNN-TDQC: val-seen Brier {fit.best_val:.4f} (epoch {fit.best_epoch})")

# %%
# The band
# --------
#
# An alarm compares the failure score ``1 - f(h_t)`` with a time-varying threshold
# ``delta_t``. The functional conformal band (the paper's appendix, after Diquigiovanni et
# al.) is fitted on the failure-score curves of *successful* calibration episodes, here the
# val-seen successes, split into two halves:
#
# * half A gives the mean curve ``mu(t)`` and a modulation ``s(t)`` (how far curves stray
#   from the mean at each step);
# * half B gives the width ``h``: the ``ceil((|B| + 1)(1 - alpha))``-th smallest
#   ``max_t (x_j(t) - mu(t)) / s(t)``.
#
# The band is ``delta_t = mu(t) + h s(t)``. For a new successful episode exchangeable with the
# calibration ones, the whole curve stays under it with probability at least ``1 - alpha``:
# the false-alarm rate is at most ``alpha``. Failures are not used to fit it; the hope is that
# their curves cross it, and early.

val_score = 1.0 - predict_padded(predictor, val_seen).numpy()
val_mask = val_seen["mask"].numpy()
val_success = val_seen["success"][:, 0, 0].numpy().astype(int)
band = FunctionalConformalBand(0.2, seed=0).fit(val_score, val_mask, val_success)
print(band, f"|A| = {band.num_fit_}, |B| = {band.num_calibration_}")

# %%
# Offline, on the unseen tasks, :func:`~torchrl_tdqc.conformal.evaluate_band` gives each
# episode's first alarm and the detection rates: TPR = failed episodes flagged, FPR =
# successful episodes flagged, and the detection time (the alarm step as a fraction of the
# episode). :func:`~torchrl_tdqc.plotting.plot_episode_band` draws one failed episode.

unseen_score = 1.0 - predict_padded(predictor, unseen).numpy()
unseen_mask = unseen["mask"].numpy()
unseen_success = unseen["success"][:, 0, 0].numpy().astype(int)
unseen_task = unseen["task_id"][:, 0].numpy()
with warnings.catch_warnings():
    warnings.simplefilter("ignore", UserWarning)  # a task with one outcome has nan for the other's rate
    alarm, rates = evaluate_band(band, unseen_score, unseen_mask, unseen_success, unseen_task)
print(f"alpha = 0.2 on unseen tasks: TPR {rates.tpr:.2f}, FPR {rates.fpr:.2f}, "
      f"mean detection time {rates.mean_detection_time:.2f} of the episode")
for k, per_task in rates.per_task.items():
    print(f"  {names[k]:24s} {per_task.num_failures:2d} failures, TPR {per_task.tpr:.2f}; "
          f"{per_task.num_successes:2d} successes, FPR {per_task.fpr:.2f}")
failed = int(np.flatnonzero(unseen_success == 0)[0])
length = int(unseen_mask[failed].sum())
plot_episode_band(unseen_score[failed, :length], band, "figures/unseen_failure.png", success=False,
                  title=f"An unseen {names[int(unseen['task_id'][failed, 0])]} failure, alpha = 0.2")

# %%
# The band is not flat. Once most successful calibration episodes are over (they end at
# their first success), ``mu(t)`` and ``s(t)`` come from the few long successes, and the band
# closes in: an episode still running then, with a failure score that keeps rising, is
# flagged. Time is part of the history, so this is information the alarm may use, but it is
# also why the detection time is often late in the episode.
#
# Inside a rollout
# ----------------
#
# :class:`~torchrl_tdqc.conformal.EarlyStoppingMonitor` wraps the predictor and the band as a
# TensorDict module that writes ``"failure_score"``, ``"band"`` (``delta_t`` at the current
# ``"step_count"``) and ``"stop"`` at every step. The predictor is recurrent: its hidden
# state travels through the environment like any TorchRL recurrent policy's, so the env gets
# the predictor's primer (``make_tensordict_primer``) next to the ``InitTracker`` and
# ``StepCounter`` that :func:`envs.factory.make_env` already has. The monitor reads the
# policy's ``"token_probs"``, so it runs *after* the policy.
#
# The loop below is ``env.rollout`` written out, so it can stop as soon as ``"stop"`` is
# raised: the monitor decides before the action is executed.

policy, _ = load_or_train_policy()
monitor = EarlyStoppingMonitor(predictor=predictor, band=band)
actor = TensorDictSequential(policy, monitor)
task = names[split.unseen_tasks[0]]


@torch.no_grad()
def monitored_episode(task: str, variation: int) -> tuple[int, bool, int]:
    """Plays one episode; returns (steps played, success, step of the stop or -1)."""
    env = make_env(task, variation_seed(7000, task, variation), max_steps=MAX_STEPS)
    env.append_transform(monitor.make_tensordict_primer())
    td = env.reset()
    try:
        for t in range(MAX_STEPS):
            td = actor(td)
            if td["stop"].item():
                return t, False, t
            td = env.step(td)
            if td["next", "done"].item():
                return t + 1, bool(td["next", "success"].item() > 0), -1
            td = env.step_mdp(td)
    finally:
        env.close()
    return MAX_STEPS, False, -1


tick = time.perf_counter()
for variation in range(4):
    steps, success, stop = monitored_episode(task, variation)
    outcome = f"stopped at step {stop}" if stop >= 0 else ("succeeded" if success else "failed, never stopped")
    print(f"{task} variation {variation}: {outcome} after {steps} steps")
print(f"4 monitored episodes in {time.perf_counter() - tick:.0f} s")

# %%
# Part of what separates the two unseen tasks is the task itself (one nearly always fails,
# the other always succeeds); the per-task rates above say how the alarm does within a task.
# And this is one split: the :ref:`calibration tutorial <sphx_glr_auto_tutorials_02_metaworld_calibration.py>` shows how much the unseen numbers move
# from one split seed to the next.
#
# A stopped episode saves the rest of its steps (a failure otherwise runs to the 120-step
# cap) and, on a robot, hands control back before damage is done. The price is the false
# alarms: successful episodes stopped by mistake.
#
# TPR and FPR against alpha
# -------------------------
#
# :func:`~torchrl_tdqc.conformal.sweep_alpha` fits one band per ``alpha`` on the same
# calibration curves and measures the rates on the unseen tasks. A larger ``alpha`` is a
# narrower band: more failures caught, more false alarms. The guarantee ``FPR <= alpha``
# holds for episodes exchangeable with the calibration ones; unseen tasks are not, so the
# dotted diagonal is where to look for the price of the distribution shift.

sweep = sweep_alpha(val_score, val_mask, unseen_score, unseen_mask, unseen_success,
                    alphas=(0.1, 0.15, 0.2, 0.25, 0.3), calibration_success=val_success, seed=0)
print(" alpha   TPR   FPR  detection time")
for a, tpr, fpr, when in zip(sweep.alphas, sweep.tpr, sweep.fpr, sweep.mean_detection_time):
    print(f"  {a:.2f}  {tpr:.2f}  {fpr:.2f}  {when:.2f}")
plot_detection_vs_alpha({"RNN-TDQC": sweep}, "figures/detection_vs_alpha.png",
                        title="Unseen tasks: TPR and FPR against alpha (split seed 2)")

# %%
# With about a dozen calibration successes per half, ``alpha = 0.05`` is out of reach: it
# needs at least 19 curves in half B (:func:`~torchrl_tdqc.conformal.min_calibration_size`),
# otherwise the finite-sample rank falls past the last curve. More calibration rollouts buy
# a smaller ``alpha``.

print(f"tutorial ran in {time.perf_counter() - started:.0f} s")
