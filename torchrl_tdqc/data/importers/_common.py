"""What every rollout importer shares: the episode record, signal conversions, the streaming driver."""
from __future__ import annotations

import math
import os
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Literal, Sequence

import numpy as np
import torch
from tensordict import TensorDict

from torchrl_tdqc.data.importers.safe_pickle import UnsafePickleError, safe_load
from torchrl_tdqc.data.trajectories import check_signal_ranges
from torchrl_tdqc.data.writer import StreamingDatasetWriter

__all__ = [
    "RolloutImportError",
    "ImportedEpisode",
    "ImportSummary",
    "pool_features",
    "top_k_probabilities",
    "as_tensor",
    "natural_sorted",
    "load_record",
    "require",
    "check_max_bytes",
    "feature_key_hint",
    "write_dataset",
    "FEATURE_POOLING",
]

#: How hidden states ``[..., F]`` per step become the ``"features"`` ``[F']`` entry.
FEATURE_POOLING = ("mean", "flat", "none")
_PROB_TOL = 1e-3


class RolloutImportError(ValueError):
    """A rollout file cannot be imported; ``path`` names it."""

    def __init__(self, path: str | os.PathLike, message: str) -> None:
        super().__init__(f"{path}: {message}")
        self.path = Path(path)
        self.reason = message


@dataclass
class ImportedEpisode:
    """One episode read from a source layout, before it enters the trajectory contract.

    Attributes:
        steps: per-step signals ``{key: [T, ...]}`` (``"action"``, ``"token_probs"``,
            ``"chosen_token_probs"``, ``"token_entropy"``, ``"features"``).
        success: the episode's outcome.
        task: a hashable task key (suite, source task id).
        task_name: the task's description.
        source: what to record about where it came from (files, source episode index).
        top_k_source: how ``"token_probs"`` was obtained (``None`` without top-k entries).
    """

    steps: dict[str, torch.Tensor]
    success: bool
    task: tuple
    task_name: str
    source: dict[str, Any]
    top_k_source: str | None = None


@dataclass
class ImportSummary:
    """What an import wrote: the dataset folder, per-task statistics and the skipped episodes."""

    path: Path
    metadata: dict[str, Any]
    skipped: list[dict[str, str]] = field(default_factory=list)

    def table(self) -> str:
        """Per-task episodes, success rate and length range, as a plain-text table."""
        rows = [("task", "episodes", "success rate", "length min-max", "name")]
        for i, stats in enumerate(self.metadata["task_stats"]):
            rows.append((str(i), str(stats["episodes"]), f"{stats['success_rate']:.2f}",
                         f"{stats['min_length']}-{stats['max_length']}", self.metadata["tasks"][i]))
        widths = [max(len(r[c]) for r in rows) for c in range(len(rows[0]))]
        lines = ["  ".join(cell.ljust(w) for cell, w in zip(row, widths)).rstrip() for row in rows]
        lines.append(f"{self.metadata['num_episodes']} episodes, {self.metadata['num_steps']} steps, "
                     f"success rate {self.metadata['success_rate']:.3f}; {len(self.skipped)} skipped")
        lines += [f"  skipped {s['file']}: {s['reason']}" for s in self.skipped]
        return "\n".join(lines)


def natural_sorted(paths: Iterable[Path]) -> list[Path]:
    """Paths in natural order (``ep2`` before ``ep10``), as the published loaders sort them."""

    def key(p: Path) -> list:
        return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", p.name)]

    return sorted(paths, key=key)


def load_record(path: Path, *, max_bytes: int | None = None) -> dict[str, Any]:
    """A pickled dict read with :func:`~torchrl_tdqc.data.importers.safe_load` (``max_bytes``: its
    cap on one object's declared size); errors name the file."""
    try:
        record = safe_load(path, max_bytes=max_bytes)
    except UnsafePickleError as err:
        raise RolloutImportError(path, str(err)) from None
    except ValueError as err:
        raise RolloutImportError(path, str(err).removeprefix(f"{path}: ")) from None
    if not isinstance(record, dict):
        raise RolloutImportError(path, f"holds a {type(record).__name__}; expected a dict of rollout fields")
    return record


