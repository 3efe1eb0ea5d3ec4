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

from torchrl_tdqc.experiment.signals import ACTION_SIGNALS, TOKEN_SIGNALS, EpisodeSignal

__all__ = ["STATE_SIGNALS", "FEATURE_SIGNALS", "ALL_SIGNALS"]

_HAND, _OBJECT, _GOAL = slice(0, 3), slice(4, 7), slice(36, 39)
_LAYOUT = {"observation": (39,)}


def _travel(part: slice):
    def reduce(steps: Mapping[str, np.ndarray]) -> float:
        obs = steps["observation"]
        return float(np.linalg.norm(obs[-1, part] - obs[0, part]))

    return reduce


def _object_progress(steps: Mapping[str, np.ndarray]) -> float:
    obs = steps["observation"]
    start = np.linalg.norm(obs[0, _OBJECT] - obs[0, _GOAL])
    end = np.linalg.norm(obs[-1, _OBJECT] - obs[-1, _GOAL])
    return float(start - end)


def _object_goal_distance(steps: Mapping[str, np.ndarray]) -> float:
    obs = steps["observation"]
    return float(np.linalg.norm(obs[-1, _OBJECT] - obs[-1, _GOAL]))


def _hand_object_distance(steps: Mapping[str, np.ndarray]) -> float:
    obs = steps["observation"]
    return float(np.linalg.norm(obs[-1, _HAND] - obs[-1, _OBJECT]))


#: Task progress in MetaWorld's observed state (needs the state, not the policy).
STATE_SIGNALS: tuple[EpisodeSignal, ...] = (
    EpisodeSignal("object_progress", "how much closer the object came to the goal", ("observation",),
                  _object_progress, "state", _LAYOUT),
    EpisodeSignal("object_travel", "how far the object moved", ("observation",), _travel(_OBJECT), "state", _LAYOUT),
    EpisodeSignal("hand_travel", "how far the hand moved", ("observation",), _travel(_HAND), "state", _LAYOUT),
    EpisodeSignal("object_goal_distance", "object-to-goal distance at the window's end", ("observation",),
                  _object_goal_distance, "state", _LAYOUT),
    EpisodeSignal("hand_object_distance", "hand-to-object distance at the window's end", ("observation",),
                  _hand_object_distance, "state", _LAYOUT),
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
