"""OpenVLA rollouts (LIBERO, WidowX) as SAFE and the TDQC authors record them.

One episode is a pair of files in one folder (an ``.mp4`` beside them is ignored)::

    task{t}--ep{e}--succ{0|1}.csv   one row per step: the action (action/dx, dy, dz, droll,
                                    dpitch, dyaw, dgripper), action/token_{i}_prob (the chosen
                                    token's probability) and action/token_{i}_entropy, i < 7
    task{t}--ep{e}--succ{0|1}.pkl   a pickled dict: hidden_states [T, 7, 4096] (a tensor or a
                                    list of [7, 4096] tensors), task_suite_name, task_id,
                                    task_description, eposide_idx (sic) or episode_idx,
                                    episode_success, mp4_path; optionally probs [T, 7] and
                                    top10_probs (or logits) [T, 7, 10]

The pickles are read with :func:`~torchrl_tdqc.data.importers.safe_load`. The file name, the
CSV and the pickle must agree (task, episode, outcome, number of steps).

A folder of CSVs without any pickle (the layout SAFE publishes) imports too: task, episode and
outcome come from the file name, the action and token signals from the CSV, and there are no
features (only black-box methods apply); the task names are ``"task {t}"``.
"""
from __future__ import annotations

import csv
import os
import re
from pathlib import Path
from typing import Literal

import torch

from torchrl_tdqc.data.importers._common import (
    FEATURE_POOLING,
    ImportedEpisode,
    ImportSummary,
    RolloutImportError,
    as_flag,
    as_int,
    as_tensor,
    check_length,
    check_max_bytes,
    feature_key_hint,
    load_record,
    natural_sorted,
    pool_features,
    require,
    top_k_probabilities,
    write_dataset,
)

__all__ = ["import_openvla", "read_openvla_episode", "ACTION_COLUMNS", "EPISODE_NAME"]

#: The CSV's action columns, in order.
ACTION_COLUMNS = tuple(f"action/{k}" for k in ("dx", "dy", "dz", "droll", "dpitch", "dyaw", "dgripper"))
#: ``task{t}--ep{e}--succ{0|1}``: an episode's file stem.
EPISODE_NAME = re.compile(r"^task(\d+)--ep(\d+)--succ(\d+)$")
_TOKEN = re.compile(r"^action/token_(\d+)_(prob|entropy)$")


def _read_csv(path: Path) -> dict[str, torch.Tensor]:
    try:
        with open(path, newline="") as f:
            rows = list(csv.reader(f))
    except (OSError, UnicodeDecodeError, csv.Error) as err:
        raise RolloutImportError(path, f"not a readable CSV: {err}") from None
    if not rows:
        raise RolloutImportError(path, "empty file (no header)")
    header, body = rows[0], [r for r in rows[1:] if r]
    missing = [c for c in ACTION_COLUMNS if c not in header]
    if missing:
        raise RolloutImportError(path, f"missing column(s) {missing}; found {header}")
    if not body:
        raise RolloutImportError(path, "no steps (a header and no rows)")
    for i, row in enumerate(body):
        if len(row) != len(header):
            raise RolloutImportError(path, f"row {i + 1} has {len(row)} fields, the header {len(header)} "
                                           "(a truncated or malformed file)")
    try:
        columns = {name: torch.tensor([float(r[j]) for r in body]) for j, name in enumerate(header)
                   if name in ACTION_COLUMNS or _TOKEN.match(name)}
    except ValueError as err:
        raise RolloutImportError(path, f"a non-numeric value: {err}") from None
    for name, values in columns.items():
        if not torch.isfinite(values).all():
            row = int((~torch.isfinite(values)).nonzero()[0, 0]) + 1
            raise RolloutImportError(path, f"column {name} is NaN or inf at row {row}")
    out = {"action": torch.stack([columns[c] for c in ACTION_COLUMNS], -1)}
    for kind, key in (("prob", "chosen_token_probs"), ("entropy", "token_entropy")):
        dims = sorted(int(m.group(1)) for m in map(_TOKEN.match, header) if m and m.group(2) == kind)
        if dims:
            if dims != list(range(len(dims))):
                raise RolloutImportError(path, f"token {kind} columns {dims} do not count 0, 1, ...")
            out[key] = torch.stack([columns[f"action/token_{i}_{kind}"] for i in dims], -1)
    return out


