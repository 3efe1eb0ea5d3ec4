"""Success predictors as TensorDict modules: each writes ``"state_value"`` = P(success) in (0, 1).

The action-conditioned :class:`RecurrentQGuide` writes ``"state_action_value"`` = P(success |
history, action) instead, for the simulator-free search (``ValueGuidedPolicy(selection="q")``).
"""
from torchrl_tdqc.modules.gru import BPTTGRU
from torchrl_tdqc.modules.heads import ValueHead, start_head_at, value_support
from torchrl_tdqc.modules.joined import JoinedInputs, join_signals
from torchrl_tdqc.modules.level import TaskLevelShift
from torchrl_tdqc.modules.mlp import MLPSuccessPredictor
from torchrl_tdqc.modules.q_guide import RecurrentQGuide
from torchrl_tdqc.modules.recurrent import RecurrentSuccessPredictor
from torchrl_tdqc.modules.summaries import RunningSummaries, action_statistics, running_summaries
from torchrl_tdqc.modules.static import STATIC_SCORES, StaticSuccessScorer, static_uncertainty
from torchrl_tdqc.modules.vla import TokenSignals, VLATokenSignals, check_token_vla, token_signals

__all__ = [
    "BPTTGRU",
    "JoinedInputs",
    "MLPSuccessPredictor",
    "RecurrentQGuide",
    "RecurrentSuccessPredictor",
    "RunningSummaries",
    "STATIC_SCORES",
    "StaticSuccessScorer",
    "TaskLevelShift",
    "TokenSignals",
    "VLATokenSignals",
    "ValueHead",
    "action_statistics",
    "check_token_vla",
    "join_signals",
    "running_summaries",
    "start_head_at",
    "static_uncertainty",
    "token_signals",
    "value_support",
]
