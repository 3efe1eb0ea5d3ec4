"""Small rollout folders in the published layouts, generated, for tests, benchmarks and docs.

Each writer lays out a folder exactly as the importers expect it (the files the VLA
recorders write, with plain ``pickle.dump``) and returns what it wrote, episode by episode,
so a test can compare every imported field with its source. The signals are synthetic but
consistent: token probabilities are softmaxes over a 256-bin vocabulary whose logits are
sharper in episodes that succeed, so the static and learned predictors have something to find.
"""
from __future__ import annotations

import csv
import os
import pickle
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Sequence

import numpy as np
import torch

from torchrl_tdqc.data.importers.openvla import ACTION_COLUMNS

__all__ = ["WrittenEpisode", "write_openvla_fixture", "write_records_fixture"]


@dataclass
class WrittenEpisode:
    """One generated episode: its files and the arrays written into them (``[T, ...]``)."""

    name: str
    task: int
    task_name: str
    source_episode: int
    success: bool
    length: int
    arrays: dict[str, np.ndarray] = field(default_factory=dict)


def _plan(tasks: int, episodes_per_task: int, lengths: tuple[int, int], seed: int):
    rng = np.random.default_rng(seed)
    rates = np.linspace(0.3, 0.7, tasks) if tasks > 1 else np.array([0.5])
    plan = []
    for t in range(tasks):
        outcomes = rng.random(episodes_per_task) < rates[t]
        outcomes[:2] = [True, False][: min(2, episodes_per_task)]  # both outcomes in every task
        for e in range(episodes_per_task):
            plan.append((t, e, bool(outcomes[e]), int(rng.integers(lengths[0], lengths[1] + 1))))
    return rng, plan


def _token_logits(rng: np.random.Generator, length: int, dims: int, success: bool, vocab: int = 256) -> np.ndarray:
    # an episode-level confidence (most of the spread) that drifts with the outcome as the
    # episode goes on, plus per-step noise: informative, far from separable at the start
    progress = np.linspace(0, 1, length).reshape(-1, 1, 1)
    sharpness = (2.0 * (1 + 0.3 * rng.standard_normal()) + (0.5 if success else -0.5) * progress
                 + 0.3 * rng.standard_normal((length, dims, 1)))
    return (rng.standard_normal((length, dims, vocab)) * np.abs(sharpness)).astype(np.float32)


def _softmax(x: np.ndarray) -> np.ndarray:
    e = np.exp(x - x.max(-1, keepdims=True))
    return e / e.sum(-1, keepdims=True)


