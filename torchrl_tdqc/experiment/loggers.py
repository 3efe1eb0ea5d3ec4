"""TorchRL loggers for the experiment: wandb offline by default, CSV as an option.

Jobs run anywhere (a Ray worker has no logger), so they return their epoch histories and
the driver logs everything once the jobs are back: per-epoch training curves, per-seed
metrics, the tables as text.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping, Sequence

from torchrl.record.loggers import Logger, get_logger

if TYPE_CHECKING:  # the loggers need no job code at run time
    from torchrl_tdqc.experiment.jobs import JobResult

__all__ = ["LOGGER_BACKENDS", "make_logger", "log_results", "log_text"]

#: The ``logger.backend`` values a trainer config may name.
LOGGER_BACKENDS = ("wandb", "csv", "none")


def make_logger(cfg: Mapping[str, Any], run_dir: Path, exp_name: str) -> Logger | None:
    """TorchRL's ``get_logger``: ``WandbLogger`` (``offline: true`` by default), ``CSVLogger`` or ``None``.

    Everything is written under ``run_dir``: wandb's run, cache, data, config and artifact
    folders (``<run_dir>/wandb/...``), or the CSV files (``<run_dir>/logs/<exp_name>/``).

    Args:
        cfg: a ``logger`` config (``backend``, and for wandb ``project``, ``offline``).
        run_dir: the run folder.
        exp_name: the experiment name (e.g. from ``torchrl.record.loggers.generate_exp_name``).

    Examples:
        >>> import tempfile
        >>> logger = make_logger({"backend": "csv"}, Path(tempfile.mkdtemp()), exp_name="demo")
        >>> logger.log_scalar("loss", 0.5, step=0)
        >>> type(logger).__name__, make_logger({"backend": "none"}, Path("."), exp_name="demo")
        ('CSVLogger', None)
    """
    backend = cfg.get("backend", "wandb")
    if backend in ("none", None, ""):
        return None
    if backend == "wandb":
        # wandb keeps logs, artifacts and settings under ~/.cache, ~/.local/share and ~/.config
        # unless told otherwise: keep everything of this run in its folder
        root = Path(run_dir) / "wandb"
        for name, sub in (("WANDB_DIR", ""), ("WANDB_CACHE_DIR", "cache"), ("WANDB_DATA_DIR", "data"),
                          ("WANDB_CONFIG_DIR", "config"), ("WANDB_ARTIFACT_DIR", "artifacts")):
            (root / sub).mkdir(parents=True, exist_ok=True)
            os.environ[name] = str(root / sub) if sub else str(Path(run_dir))
        return get_logger("wandb", str(run_dir), exp_name, wandb_kwargs=dict(
            offline=bool(cfg.get("offline", True)), project=cfg.get("project", "torchrl-tdqc"), log_env_packages=False))
    if backend == "csv":
        return get_logger("csv", str(Path(run_dir) / "logs"), exp_name)
    raise ValueError(f"logger.backend={backend!r}; expected one of {LOGGER_BACKENDS}")


def log_results(logger: Logger | None, results: Sequence[JobResult], *, phase: str) -> None:
    """Epoch curves (``<phase>/<method>/seed<k>/...`` by epoch) and final split metrics (by seed)."""
    if logger is None:
        return
    for r in results:
        tag = f"{phase}/{r.method}" + (f"[{r.variant}]" if r.variant else "")
        if phase == "tune" and r.hparams:
            tag += "/" + ",".join(f"{k}={v}" for k, v in sorted(r.hparams.items()))
        for record in r.training.get("history", []):
            for key in ("train_loss", "val"):
                if key in record:
                    logger.log_scalar(f"{tag}/seed{r.seed}/{key}", float(record[key]), step=int(record["epoch"]))
        for split, values in r.splits.items():
            for key in ("brier_stop", "roc_auc", "ece_stop"):
                if key in values:
                    logger.log_scalar(f"{tag}/{split}/{key}", float(values[key]), step=int(r.seed))


def log_text(logger: Logger | None, name: str, text: str) -> None:
    """A table as text, where the backend takes text (wandb); the CSV logger has no text channel."""
    if logger is not None and hasattr(logger, "log_str"):
        logger.log_str(name, text)