def read_openvla_episode(
    csv_path: Path | None,
    pkl_path: Path | None,
    *,
    features: Literal["mean", "flat", "none"] = "mean",
    top_k_kind: Literal["auto", "probs", "logits"] = "auto",
    top_k_logits: Literal["refuse", "renormalise"] = "refuse",
    csv_only: bool = False,
    max_bytes: int | None = None,
) -> ImportedEpisode:
    """One episode from its CSV and pickle; every disagreement is a :class:`RolloutImportError`.

    With ``csv_only`` (a folder without pickles) ``pkl_path`` is ``None`` and the episode is
    its CSV and its file name alone (no ``"features"``, no top-k entries).

    Returns an :class:`ImportedEpisode` whose steps hold ``"action"`` ``[T, 7]``,
    ``"chosen_token_probs"`` / ``"token_entropy"`` ``[T, 7]`` (from the CSV),
    ``"token_probs"`` ``[T, 7, 10]`` (with top-10 entries) and ``"features"`` (hidden states
    pooled as ``features`` says: ``[T, 4096]`` for ``"mean"``, ``[T, 28672]`` for ``"flat"``).
    """
    if csv_path is None or (pkl_path is None and not csv_only):
        have, lacking = (pkl_path, ".csv") if csv_path is None else (csv_path, ".pkl")
        raise RolloutImportError(have, f"mismatched pair: no {have.stem}{lacking} beside it")
    match = EPISODE_NAME.match(csv_path.stem)
    if match is None:
        raise RolloutImportError(csv_path, "the name does not match task{t}--ep{e}--succ{0|1}.csv")
    name_task, name_episode, name_success = (int(g) for g in match.groups())
    if name_success not in (0, 1):
        raise RolloutImportError(csv_path, f"succ{name_success} in the name; expected succ0 or succ1")
    steps = _read_csv(csv_path)
    length = steps["action"].shape[0]
    if pkl_path is None:
        return ImportedEpisode(steps=steps, success=bool(name_success), task=("openvla", name_task),
                               task_name=f"task {name_task}",
                               source={"file": csv_path.name, "source_episode": name_episode})

    record = load_record(pkl_path, max_bytes=max_bytes)
    if "eposide_idx" in record and "episode_idx" not in record:
        record["episode_idx"] = record.pop("eposide_idx")  # the published files' spelling
    needed = ["task_id", "task_description", "episode_idx", "episode_success"]
    if features != "none":  # without features the hidden states are not needed
        needed.insert(0, "hidden_states")
    require(record, needed, pkl_path, hints=feature_key_hint("hidden_states", option=False))
    success = as_flag(record["episode_success"], "episode_success", pkl_path)
    for what, stored, named in (("episode_success", int(success), name_success),
                                ("task_id", as_int(record["task_id"], "task_id", pkl_path), name_task),
                                ("episode_idx", as_int(record["episode_idx"], "episode_idx", pkl_path), name_episode)):
        if stored != named:
            raise RolloutImportError(pkl_path, f"{what}={stored} contradicts the file name {csv_path.name}")

    if "hidden_states" in record:
        hidden = as_tensor(record["hidden_states"], "hidden_states", pkl_path)
        if hidden.dim() < 2:
            raise RolloutImportError(pkl_path, f"hidden_states has shape {tuple(hidden.shape)}; expected [T, tokens, F]")
        check_length("hidden_states", hidden, length, pkl_path)
        pooled = pool_features(hidden, features)
        if pooled is not None:
            steps["features"] = pooled

    probs = None
    if "probs" in record:
        probs = as_tensor(record["probs"], "probs", pkl_path)
        check_length("probs", probs, length, pkl_path)
        steps.setdefault("chosen_token_probs", probs)
    top_k_source = None
    top_key = "logits" if "logits" in record else "top10_probs" if "top10_probs" in record else None
    if top_key is not None:
        values = as_tensor(record[top_key], top_key, pkl_path)
        check_length(top_key, values, length, pkl_path)
        top1 = probs if probs is not None else steps.get("chosen_token_probs")
        if top1 is not None and top1.shape != values.shape[:-1]:
            raise RolloutImportError(pkl_path, f"{top_key} has shape {tuple(values.shape)}, the token "
                                               f"probabilities {tuple(top1.shape)}")
        steps["token_probs"], top_k_source = top_k_probabilities(
            values, pkl_path, kind="logits" if top_key == "logits" else top_k_kind, max_prob=top1,
            on_logits=top_k_logits,
        )
    suite = str(record.get("task_suite_name", "openvla"))
    return ImportedEpisode(
        steps=steps,
        success=success,
        task=(suite, name_task),
        task_name=str(record["task_description"]),
        source={"file": csv_path.name, "source_episode": name_episode},
        top_k_source=top_k_source,
    )


