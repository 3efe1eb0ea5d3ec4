"""Import published VLA rollouts (OpenVLA, pi0 / pi0-FAST, UniVLA) into a calibration dataset.

    python trainers/import_rollouts.py format=openvla src=rollouts/libero_10 out=datasets/openvla-libero10
    python trainers/import_rollouts.py format=pi0fast src=rollouts/pi0fast-libero_10 out=datasets/pi0fast features=flat
    python trainers/import_rollouts.py format=univla src=rollouts/univla on_error=skip
    python trainers/offline_calibrate.py dataset=path dataset.path=datasets/openvla-libero10

Every pickle is read with a restricted unpickler (tensors, arrays and builtin containers only:
a file that asks for anything else is refused, and nothing in it runs; nothing in it may declare
more bytes than the file holds, or ``max_bytes``). Episodes stream one at a
time into the dataset, which appears at ``out`` only once complete and valid. At the end a
per-task summary: episodes, success rate, length range (and the skipped episodes).
"""
from __future__ import annotations

import time

import torch
from omegaconf import DictConfig

from torchrl_tdqc.data.importers import import_rollouts
from torchrl_tdqc.experiment.cli import hydra_cli


def run(cfg: DictConfig):
    """Imports ``cfg.src`` into ``cfg.out``; returns the :class:`~torchrl_tdqc.data.importers.ImportSummary`."""
    torch.set_num_threads(1)
    start = time.perf_counter()
    options = dict(features=str(cfg.features), top_k_kind=str(cfg.top_k_kind), top_k_logits=str(cfg.top_k_logits),
                   on_error=str(cfg.on_error), max_bytes=cfg.get("max_bytes"), progress=bool(cfg.progress))
    if cfg.format != "openvla":
        options.update(match=str(cfg.match), feature_key=cfg.feature_key, full_length_only=bool(cfg.full_length_only))
    elif cfg.feature_key is not None or cfg.match != "order" or cfg.full_length_only:
        raise ValueError("feature_key, match and full_length_only apply to the env_records/policy_records formats "
                         "(pi0, pi0fast, univla), not to format=openvla")
    summary = import_rollouts(str(cfg.format), str(cfg.src), str(cfg.out), **options)
    print(summary.table())
    print(f"[import_rollouts] wrote {summary.path} ({time.perf_counter() - start:.1f} s); calibrate with\n"
          f"  python trainers/offline_calibrate.py dataset=path dataset.path={summary.path}", flush=True)
    return summary


@hydra_cli(config_name="import_rollouts")
def main(cfg: DictConfig) -> None:
    run(cfg)


if __name__ == "__main__":
    main()
