"""Rollouts recorded as ``env_records/`` + ``policy_records/`` (pi0, pi0-FAST, UniVLA).

The layout openpi-style recorders write, and SAFE / the TDQC authors read::

    env_records/*.pkl              one per episode: task_suite_name, task_id, task_description,
                                   episode_idx (or eposide_idx), episode_success, replan_steps,
                                   model_infer_times (the number of policy calls)
    policy_records/*meta.pkl       one per policy call, in call order over all episodes

Policy records are matched to episodes by natural sort order: episode ``i`` (in the natural
order of its file names) owns the next ``model_infer_times`` policy records. The Franka
(DROID) variant names files ``task{t}--ep{e}--succ{s}--meta.pkl`` and
``step_{g}--{run}--task_{t}--ep_{e}--t_{s}--meta.pkl``; ``match="filename"`` pairs them by
episode id and orders each episode's calls by the global step ``g``.

One dataset step is one policy call (an action chunk). Every pickle is read with
:func:`~torchrl_tdqc.data.importers.safe_load`; bfloat16 arrays load without ``ml_dtypes``.
"""
from __future__ import annotations

import os
import re
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import torch

from torchrl_tdqc.data.importers._common import (
    FEATURE_POOLING,
    ImportedEpisode,
    ImportSummary,
    RolloutImportError,
    as_flag,
    as_int,
    as_tensor,
    check_max_bytes,
    entropy,
    feature_key_hint,
    load_record,
    natural_sorted,
    pool_features,
    require,
    top_k_probabilities,
    write_dataset,
)

__all__ = ["RecordLayout", "import_records", "PI0", "PI0_FAST", "UNIVLA"]

_ENV_KEYS = ["task_id", "task_description", "episode_idx", "episode_success", "model_infer_times"]
_SUCC_IN_NAME = re.compile(r"succ(\d+)")
_FRANKA_ENV = re.compile(r"^task(\d+)--ep(\d+)--succ(\d+)--meta$")
_FRANKA_POLICY = re.compile(r"^step_(\d+)--.*?--task_(\d+)--ep_(\d+)--t_(\d+)--meta$")


@dataclass(frozen=True)
class RecordLayout:
    """Which entries of a policy record hold what.

    Attributes:
        name: the format's name.
        feature_key: the hidden states (``[tokens, F]`` or ``[diffusion steps, horizon, F]``).
        logits_key: full-vocabulary logits ``[tokens, V]`` (top-k probabilities, entropies and
            the argmax token's probability follow from a softmax), or ``None``.
        probs_key: the chosen tokens' probabilities ``[tokens]``, or ``None``.
        top_k_key: top-k probabilities ``[tokens, K]``, or ``None``.
        top_k: ``K`` kept from full logits.
        zero_padded_features: hidden-state rows that are all zero are padding (mean pooling skips them).
    """

    name: str
    feature_key: str
    logits_key: str | None = None
    probs_key: str | None = None
    top_k_key: str | None = None
    top_k: int = 10
    zero_padded_features: bool = False


PI0 = RecordLayout(name="pi0", feature_key="pre_velocity")
PI0_FAST = RecordLayout(name="pi0fast", feature_key="pre_logits", logits_key="logits")
UNIVLA = RecordLayout(name="univla", feature_key="hidden_states", probs_key="probs", top_k_key="top_k_probs",
                      zero_padded_features=True)


def _policy_signals(record: dict[str, Any], layout: RecordLayout, path: Path, features: str,
                    top_k_kind: str, top_k_logits: str) -> tuple[dict[str, torch.Tensor], str | None]:
    keys = ["actions"] + ([layout.feature_key] if features != "none" else [])
    keys += [k for k in (layout.logits_key, layout.probs_key, layout.top_k_key) if k is not None]
    require(record, keys, path, hints=feature_key_hint(layout.feature_key))
    out = {"action": as_tensor(record["actions"], "actions", path).reshape(-1)}
    if features != "none":
        hidden = as_tensor(record[layout.feature_key], layout.feature_key, path)
        out["features"] = pool_features(hidden.unsqueeze(0), features,
                                        ignore_zero_rows=layout.zero_padded_features)[0]
    how = None
    if layout.logits_key is not None:
        logits = as_tensor(record[layout.logits_key], layout.logits_key, path)
        probs = torch.softmax(logits, -1)
        out["token_probs"] = probs.topk(min(layout.top_k, probs.shape[-1]), -1).values
        out["token_entropy"] = entropy(probs)
        # greedy decoding: the chosen token is the argmax
        out["chosen_token_probs"] = out["token_probs"][..., 0]
        how = "softmax of full logits"
    if layout.probs_key is not None:
        out["chosen_token_probs"] = as_tensor(record[layout.probs_key], layout.probs_key, path).reshape(-1)
    if layout.top_k_key is not None:
        values = as_tensor(record[layout.top_k_key], layout.top_k_key, path)
        top1 = out.get("chosen_token_probs")
        out["token_probs"], how = top_k_probabilities(values, path, kind=top_k_kind, max_prob=top1,
                                                      on_logits=top_k_logits)
        out["token_entropy"] = entropy(out["token_probs"])  # over the top k only
    return out, how