def import_openvla(
    src: str | os.PathLike,
    out: str | os.PathLike,
    *,
    features: Literal["mean", "flat", "none"] = "mean",
    top_k_kind: Literal["auto", "probs", "logits"] = "auto",
    top_k_logits: Literal["refuse", "renormalise"] = "refuse",
    on_error: Literal["raise", "skip"] = "raise",
    max_bytes: int | None = None,
    progress: bool = False,
) -> ImportSummary:
    """Imports a folder of OpenVLA episodes into a dataset at ``out``, one episode at a time.

    Args:
        src: the folder of ``task{t}--ep{e}--succ{0|1}.csv`` / ``.pkl`` pairs, or of such CSVs
            alone (no features then: ``features`` does not apply).
        out: the dataset folder to write (replaced atomically if it is a dataset already).

    Keyword Args:
        features: ``"mean"`` (hidden states averaged over the 7 action tokens, ``[4096]``),
            ``"flat"`` (kept, ``[7 * 4096]``) or ``"none"``.
        top_k_kind: what ``top10_probs`` holds: ``"auto"`` (detected), ``"probs"`` or
            ``"logits"`` (see :func:`~torchrl_tdqc.data.importers.top_k_probabilities`).
        top_k_logits: logits without a top-1 probability: ``"refuse"`` or ``"renormalise"``.
        on_error: ``"raise"`` (the first bad episode stops the import, ``out`` untouched) or
            ``"skip"`` (bad episodes are left out and listed in the metadata).
        max_bytes: the most bytes one object of a pickle may declare (each file's own size
            bounds it in any case; see :func:`~torchrl_tdqc.data.importers.safe_load`).
        progress: a tqdm bar.

    Returns:
        an :class:`~torchrl_tdqc.data.importers.ImportSummary`.
    """
    src = Path(src)
    if features not in FEATURE_POOLING:
        raise ValueError(f"import_openvla: features={features!r}; expected one of {FEATURE_POOLING}")
    check_max_bytes(max_bytes, "import_openvla")
    if not src.is_dir():
        raise FileNotFoundError(f"import_openvla: src={str(src)!r} is not a folder")
    csvs = {p.stem: p for p in src.glob("*.csv")}
    pkls = {p.stem: p for p in src.glob("*.pkl")}
    if not csvs and not pkls:
        raise ValueError(f"import_openvla: no episodes in {src}: expected task{{t}}--ep{{e}}--succ{{0|1}}.csv and "
                         ".pkl pairs")
    stems = natural_sorted(Path(s) for s in set(csvs) | set(pkls))
    pairs = [(csvs.get(s.name), pkls.get(s.name)) for s in stems]
    # no pickle at all is SAFE's published layout; some pickles missing is a broken folder
    csv_only = not pkls
    return write_dataset(
        pairs,
        lambda pair: read_openvla_episode(*pair, features=features, top_k_kind=top_k_kind, top_k_logits=top_k_logits,
                                          csv_only=csv_only, max_bytes=max_bytes),
        out,
        describe=lambda pair: pair[0] or pair[1],
        on_error=on_error,
        progress=progress,
        desc="import openvla",
        metadata={"kind": "imported", "format": "openvla", "source": str(src.resolve()),
                  "layout": "csv-only" if csv_only else "csv+pkl",
                  "features": ({"pooling": "none", "from": None} if csv_only else
                               {"pooling": features, "from": "hidden_states"})},
    )
