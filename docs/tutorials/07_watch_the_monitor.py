"""
Watch the monitor work
======================

**What you will learn**

* how to play a MetaWorld episode of the token policy with an
  :class:`~torchrl_tdqc.conformal.EarlyStoppingMonitor` stepping inside the TorchRL rollout,
  and render it off-screen;
* how to draw each rendered step beside the live success probability, the conformal
  threshold, the alarm step and the true outcome, and write the frames as a GIF (and an MP4);
* that the curve in the frames is the monitor's own reading, step by step.

``python trainers/watch_episode.py`` does the same from a config (the first success and the
first failure among new variations of one task, picked by outcome alone, side by side, and the
video in the run's wandb log). Its default trains the predictor on 58 push-v3 episodes (96 a
task, about 5 minutes on two CPU cores from an empty cache): in the README's GIF the failure's
P(success) sinks to about 0.2 and the monitor alarms at step 77 of 150, while the success never
crosses the threshold. Rendering needs the system library ``libosmesa6``
(``apt-get install libosmesa6``) and ``MUJOCO_GL=osmesa`` before MuJoCo is first imported:
:func:`envs.offscreen.use_osmesa` sets it where the library exists (the docs configuration
calls it). Without it this page plots the curve alone. This page's configuration is smaller:
it takes about a minute on two CPU cores once the dataset is cached (the calibration
experiment's CI dataset, built first when missing).
"""

# %%
# Setup
# -----
# The collectors that build a missing dataset fork (as in the calibration tutorial); the
# off-screen backend must be chosen before MuJoCo's first import.

import multiprocessing

if multiprocessing.get_start_method(allow_none=True) is None:
    multiprocessing.set_start_method("fork")

from envs.offscreen import rendering_available, use_osmesa

use_osmesa()

import contextlib
import io
import sys
import tempfile
import time
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import torch

from envs.bc import BCConfig, load_or_train_policy
from envs.datasets import rollout_dataset
from envs.factory import variation_seed
from envs.watch import draw_frames, play_episode, write_video
from torchrl_tdqc.conformal import EarlyStoppingMonitor, FunctionalConformalBand, min_calibration_size
from torchrl_tdqc.data import load_dataset, split_by_task, to_padded_episodes
from torchrl_tdqc.modules import RecurrentSuccessPredictor
from torchrl_tdqc.objectives import TDQCLoss
from torchrl_tdqc.training import fit_predictor, predict_padded

torch.set_num_threads(1)
started = time.perf_counter()
RENDERING, WHY = rendering_available()
print("off-screen rendering:", "yes" if RENDERING else f"no ({WHY})")

# %%
# Policy, data and a small predictor
# ----------------------------------
# The token policy and its labelled rollouts on two MT10 tasks (16 episodes each, the
# calibration experiment's CI dataset), then an RNN-TDQC predictor on the policy's top-10
# token probabilities, trained on the seen task's training episodes. It is tiny and its data
# are few (10 training episodes): expect a curve that moves little, and perhaps no alarm. The
# script's default trains on 58 episodes of the watched task, enough for P(success) to fall on
# a failure and cross the band; the default run of ``offline_calibrate`` trains on far more.

quiet = contextlib.nullcontext() if sys.stderr.isatty() else contextlib.redirect_stderr(io.StringIO())
with quiet:
    path = rollout_dataset("mt10", tasks=["push-v3", "peg-insert-side-v3"], num_episodes=16, max_steps=150,
                           progress=False)
td, metadata = load_dataset(path)
with quiet:  # the policy that collected the dataset (cached with it)
    policy, _ = load_or_train_policy(BCConfig(**metadata["bc_config"]))
split = split_by_task(td, 1, unseen_fraction=0.3, train_fraction=0.6)
train, val_seen = to_padded_episodes(split.train), to_padded_episodes(split.val_seen)
torch.manual_seed(0)
predictor = RecurrentSuccessPredictor("token_probs", (4, 10), hidden_size=16)
fit_predictor(predictor, TDQCLoss(predictor, class_weights=None), train, val_seen, epochs=15, lr=3e-3,
              batch_size=8, patience=None, seed=0)
predictor.eval()

# %%
# The band and the monitor
# ------------------------
# A functional conformal band on the failure score of the successful episodes the predictor
# was not trained on; the monitor alarms at the first step where ``1 - P(success)`` exceeds
# it, i.e. where ``P(success)`` falls below ``1 - delta_t``. The band's second half needs
# :func:`~torchrl_tdqc.conformal.min_calibration_size` successes for a level ``alpha``; this
# small dataset has only a handful (how many depends on the CPU that behaviour-cloned the
# policy), so it takes ``alpha = 0.2`` where they suffice and the smallest of 0.25, 0.3, 0.4
# that they allow otherwise.

calibration = to_padded_episodes(torch.cat([split.val_seen, split.unseen]))
successes = int(calibration["success"][:, 0].sum())
ALPHA = next(a for a in (0.2, 0.25, 0.3, 0.4)
             if FunctionalConformalBand(a).split_sizes(successes)[1] >= min_calibration_size(a))
print(f"{successes} successful calibration episodes: alpha = {ALPHA}")
failure = 1 - predict_padded(predictor, calibration)
band = FunctionalConformalBand(ALPHA, seed=0).fit(failure, calibration["mask"],
                                                  success=calibration["success"][:, 0].reshape(-1))
monitor = EarlyStoppingMonitor(predictor=predictor, band=band)

# %%
# A monitored, rendered episode
# -----------------------------
# :func:`envs.watch.play_episode` makes the task's env for one seeded variation (one the
# dataset never played), adds the monitor's primer (the GRU state travels from step to step),
# and runs ``env.rollout`` with the greedy policy followed by the monitor, rendering the
# scene every third step. The episode holds the monitor's ``"state_value"``, ``"band"`` and
# ``"stop"`` at every step.

variation = variation_seed(5001, "push-v3", 0)
episode = play_episode(policy, monitor, "push-v3", variation, max_steps=60, render=RENDERING, size=128,
                       frame_every=3)
print(f"push-v3 variation {variation}: {'success' if episode.success else 'failure'} after "
      f"{len(episode.success_prob)} steps; first alarm at step {episode.alarm_step}")

# %%
# Frames and the GIF
# ------------------
# :func:`envs.watch.draw_frames` draws one frame per rendered step (and the last step), and
# returns the values its curves hold, read back from the plot: they are the monitor's.

out = Path(tempfile.mkdtemp())
Path("figures").mkdir(exist_ok=True)
if RENDERING:
    video = draw_frames([episode], title=f"RNN-TDQC monitor, alpha = {ALPHA}")
    assert np.array_equal(video.plotted[0], episode.success_prob)
    written = write_video(video, out / "watch", fps=8)
    print(f"{video.frames.shape[0]} frames of {video.frames.shape[2]} x {video.frames.shape[1]} pixels:",
          ", ".join(f"{p.name} ({p.stat().st_size // 1024} KB)" for p in written))
    plt.imsave("figures/watch_last_frame.png", video.frames[-1])
else:  # no off-screen OpenGL here: the curve alone
    fig, ax = plt.subplots(figsize=(5, 2.5))
    ax.plot(episode.success_prob, label="P(success)")
    ax.plot(1 - episode.band, "--", color="gray", label="threshold 1 - delta_t")
    ax.set(xlabel="step", ylim=(0, 1))
    ax.legend()
    fig.savefig("figures/watch_curve.png", dpi=100, bbox_inches="tight")
    plt.close(fig)
print(f"tutorial ran in {time.perf_counter() - started:.0f} s")