def _episode(env_path: Path, policy_paths: list[Path], layout: RecordLayout, *, features: str,
             top_k_kind: str, top_k_logits: str, max_bytes: int | None = None) -> ImportedEpisode:
    env = load_record(env_path)
    if "eposide_idx" in env and "episode_idx" not in env:
        env["episode_idx"] = env.pop("eposide_idx")
    require(env, _ENV_KEYS, env_path)
    success = as_flag(env["episode_success"], "episode_success", env_path)
    named = _SUCC_IN_NAME.search(env_path.stem)
    if named is not None and int(named.group(1)) != int(success):
        raise RolloutImportError(env_path, f"episode_success={int(success)} contradicts the file name")
    calls = as_int(env["model_infer_times"], "model_infer_times", env_path)
    if calls != len(policy_paths):
        raise RolloutImportError(env_path, f"lengths disagree: model_infer_times={calls}, but {len(policy_paths)} "
                                           "policy records belong to this episode")
    if calls == 0:
        raise RolloutImportError(env_path, "model_infer_times=0: an episode without steps")
    per_step, how, first = [], None, None
    for path in policy_paths:
        signals, how = _policy_signals(load_record(path, max_bytes=max_bytes), layout, path, features, top_k_kind, top_k_logits)
        shapes = {k: tuple(v.shape) for k, v in signals.items()}
        if first is None:
            first = shapes
        elif shapes != first:
            raise RolloutImportError(path, f"entries of shapes {shapes}, the episode's first record {first}")
        per_step.append(signals)
    steps = {k: torch.stack([s[k] for s in per_step]) for k in per_step[0]}
    task_id = as_int(env["task_id"], "task_id", env_path)
    return ImportedEpisode(
        steps=steps,
        success=success,
        task=(str(env.get("task_suite_name", layout.name)), task_id),
        task_name=str(env["task_description"]),
        source={"file": env_path.name, "source_episode": as_int(env["episode_idx"], "episode_idx", env_path),
                "policy_records": [policy_paths[0].name, policy_paths[-1].name],
                "replan_steps": as_int(env.get("replan_steps", -1), "replan_steps", env_path)},
        top_k_source=how,
    )


def _match_by_order(env_paths: list[Path], policy_paths: list[Path]) -> list[tuple[Path, list[Path]]]:
    pairs, start = [], 0
    for env_path in env_paths:
        record = load_record(env_path)  # small: the task fields and counts
        require(record, ["model_infer_times"], env_path)
        calls = as_int(record["model_infer_times"], "model_infer_times", env_path)
        pairs.append((env_path, policy_paths[start:start + calls]))
        start += calls
    if start != len(policy_paths):
        raise ValueError(
            f"the env records ask for {start} policy calls in total (model_infer_times), but policy_records/ "
            f"holds {len(policy_paths)} *meta.pkl files: the two folders do not belong together"
        )
    return pairs


def _match_by_filename(env_paths: list[Path], policy_paths: list[Path]) -> list[tuple[Path, list[Path]]]:
    calls: dict[int, list[tuple[int, Path]]] = defaultdict(list)
    for path in policy_paths:
        m = _FRANKA_POLICY.match(path.name.removesuffix(".pkl"))
        if m is None:
            raise RolloutImportError(path, "the name does not match step_{g}--{run}--task_{t}--ep_{e}--t_{s}--meta.pkl")
        calls[int(m.group(3))].append((int(m.group(1)), path))
    pairs = []
    for env_path in env_paths:
        m = _FRANKA_ENV.match(env_path.name.removesuffix(".pkl"))
        if m is None:
            raise RolloutImportError(env_path, "the name does not match task{t}--ep{e}--succ{s}--meta.pkl")
        pairs.append((env_path, [p for _, p in sorted(calls.get(int(m.group(2)), []))]))
    return pairs


