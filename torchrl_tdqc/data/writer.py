"""Writing a dataset one episode at a time, in the layout :func:`~torchrl_tdqc.data.save_dataset` writes.

:func:`~torchrl_tdqc.data.save_dataset` needs the whole dataset in memory. Imported VLA
rollouts do not fit (OpenVLA's hidden states are ``7 x 4096`` floats, ~115 KB, per step), so
:class:`StreamingDatasetWriter` takes whole episodes one by one: each is built into the
trajectory contract (:func:`~torchrl_tdqc.data.build_dataset`), validated, and its rows are
appended with plain file writes to one raw file per key (the bytes of a memory-mapped
tensor are exactly its row-major data). Memory therefore stays at about one episode,
whatever the dataset's size: the written rows sit in the OS page cache, not in the process.

:meth:`StreamingDatasetWriter.finalize` then does what ``save_dataset`` does, in the same
:func:`~torchrl_tdqc.data.atomic_dir`: it lays out the memory-mapped TensorDict for the
final number of steps (sparse files), moves the raw files into it (no copy), writes
``metadata.json`` with the fields ``save_dataset`` adds and the checksum manifest, and swaps
the folder into place. Until then the rows live in a staging folder beside the target: an
error, an interrupted run or :meth:`~StreamingDatasetWriter.abort` leaves an existing
dataset at the target untouched (a killed run's staging folder is removed by the next writer).
"""
from __future__ import annotations

import contextlib
import json
import os
import shutil
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from torchrl_tdqc.data import storage
from torchrl_tdqc.data.storage import atomic_dir, staging_dir, write_manifest
from torchrl_tdqc.data.trajectories import (
    _DATA_DIR,
    _METADATA_FILE,
    FORMAT_VERSION,
    EpisodeIndex,
    _check_metadata_tasks,
    _is_dataset,
    build_dataset,
    validate_trajectories,
)

__all__ = ["StreamingDatasetWriter"]

_STAGING = "stream"


def _raw_name(key: NestedKey) -> str:
    return "--".join(key) if isinstance(key, tuple) else key


