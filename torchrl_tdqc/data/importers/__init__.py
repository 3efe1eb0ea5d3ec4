"""Importers for published VLA rollout layouts (SAFE, the TDQC authors), read safely.

Each importer streams a folder of rollouts, one episode at a time, into a dataset in the
trajectory contract (:mod:`torchrl_tdqc.data.trajectories`) with
:class:`~torchrl_tdqc.data.writer.StreamingDatasetWriter`; every pickle is read with
:func:`safe_load`, which refuses anything but tensors, arrays and builtin containers.

==============  ==========================================================  =============================
format          layout                                                      function
==============  ==========================================================  =============================
``openvla``     ``task{t}--ep{e}--succ{0|1}.csv`` + ``.pkl`` per episode    :func:`import_openvla`
``pi0fast``     ``env_records/`` + ``policy_records/`` (bfloat16 logits)    :func:`import_pi0_fast`
``pi0``         ``env_records/`` + ``policy_records/`` (``pre_velocity``)   :func:`import_pi0`
``univla``      ``env_records/`` + ``policy_records/`` (top-k probs)        :func:`import_univla`
==============  ==========================================================  =============================

An ``openvla`` folder of CSVs without pickles (SAFE's published layout) imports its token
signals without features.
"""
from __future__ import annotations

import os
from typing import Any, Callable

from torchrl_tdqc.data.importers._common import (
    FEATURE_POOLING,
    ImportedEpisode,
    ImportSummary,
    RolloutImportError,
    pool_features,
    top_k_probabilities,
)
from torchrl_tdqc.data.importers.openvla import import_openvla
from torchrl_tdqc.data.importers.pi0 import import_pi0, import_pi0_fast
from torchrl_tdqc.data.importers.records import import_records
from torchrl_tdqc.data.importers.safe_pickle import ALLOWED_GLOBALS, RestrictedUnpickler, UnsafePickleError, safe_load
from torchrl_tdqc.data.importers.univla import import_univla

__all__ = [
    "IMPORTERS",
    "import_rollouts",
    "import_openvla",
    "import_pi0",
    "import_pi0_fast",
    "import_univla",
    "import_records",
    "ImportSummary",
    "ImportedEpisode",
    "RolloutImportError",
    "FEATURE_POOLING",
    "pool_features",
    "top_k_probabilities",
    "safe_load",
    "RestrictedUnpickler",
    "UnsafePickleError",
    "ALLOWED_GLOBALS",
]

#: ``format -> importer``.
IMPORTERS: dict[str, Callable[..., ImportSummary]] = {
    "openvla": import_openvla,
    "pi0fast": import_pi0_fast,
    "pi0": import_pi0,
    "univla": import_univla,
}


def import_rollouts(format: str, src: str | os.PathLike, out: str | os.PathLike, **options: Any) -> ImportSummary:
    """Imports the rollouts at ``src`` (layout ``format``, a key of :data:`IMPORTERS`) into ``out``."""
    if format not in IMPORTERS:
        raise ValueError(f"format={format!r}; expected one of {sorted(IMPORTERS)}")
    return IMPORTERS[format](src, out, **options)