def import_records(
    src: str | os.PathLike,
    out: str | os.PathLike,
    *,
    layout: RecordLayout,
    features: Literal["mean", "flat", "none"] = "mean",
    feature_key: str | None = None,
    match: Literal["order", "filename"] = "order",
    full_length_only: bool = False,
    top_k_kind: Literal["auto", "probs", "logits"] = "auto",
    top_k_logits: Literal["refuse", "renormalise"] = "refuse",
    on_error: Literal["raise", "skip"] = "raise",
    max_bytes: int | None = None,
    progress: bool = False,
) -> ImportSummary:
    """Imports an ``env_records/`` + ``policy_records/`` folder into a dataset at ``out``.

    Args:
        src: the folder holding ``env_records/`` and ``policy_records/``.
        out: the dataset folder to write.

    Keyword Args:
        layout: :data:`PI0`, :data:`PI0_FAST` or :data:`UNIVLA` (which record entries hold what).
        features: ``"mean"`` (hidden states averaged over every axis but the last), ``"flat"``
            or ``"none"``.
        feature_key: the record entry to read features from (default: the layout's).
        match: ``"order"`` (natural sort order and ``model_infer_times``) or ``"filename"``
            (the Franka variant's names). With ``"order"`` an unreadable env record stops the
            import even with ``on_error="skip"``: every later episode's records depend on it.
        full_length_only: keep, per task, only the episodes of the task's longest length (SAFE's
            rule for real-robot rollouts, which stop early only when cut short); the others are
            listed in ``metadata["not_full_length"]``.
        top_k_kind, top_k_logits: how top-k entries are read (see
            :func:`~torchrl_tdqc.data.importers.top_k_probabilities`).
        on_error: ``"raise"`` or ``"skip"`` (bad episodes listed in the metadata).
        max_bytes: the most bytes one object of a policy record may declare (each file's own
            size bounds it in any case; see :func:`~torchrl_tdqc.data.importers.safe_load`).
        progress: a tqdm bar.

    Each step's ``"action"`` is the flattened action chunk ``[horizon * A]``; with logits
    (pi0-FAST), ``"token_probs"`` ``[tokens, 10]``, ``"token_entropy"`` and
    ``"chosen_token_probs"`` ``[tokens]`` come from their softmax (greedy decoding: the chosen
    token is the argmax); with UniVLA's ``probs`` / ``top_k_probs`` they are read as stored
    (entropies over the top k).
    """
    src = Path(src)
    if features not in FEATURE_POOLING:
        raise ValueError(f"import_records({layout.name}): features={features!r}; expected one of {FEATURE_POOLING}")
    check_max_bytes(max_bytes, f"import_records({layout.name})")
    if feature_key is not None:
        layout = RecordLayout(**{**layout.__dict__, "feature_key": str(feature_key)})
    env_dir, policy_dir = src / "env_records", src / "policy_records"
    for folder in (env_dir, policy_dir):
        if not folder.is_dir():
            raise FileNotFoundError(f"import_records({layout.name}): {folder} is not a folder; expected {src} to "
                                    "hold env_records/ and policy_records/")
    env_paths = natural_sorted(env_dir.glob("*.pkl"))
    policy_paths = natural_sorted(policy_dir.glob("*meta.pkl"))
    if not env_paths:
        raise ValueError(f"import_records({layout.name}): no episodes: {env_dir} holds no *.pkl env records")
    if not policy_paths:
        raise ValueError(f"import_records({layout.name}): {policy_dir} holds no *meta.pkl policy records")
    if match not in ("order", "filename"):
        raise ValueError(f"match={match!r}; expected 'order' or 'filename'")
    pairs = (_match_by_order if match == "order" else _match_by_filename)(env_paths, policy_paths)
    dropped = []
    if full_length_only:
        pairs, dropped = _full_length(pairs)
    return write_dataset(
        pairs,
        lambda pair: _episode(*pair, layout, features=features, top_k_kind=top_k_kind, top_k_logits=top_k_logits,
                              max_bytes=max_bytes),
        out,
        describe=lambda pair: pair[0],
        on_error=on_error,
        progress=progress,
        desc=f"import {layout.name}",
        metadata={"kind": "imported", "format": layout.name, "source": str(src.resolve()),
                  "features": {"pooling": features, "from": layout.feature_key},
                  "step": "one policy call (an action chunk)",
                  "token_entropy": ("softmax of the full logits" if layout.logits_key else
                                    "the stored top-k probabilities only" if layout.top_k_key else None),
                  "chosen_token": ("the argmax of the logits (greedy decoding assumed)" if layout.logits_key else
                                   layout.probs_key),
                  "full_length_only": bool(full_length_only), "not_full_length": dropped},
    )


def _full_length(pairs: list[tuple[Path, list[Path]]]) -> tuple[list[tuple[Path, list[Path]]], list[str]]:
    """SAFE's rule for real-robot data: per task (by description), only the episodes of the longest length."""
    tasks = []
    for env_path, _ in pairs:
        env = load_record(env_path)
        require(env, ["task_description"], env_path)
        tasks.append(str(env["task_description"]))
    longest: dict[str, int] = {}
    for task, (_, calls) in zip(tasks, pairs):
        longest[task] = max(longest.get(task, 0), len(calls))
    kept = [pair for task, pair in zip(tasks, pairs) if len(pair[1]) == longest[task]]
    dropped = [pair[0].name for task, pair in zip(tasks, pairs) if len(pair[1]) != longest[task]]
    return kept, dropped
