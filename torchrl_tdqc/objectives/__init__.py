"""TorchRL losses: TDQC (TD(0), TD(lambda), Monte-Carlo, categorical) and SAFE-MLP's cumulative loss."""
from torchrl_tdqc.objectives.hl_gauss import hl_gauss_projection
from torchrl_tdqc.objectives.safe import SafeCumulativeLoss, cumulative_failure_score
from torchrl_tdqc.objectives.tdqc import TDQCLoss
from torchrl_tdqc.objectives.weights import masked_mean, rollout_class_weights

__all__ = [
    "SafeCumulativeLoss",
    "TDQCLoss",
    "cumulative_failure_score",
    "hl_gauss_projection",
    "masked_mean",
    "rollout_class_weights",
]