class StreamingDatasetWriter:
    """Builds a dataset folder episode by episode with bounded memory.

    The folder it writes loads with :func:`~torchrl_tdqc.data.load_dataset` and holds, key by
    key, what ``save_dataset(build_dataset(episodes, labels=..., task_ids=...), path, metadata)``
    would hold.

    Args:
        path (str or PathLike): the dataset folder to write. It must be absent, empty or a
            dataset this library wrote (else :class:`FileExistsError`, before any work); it is
            replaced only by :meth:`finalize`. The writer holds ``path``'s writer lock
            (:func:`~torchrl_tdqc.data.storage.writer_lock`) until :meth:`finalize` or
            :meth:`abort`: another writer of ``path`` waits; readers do not. A full disk
            raises :class:`OSError` naming ``path`` and drops the staged rows.

    Examples:
        >>> import tempfile, torch
        >>> from tensordict import TensorDict
        >>> from torchrl_tdqc.data import load_dataset
        >>> with tempfile.TemporaryDirectory() as d:
        ...     with StreamingDatasetWriter(f"{d}/ds") as writer:
        ...         for t, label in ((3, 1.0), (2, 0.0)):
        ...             _ = writer.append(TensorDict({"features": torch.ones(t, 4)}, [t]), label=label, task_id=0)
        ...         _ = writer.finalize({"tasks": ["reach"]})
        ...     td, meta = load_dataset(f"{d}/ds")
        ...     td.batch_size, meta["num_episodes"], td["next", "reward"].squeeze(-1).tolist()
        (torch.Size([5]), 2, [0.0, 0.0, 1.0, 0.0, 0.0])
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        # the rule save_dataset applies, checked before any work: only a dataset this library
        # wrote (or an empty folder) may be replaced
        storage._check_replaceable(self.path, _is_dataset, "dataset")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        # one writer of a path at a time, from the first row to the swap: a second writer (this
        # process or another) waits here, and no reader takes the staging folder for a dead one's
        self._release = storage._acquire_writer(self.path)
        try:
            # the raw rows wait here (not in atomic_dir's own temporary folder, which exists only
            # while finalize lays the dataset out); what a killed import left behind is removed
            self._tmp = staging_dir(self.path, _STAGING)
        except BaseException:
            self._release()
            raise
        self._files: dict[NestedKey, Any] = {}
        self._spec: dict[NestedKey, tuple[torch.Size, torch.dtype]] = {}
        self._template: TensorDictBase | None = None
        self.num_steps = 0
        self.num_episodes = 0
        self._labels: list[float] = []
        self._task_ids: list[int] = []
        self._lengths: list[int] = []
        self._closed = False

    def __enter__(self) -> StreamingDatasetWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if not self._closed:
            self.abort()

    def __del__(self) -> None:
        # a writer dropped unfinished would hold the path's lock (and its rows) until exit
        if not getattr(self, "_closed", True):
            self.abort()

    def append(self, episode: TensorDictBase, *, label: float, task_id: int) -> int:
        """Adds one whole episode ``[T]``; returns its id in the dataset (0, 1, ... in order).

        The episode's top-level per-step entries are kept; the contract's keys are added as
        :func:`~torchrl_tdqc.data.build_dataset` adds them. Every episode must carry the same
        keys with the same per-step shapes and dtypes as the first.

        Raises:
            ValueError: the episode fails the trajectory contract or differs from the first in
                its keys, shapes or dtypes; nothing of it is written.
        """
        if self._closed:
            raise RuntimeError("StreamingDatasetWriter: already finalized or aborted")
        if episode.batch_dims != 1:
            raise ValueError(f"StreamingDatasetWriter: episode batch_size {tuple(episode.batch_size)}; expected [T]")
        # the contract's keys from build_dataset on the keys alone, the signals by reference: no
        # copy of the (large) signals is made on the way to the file
        contract = build_dataset([episode.select()], labels=[label], task_ids=[task_id],
                                 first_episode_id=self.num_episodes)
        steps = episode.exclude("next", "collector")
        steps.update(contract)
        # the contract's checks; the signals' NaN/inf check (the only one validate_trajectories makes
        # on them) in chunks, as a whole-tensor isfinite would double the memory of a large entry
        validate_trajectories(steps.select(*contract.keys(include_nested=True, leaves_only=True)))
        for key, value in steps.items(include_nested=True, leaves_only=True):
            if value.is_floating_point() and not all(bool(torch.isfinite(p).all()) for p in
                                                     value.reshape(-1).split(1 << 16)):
                raise ValueError(f"validate_trajectories: key {key!r}: NaN or inf in episode {self.num_episodes}")
        spec = {key: (value.shape[1:], value.dtype)
                for key, value in steps.items(include_nested=True, leaves_only=True)}
        if self._template is None:
            self._spec = spec
            self._template = steps[:1].clone()
            for key in spec:
                self._files[key] = open(self._tmp / _raw_name(key), "wb")
        elif spec != self._spec:
            diff = sorted(
                (str(k), spec.get(k), self._spec.get(k)) for k in set(spec) | set(self._spec)
                if spec.get(k) != self._spec.get(k)
            )
            raise ValueError(
                f"StreamingDatasetWriter: episode {self.num_episodes} differs from the first episode in "
                f"(key, its (shape, dtype), the first's): {diff}"
            )
        try:
            with storage.full_disk_named(self.path):
                for key, handle in self._files.items():
                    value = steps.get(key).contiguous()
                    handle.write(memoryview(value.reshape(-1).view(torch.uint8).numpy()))
        except OSError:
            # rows of this episode are half written: the staging folder cannot be finished
            self.abort()
            raise
        self.num_steps += steps.batch_size[0]
        self.num_episodes += 1
        self._labels.append(float(label))
        self._task_ids.append(int(task_id))
        self._lengths.append(int(steps.batch_size[0]))
        return self.num_episodes - 1

    def finalize(self, metadata: dict[str, Any] | None = None) -> Path:
        """Lays out the memory-mapped dataset, writes ``metadata.json`` and renames it into place.

        ``metadata`` gets the fields ``save_dataset`` adds (``format_version``, ``num_steps``,
        ``num_episodes``, ``success_rate``).

        Returns:
            the dataset folder.
        """
        if self._closed:
            raise RuntimeError("StreamingDatasetWriter: already finalized or aborted")
        if self._template is None:
            self.abort()
            raise ValueError(f"StreamingDatasetWriter: no episode was appended; nothing written to {self.path}")
        if metadata is not None and not isinstance(metadata, dict):
            self.abort()
            raise TypeError(f"StreamingDatasetWriter: metadata is a {type(metadata).__name__}; expected a dict")
        metadata = dict(metadata or {})
        try:
            json.dumps(metadata)
        except (TypeError, ValueError) as err:
            self.abort()
            raise TypeError(f"StreamingDatasetWriter: metadata is not JSON-serialisable: {err}") from None
        try:
            storage.check_json(metadata, "StreamingDatasetWriter")
        except ValueError:
            self.abort()
            raise
        lengths = torch.tensor(self._lengths)
        index = EpisodeIndex(
            episode=torch.arange(self.num_episodes), start=torch.cumsum(lengths, 0) - lengths, length=lengths,
            task_id=torch.tensor(self._task_ids), success=torch.tensor(self._labels, dtype=torch.float32),
        )
        try:
            _check_metadata_tasks(metadata, index, "StreamingDatasetWriter")
        except ValueError:
            self.abort()
            raise
        metadata.update(
            format_version=FORMAT_VERSION,
            num_steps=self.num_steps,
            num_episodes=self.num_episodes,
            # as save_dataset computes it: the float32 mean of the episodes' labels
            success_rate=float(index.success.mean()),
        )
        text = storage.check_json(metadata, "StreamingDatasetWriter")
        try:
            for handle in self._files.values():
                with storage.full_disk_named(self.path):
                    handle.close()  # buffered rows reach the disk here: it may be full
            # save_dataset's own atomic swap and manifest, under the lock held since the first
            # row; the rows are moved in, not copied
            with atomic_dir(self.path, may_replace=_is_dataset, what="dataset", locked=True) as tmp:
                layout = self._template.expand(self.num_steps).memmap_like(tmp / _DATA_DIR)
                targets = {key: Path(layout.get(key).filename) for key in self._spec}
                del layout
                for key, target in targets.items():
                    raw = self._tmp / _raw_name(key)
                    if raw.stat().st_size != target.stat().st_size:
                        raise RuntimeError(f"StreamingDatasetWriter: {key}: {raw.stat().st_size} bytes written, "
                                           f"{target.stat().st_size} expected")
                    os.replace(raw, target)
                (tmp / _METADATA_FILE).write_text(text)
                write_manifest(tmp, "dataset")
        finally:
            self._close()
        return self.path

    def abort(self) -> None:
        """Drops everything written so far; the target folder is left as it was."""
        for handle in self._files.values():
            with contextlib.suppress(OSError):  # a full disk: the rows are dropped anyway
                handle.close()
        self._close()

    def _close(self) -> None:
        shutil.rmtree(self._tmp, ignore_errors=True)
        if not self._closed:
            self._closed = True
            self._release()