def check_max_bytes(max_bytes: Any, owner: str) -> int | None:
    """``max_bytes`` if it is ``None`` or a non-negative int, else a ``ValueError`` naming ``owner``."""
    if max_bytes is not None and (isinstance(max_bytes, bool) or not isinstance(max_bytes, int) or max_bytes < 0):
        raise ValueError(f"{owner}: max_bytes={max_bytes!r}; expected a non-negative number of bytes or None")
    return max_bytes


def require(record: dict[str, Any], keys: Sequence[str], path: Path, *, hints: dict[str, str] | None = None) -> None:
    """Refuses a record without every key of ``keys``; ``hints[key]`` says which option fixes a missing one."""
    missing = [k for k in keys if k not in record]
    if missing:
        fixes = [hints[k] for k in missing if hints and k in hints]
        raise RolloutImportError(path, f"missing key(s) {missing}; found {sorted(record)}"
                                       + "".join(f"; {fix}" for fix in fixes))


def feature_key_hint(key: str, *, option: bool = True) -> dict[str, str]:
    """The hint for a missing hidden-state entry: the options that name another one or none."""
    name = "pass feature_key=<the entry that holds the hidden states>, or " if option else "pass "
    return {key: f"{name}features=none to import without features"}


def as_tensor(value: Any, what: str, path: Path, *, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """A tensor of ``dtype`` from a tensor, array or list (of tensors); non-finite values are an error."""
    try:
        if isinstance(value, (list, tuple)) and value and isinstance(value[0], torch.Tensor):
            value = torch.stack(list(value))
        elif isinstance(value, (list, tuple)) and value and isinstance(value[0], np.ndarray):
            value = np.stack(value)
        tensor = value if isinstance(value, torch.Tensor) else torch.as_tensor(np.asarray(value))
        tensor = tensor.to(dtype)
    except (TypeError, ValueError, RuntimeError) as err:
        raise RolloutImportError(path, f"{what} is not numeric: {err}") from None
    if not all_finite(tensor):
        raise RolloutImportError(path, f"{what} holds NaN or inf")
    return tensor


def all_finite(tensor: torch.Tensor, chunk: int = 1 << 16) -> bool:
    """Whether a tensor has no NaN or inf, checked in chunks (``isfinite`` on the whole of a
    large tensor makes full-size temporaries)."""
    if not tensor.is_floating_point():
        return True
    flat = tensor.reshape(-1)
    return all(bool(torch.isfinite(part).all()) for part in flat.split(chunk))


def pool_features(hidden: torch.Tensor, pooling: str, *, ignore_zero_rows: bool = False) -> torch.Tensor | None:
    """``[T, ..., F]`` hidden states per step to ``[T, F']`` features.

    ``"mean"``: the mean over every axis but time and the last (tokens, horizon, diffusion
    steps), ``[T, F]``; ``"flat"``: all kept, ``[T, prod(...) * F]``; ``"none"``: no features.
    With ``ignore_zero_rows`` the mean skips all-zero rows (zero padding of unused tokens).
    """
    if pooling not in FEATURE_POOLING:
        raise ValueError(f"features={pooling!r}; expected one of {FEATURE_POOLING}")
    if pooling == "none":
        return None
    hidden = hidden.float()
    if hidden.dim() == 2:
        return hidden
    if pooling == "flat":
        return hidden.reshape(hidden.shape[0], -1)
    rows = hidden.reshape(hidden.shape[0], -1, hidden.shape[-1])
    if not ignore_zero_rows:
        return rows.mean(1)
    real = (rows != 0).any(-1, keepdim=True)
    return (rows * real).sum(1) / real.sum(1).clamp_min(1)


def _looks_like_probs(values: torch.Tensor) -> bool:
    return bool(
        (values >= -_PROB_TOL).all() and (values <= 1 + _PROB_TOL).all()
        and (values[..., :-1] >= values[..., 1:] - _PROB_TOL).all()
        and (values.sum(-1) <= 1 + _PROB_TOL).all()
    )


def top_k_probabilities(
    values: torch.Tensor,
    path: Path,
    *,
    kind: Literal["auto", "probs", "logits"] = "auto",
    max_prob: torch.Tensor | None = None,
    on_logits: Literal["refuse", "renormalise"] = "refuse",
) -> tuple[torch.Tensor, str]:
    """Top-k probabilities ``[..., K]`` (sorted, descending) from what a file calls top-k probs.

    A file may hold probabilities or logits under that name. ``kind="auto"`` takes them as
    probabilities when every row lies in [0, 1], is sorted descending and sums to at most 1,
    and as logits otherwise. Logits become probabilities over the full vocabulary only with
    the top-1 token's probability ``max_prob`` ``[...]``: ``p_k = max_prob * exp(l_k - l_1)``,
    exact because ``max_prob = exp(l_1) / Z``. Without it the full normaliser is unknown:
    ``on_logits="refuse"`` raises, ``"renormalise"`` takes a softmax over the top ``K`` only
    (an upper bound of each probability; the caller records it and a warning is issued).

    Returns:
        ``(probabilities, how)`` with ``how`` one of ``"probs"``, ``"logits+max_prob"``,
        ``"logits-renormalised-top-k"``.
    """
    values = values.float()
    if kind not in ("auto", "probs", "logits"):
        raise ValueError(f"top_k_kind={kind!r}; expected 'auto', 'probs' or 'logits'")
    if kind == "probs" or (kind == "auto" and _looks_like_probs(values)):
        if not _looks_like_probs(values):
            raise RolloutImportError(path, "top-k entries are not probabilities (outside [0, 1], unsorted or "
                                           "summing past 1) although top_k_kind='probs'")
        if kind == "auto" and max_prob is not None and (values[..., 0] - max_prob).abs().max() > 0.05:
            # small logits can pass for probabilities: the top-1 probability tells them apart
            raise RolloutImportError(
                path, f"the top-k entries look like probabilities, but their first column differs from the "
                      f"chosen-token probabilities by up to {float((values[..., 0] - max_prob).abs().max()):.3f}: "
                      "pass top_k_kind=probs or top_k_kind=logits to say which they are")
        return values, "probs"
    ordered = values.sort(-1, descending=True).values
    if max_prob is not None:
        probs = max_prob.float().unsqueeze(-1) * torch.exp(ordered - ordered[..., :1])
        total = probs.sum(-1)
        if (total > 1 + _PROB_TOL).any():
            raise RolloutImportError(
                path, f"top-k logits and the chosen-token probabilities disagree: the implied top-k mass reaches "
                      f"{float(total.max()):.4f} > 1 (are the probabilities those of the argmax token?)")
        return probs, "logits+max_prob"
    if on_logits == "refuse":
        raise RolloutImportError(
            path, "the top-k entries are logits (not in [0, 1] / not summing to <= 1) and the file has no top-1 "
                  "probability to normalise them over the full vocabulary; pass top_k_logits=renormalise to take "
                  "a softmax over the top k only (recorded in the metadata), or top_k_kind=probs if they are "
                  "probabilities")
    if on_logits != "renormalise":
        raise ValueError(f"top_k_logits={on_logits!r}; expected 'refuse' or 'renormalise'")
    warnings.warn(f"{path}: top-k logits renormalised over the top {values.shape[-1]} tokens only; the "
                  "probabilities are upper bounds of the full-vocabulary ones", stacklevel=2)
    return torch.softmax(ordered, -1), "logits-renormalised-top-k"


def entropy(probs: torch.Tensor) -> torch.Tensor:
    """Shannon entropy (nats) over the last axis."""
    return -(probs * torch.log(probs.clamp_min(1e-12))).sum(-1)


def check_length(name: str, value: torch.Tensor, length: int, path: Path) -> None:
    if value.shape[0] != length:
        raise RolloutImportError(path, f"lengths disagree: {name} has {value.shape[0]} steps, the episode "
                                       f"{length}")


def write_dataset(
    sources: Sequence[Any],
    read: Callable[[Any], ImportedEpisode],
    out: str | os.PathLike,
    *,
    describe: Callable[[Any], str],
    on_error: Literal["raise", "skip"] = "raise",
    metadata: dict[str, Any] | None = None,
    progress: bool = False,
    desc: str = "import",
) -> ImportSummary:
    """Reads ``sources`` one at a time with ``read`` and streams them into a dataset at ``out``.

    Memory holds one episode at a time. Task ids are given in order of first appearance. A
    token probability outside [0, 1] or an entropy below 0 is a bad episode, as NaN is.
    With ``on_error="raise"`` the first unreadable episode stops the import (``out`` is left
    as it was); with ``"skip"`` it is skipped and listed in the metadata and the summary.
    """
    if on_error not in ("raise", "skip"):
        raise ValueError(f"on_error={on_error!r}; expected 'raise' or 'skip'")
    from tqdm.auto import tqdm

    tasks: dict[tuple, int] = {}
    names: list[str] = []
    episodes: list[dict[str, Any]] = []
    skipped: list[dict[str, str]] = []
    how_top_k: set[str] = set()
    with StreamingDatasetWriter(out) as writer:
        for source in tqdm(sources, desc=desc, unit="ep", disable=not progress):
            try:
                episode = read(source)
                task_id = tasks.get(episode.task, len(tasks))
                length = next(iter(episode.steps.values())).shape[0]
                try:
                    td = TensorDict(episode.steps, [length])
                    # before append: an appended episode is in the file, even if it is then skipped
                    check_signal_ranges(td, writer.num_episodes)
                    writer.append(td, label=float(episode.success), task_id=task_id)
                except (ValueError, RuntimeError) as err:
                    raise RolloutImportError(describe(source), str(err)) from None
                if episode.task not in tasks:
                    tasks[episode.task] = task_id
                    names.append(episode.task_name)
            except RolloutImportError as err:
                if on_error == "raise":
                    raise
                skipped.append({"file": str(err.path), "reason": err.reason})
                continue
            if episode.top_k_source is not None:
                how_top_k.add(episode.top_k_source)
            episodes.append({**episode.source, "task_id": tasks[episode.task], "success": bool(episode.success),
                             "length": length})
            del episode, td  # before the next episode is read: memory holds one episode, not two
            _release_freed_memory()
        if not episodes:
            raise ValueError(f"no episode could be imported ({len(skipped)} skipped): "
                             + "; ".join(f"{s['file']}: {s['reason']}" for s in skipped[:3]))
        stats = []
        for i in range(len(names)):
            mine = [e for e in episodes if e["task_id"] == i]
            lengths = [e["length"] for e in mine]
            stats.append({"episodes": len(mine), "success_rate": sum(e["success"] for e in mine) / len(mine),
                          "min_length": min(lengths), "max_length": max(lengths)})
        meta = dict(metadata or {})
        meta.update(
            tasks=names,
            source_tasks=[list(map(_plain, key)) for key in tasks],
            # SAFE's per-task minimum episode length (its ROC-AUC / min-step metrics read it)
            task_min_steps=[s["min_length"] for s in stats],
            task_stats=stats,
            episodes=episodes,
            skipped=skipped,
            top_k_source=sorted(how_top_k),
        )
        if "logits-renormalised-top-k" in how_top_k:
            meta["warnings"] = meta.get("warnings", []) + [
                "token_probs are softmaxes over the top-k logits only (upper bounds of the true probabilities)"]
        path = writer.finalize(meta)
    meta.update(num_episodes=writer.num_episodes, num_steps=writer.num_steps,
                success_rate=sum(e["success"] for e in episodes) / len(episodes))
    return ImportSummary(path=path, metadata=meta, skipped=skipped)


def _libc_malloc_trim() -> Callable[[int], int] | None:
    try:
        import ctypes
        import ctypes.util

        name = ctypes.util.find_library("c")
        return getattr(ctypes.CDLL(name), "malloc_trim", None) if name else None
    except OSError:
        return None


_MALLOC_TRIM = _libc_malloc_trim()


def _release_freed_memory() -> None:
    # glibc keeps a freed episode's buffers in its heap (its mmap threshold rises after the first
    # large free), and a longer next episode cannot always reuse them: handing them back keeps the
    # peak at about one episode instead of up to two
    if _MALLOC_TRIM is not None:
        _MALLOC_TRIM(0)


def _plain(value: Any) -> Any:
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (np.floating,)):
        return float(value)
    if isinstance(value, torch.Tensor):
        return value.item()
    return value


def as_int(value: Any, what: str, path: Path) -> int:
    try:
        out = int(_plain(value))
    except (TypeError, ValueError):
        raise RolloutImportError(path, f"{what}={value!r} is not an integer") from None
    return out


def as_flag(value: Any, what: str, path: Path) -> bool:
    value = _plain(value)
    if value in (0, 1, True, False) and not (isinstance(value, float) and math.isnan(value)):
        return bool(value)
    raise RolloutImportError(path, f"{what}={value!r}; expected 0/1 or a bool")
