"""UniVLA rollouts (LIBERO): ``env_records/`` + ``policy_records/``.

Env records are named ``{task}_ep{e}_succ{0|1}.pkl``; each policy record
(``{NNNNNN}_meta.pkl``) holds ``hidden_states`` ``[N_tok, 4096]`` (zero rows are padding, left
out of the mean), ``probs`` ``[N_tok]`` (the chosen tokens' probabilities), ``top_k_probs``
``[N_tok, K]`` and ``actions`` ``[horizon, A]``. See
:mod:`torchrl_tdqc.data.importers.records` for the matching of records to episodes.
"""
from __future__ import annotations

import os
from typing import Any

from torchrl_tdqc.data.importers._common import ImportSummary
from torchrl_tdqc.data.importers.records import UNIVLA, import_records

__all__ = ["import_univla"]


def import_univla(src: str | os.PathLike, out: str | os.PathLike, **options: Any) -> ImportSummary:
    """UniVLA rollouts; ``options``: those of :func:`~torchrl_tdqc.data.importers.records.import_records`.
    ``"token_entropy"`` is the entropy of the stored top-k probabilities (the rest of the
    vocabulary is not recorded)."""
    return import_records(src, out, layout=UNIVLA, **options)