def write_openvla_fixture(
    folder: str | os.PathLike,
    *,
    tasks: int = 3,
    episodes_per_task: int = 6,
    lengths: tuple[int, int] = (5, 12),
    hidden_dim: int = 16,
    top_k: Literal["probs", "logits"] | None = "logits",
    hidden_dtype: torch.dtype = torch.float32,
    keep_arrays: bool = True,
    pickles: bool = True,
    seed: int = 0,
) -> list[WrittenEpisode]:
    """Writes ``task{t}--ep{e}--succ{0|1}.csv`` / ``.pkl`` pairs (7 action tokens) into ``folder``.

    Keyword Args:
        top_k: ``"logits"`` (``top10_probs`` holds the top-10 logits, as the TDQC authors'
            update script writes them), ``"probs"`` (top-10 probabilities) or ``None`` (SAFE's
            files: no ``probs`` / ``top10_probs``).
        keep_arrays: return the written arrays (off for large fixtures).
        pickles: write the pickles; without them the folder is SAFE's CSV-only layout (the
            returned arrays are the same numbers, the CSV's among them).

    Returns:
        the episodes, in the order written.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    rng, plan = _plan(tasks, episodes_per_task, lengths, seed)
    written = []
    for t, e, success, length in plan:
        stem = f"task{t}--ep{e}--succ{int(success)}"
        logits = _token_logits(rng, length, 7, success)
        probs = _softmax(logits)
        chosen = probs.max(-1)
        ent = -(probs * np.log(probs)).sum(-1)
        action = rng.uniform(-1, 1, (length, 7))
        with open(folder / f"{stem}.csv", "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(["step", *ACTION_COLUMNS, *[f"action/token_{i}_prob" for i in range(7)],
                             *[f"action/token_{i}_entropy" for i in range(7)], "action/total_var"])
            for s in range(length):
                writer.writerow([s, *action[s].tolist(), *chosen[s].tolist(), *ent[s].tolist(),
                                 float(rng.random())])
        direction = 0.5 if success else -0.5
        hidden = (torch.from_numpy(rng.standard_normal((length, 7, hidden_dim)).astype(np.float32))
                  + direction * torch.linspace(0, 1, length).reshape(-1, 1, 1)).to(hidden_dtype)
        record = {
            "hidden_states": hidden,
            "task_suite_name": "libero_10",
            "task_id": t,
            "task_description": f"libero task {t}: put the object {t} in the basket",
            "eposide_idx": e,
            "episode_success": int(success),
            "mp4_path": str(folder / f"{stem}.mp4"),
        }
        top10 = None
        if top_k is not None:
            order = np.sort(logits, -1)[..., ::-1][..., :10]
            top10 = np.ascontiguousarray(order if top_k == "logits" else np.sort(probs, -1)[..., ::-1][..., :10])
            record["probs"] = chosen
            record["top10_probs"] = top10
        if pickles:
            with open(folder / f"{stem}.pkl", "wb") as f:
                pickle.dump(record, f)
        arrays = {}
        if keep_arrays:
            arrays = {"action": action, "chosen_token_probs": chosen, "token_entropy": ent,
                      "hidden_states": hidden.float().numpy(), "top_k_probs": np.sort(probs, -1)[..., ::-1][..., :10]}
            if top10 is not None:
                arrays["top10_probs"] = top10
        written.append(WrittenEpisode(name=stem, task=t, task_name=record["task_description"], source_episode=e,
                                      success=success, length=length, arrays=arrays))
    return written


def write_records_fixture(
    folder: str | os.PathLike,
    *,
    layout: Literal["pi0fast", "pi0", "univla"],
    tasks: int = 3,
    episodes_per_task: int = 5,
    lengths: tuple[int, int] = (3, 8),
    feature_dim: int = 16,
    vocab: int = 32,
    tokens: int = 5,
    horizon: int = 4,
    franka_names: bool = False,
    seed: int = 0,
) -> list[WrittenEpisode]:
    """Writes ``env_records/`` + ``policy_records/`` as the pi0 / pi0-FAST / UniVLA recorders do.

    pi0-FAST records hold ``encoded`` / ``pre_logits`` / ``logits`` ``[tokens, vocab]`` as NumPy
    ``ml_dtypes.bfloat16`` arrays (as the JAX policy records them; writing them needs the
    ``ml_dtypes`` package, reading them does not); pi0 records ``pre_velocity``
    ``[3, horizon, feature_dim]``; UniVLA records ``hidden_states`` ``[tokens, feature_dim]``
    with zero rows after the real tokens, ``probs`` ``[tokens]`` and ``top_k_probs``
    ``[tokens, 10]``. With ``franka_names`` the files get the Franka (DROID) names.
    """
    folder = Path(folder)
    env_dir, policy_dir = folder / "env_records", folder / "policy_records"
    env_dir.mkdir(parents=True, exist_ok=True)
    policy_dir.mkdir(parents=True, exist_ok=True)
    if layout == "pi0fast":
        import ml_dtypes

        bf16 = ml_dtypes.bfloat16
    rng, plan = _plan(tasks, episodes_per_task, lengths, seed)
    written, step = [], 0
    for t, e, success, length in plan:
        arrays: dict[str, list] = {"action": [], "features_raw": [], "logits": [], "probs": [], "top_k": []}
        for s in range(length):
            actions = rng.uniform(-1, 1, (horizon, 7))
            record: dict = {"actions": actions, "state": rng.standard_normal(8).astype(np.float32)}
            if layout == "pi0fast":
                logits = _token_logits(rng, 1, tokens, success, vocab)[0]
                for key in ("encoded", "pre_logits"):
                    record[key] = rng.standard_normal((tokens, feature_dim)).astype(bf16)
                record["logits"] = logits.astype(bf16)
                record.update(decode_step=np.array(tokens, dtype=np.int32), prompt=f"task {t}",
                              raw_actions=rng.standard_normal(tokens).astype(np.float32),
                              action_start_index_in_vocab=254976, action_end_index_in_vocab=257024)
                arrays["features_raw"].append(record["pre_logits"].astype(np.float32))
                arrays["logits"].append(record["logits"].astype(np.float32))
            elif layout == "pi0":
                record["pre_velocity"] = rng.standard_normal((3, horizon, feature_dim)).astype(np.float32)
                arrays["features_raw"].append(record["pre_velocity"])
            else:
                real = int(rng.integers(2, tokens + 1))
                hidden = np.zeros((tokens, feature_dim), dtype=np.float32)
                hidden[:real] = rng.standard_normal((real, feature_dim))
                probs = _softmax(_token_logits(rng, 1, tokens, success)[0])
                top = np.ascontiguousarray(np.sort(probs, -1)[..., ::-1][..., :10]).astype(np.float32)
                record.update(hidden_states=hidden, probs=top[:, 0].copy(), top_k_probs=top)
                arrays["features_raw"].append(hidden)
                arrays["probs"].append(top[:, 0].copy())
                arrays["top_k"].append(top)
            arrays["action"].append(actions)
            if franka_names:
                name = f"step_{step}--franka_run--task_{t}--ep_{t * 1000 + e}--t_{s}--meta.pkl"
            else:
                name = f"{step:06d}_meta.pkl" if layout == "univla" else f"step_{step}_meta.pkl"
            with open(policy_dir / name, "wb") as f:
                pickle.dump(record, f)
            step += 1
        episode_idx = t * 1000 + e if franka_names else e
        env = {"task_suite_name": "libero_10", "task_id": t, "task_description": f"libero task {t}",
               "episode_idx": episode_idx, "episode_success": bool(success), "replan_steps": 5,
               "model_infer_times": length}
        if franka_names:
            stem = f"task{t}--ep{episode_idx}--succ{int(success)}--meta"
        elif layout == "univla":
            stem = f"{t}_ep{e}_succ{int(success)}"
        else:
            stem = f"task{t}_ep{e}_succ{int(success)}"
        with open(env_dir / f"{stem}.pkl", "wb") as f:
            pickle.dump(env, f)
        written.append(WrittenEpisode(
            name=stem, task=t, task_name=env["task_description"], source_episode=episode_idx, success=success,
            length=length, arrays={k: np.stack(v) for k, v in arrays.items() if v},
        ))
    return written


def task_min_steps(episodes: Sequence[WrittenEpisode]) -> dict[int, int]:
    """SAFE's per-task minimum episode length, computed from what was written."""
    out: dict[int, int] = {}
    for ep in episodes:
        out[ep.task] = min(out.get(ep.task, ep.length), ep.length)
    return out
