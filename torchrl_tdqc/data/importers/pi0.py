"""pi0 and pi0-FAST rollouts (LIBERO, Franka/DROID): ``env_records/`` + ``policy_records/``.

Each policy record is one inference call: ``actions`` ``[10, 7]`` (the chunk), and for
pi0-FAST ``encoded`` / ``pre_logits`` / ``logits`` ``[17, 2048]`` in bfloat16 (NumPy arrays of
``ml_dtypes.bfloat16``, rebuilt here as ``torch.bfloat16`` without that package); for pi0
(flow matching) ``pre_velocity`` ``[10, 50, 1024]``. See :mod:`torchrl_tdqc.data.importers.records`
for the folder layout and how records are matched to episodes.
"""
from __future__ import annotations

import os
from typing import Any

from torchrl_tdqc.data.importers._common import ImportSummary
from torchrl_tdqc.data.importers.records import PI0, PI0_FAST, import_records

__all__ = ["import_pi0", "import_pi0_fast"]


def import_pi0_fast(src: str | os.PathLike, out: str | os.PathLike, **options: Any) -> ImportSummary:
    """pi0-FAST rollouts: features from ``pre_logits`` (``feature_key=`` to change), token
    probabilities and entropies from the softmax of ``logits``. ``options``: those of
    :func:`~torchrl_tdqc.data.importers.records.import_records` (``match="filename"`` for Franka)."""
    return import_records(src, out, layout=PI0_FAST, **options)


def import_pi0(src: str | os.PathLike, out: str | os.PathLike, **options: Any) -> ImportSummary:
    """pi0 (flow matching) rollouts: features from ``pre_velocity`` (no token probabilities:
    only white-box methods apply). ``options``: those of
    :func:`~torchrl_tdqc.data.importers.records.import_records`."""
    return import_records(src, out, layout=PI0, **options)
