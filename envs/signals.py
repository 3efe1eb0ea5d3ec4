"""MetaWorld's state signals for the transfer study (:mod:`torchrl_tdqc.experiment.signals`).

MetaWorld v3's 39-dim observation (goal observed, as the benchmark builds its envs) is the
current frame ``[hand xyz (0:3), gripper opening (3), object xyz (4:7), object quaternion (7:11),
second object xyz (11:14), its quaternion (14:18)]``, the previous frame (18:36) and the goal
xyz (36:39). These signals read the task's progress in that state, the same way on every task:
how far the hand and the object moved and how much closer the object came to the goal. They need
no access to the policy, only to the robot's state estimate.
"""
from __future__ import annotations

from typing import Mapping

import numpy as np
import torch

from envs.progress import _HAND, PROGRESS_FEATURES, progress_distances
from torchrl_tdqc.experiment.signals import ACTION_SIGNALS, TOKEN_SIGNALS, EpisodeSignal

__all__ = ["STATE_SIGNALS", "FEATURE_SIGNALS", "ALL_SIGNALS"]

_LAYOUT = {"observation": (39,)}


def _hand_travel(steps: Mapping[str, np.ndarray]) -> float:
    obs = steps["observation"]
    return float(np.linalg.norm(obs[-1, _HAND] - obs[0, _HAND]))


def _at_window_end(feature: str):
    """The progress feature ``feature`` (in metres) of the window's last step."""
    index = PROGRESS_FEATURES.index(feature)

    def reduce(steps: Mapping[str, np.ndarray]) -> float:
        first, last = torch.tensor(np.asarray(steps["observation"])[[0, -1]])
        return float(progress_distances(last, first)[index])

    return reduce


#: Task progress in MetaWorld's observed state (needs the state, not the policy).
STATE_SIGNALS: tuple[EpisodeSignal, ...] = (
    EpisodeSignal("object_progress", "how much closer the object came to the goal", ("observation",),
                  _at_window_end("object_progress"), "state", _LAYOUT),
    EpisodeSignal("object_travel", "how far the object moved", ("observation",), _at_window_end("object_travel"),
                  "state", _LAYOUT),
    EpisodeSignal("hand_travel", "how far the hand moved", ("observation",), _hand_travel, "state", _LAYOUT),
    EpisodeSignal("object_goal_distance", "object-to-goal distance at the window's end", ("observation",),
                  _at_window_end("object_goal_distance"), "state", _LAYOUT),
    EpisodeSignal("hand_object_distance", "hand-to-object distance at the window's end", ("observation",),
                  _at_window_end("hand_object_distance"), "state", _LAYOUT),
)

#: The policy's hidden state (white box).
FEATURE_SIGNALS: tuple[EpisodeSignal, ...] = (
    EpisodeSignal("feature_change", "distance the policy's hidden features moved (last quarter vs first)",
                  ("features",), lambda s: float(np.linalg.norm(
                      s["features"][-max(1, len(s["features"]) // 4):].mean(0)
                      - s["features"][:max(1, len(s["features"]) // 4)].mean(0))), "features"),
)

#: Every signal of the study on a MetaWorld dataset.
ALL_SIGNALS: tuple[EpisodeSignal, ...] = TOKEN_SIGNALS + ACTION_SIGNALS + STATE_SIGNALS + FEATURE_SIGNALS
