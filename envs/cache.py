"""The benchmark's cache: demonstrations, policies and datasets, built once and reused.

Everything lives under ``$TORCHRL_TDQC_HOME`` (default ``~/.cache/torchrl_tdqc``).
Writes are atomic (the library's :func:`~torchrl_tdqc.data.atomic_dir` and
:func:`~torchrl_tdqc.data.atomic_file`): a file or folder is written under a
temporary name beside its destination and swapped into place, so an interrupted build
leaves nothing half-written.
"""
from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Any

import torch

from torchrl_tdqc.data.storage import atomic_dir as _atomic_dir
from torchrl_tdqc.data.storage import atomic_file

__all__ = ["cache_home", "cache_path", "announce", "atomic_dir", "atomic_torch_save"]


def cache_home() -> Path:
    """The cache root: ``$TORCHRL_TDQC_HOME`` or ``~/.cache/torchrl_tdqc``.

    Examples:
        >>> import os
        >>> os.environ["TORCHRL_TDQC_HOME"] = "/tmp/tdqc-doc"
        >>> str(cache_home())
        '/tmp/tdqc-doc'
    """
    home = os.environ.get("TORCHRL_TDQC_HOME")
    return Path(home).expanduser() if home else Path("~/.cache/torchrl_tdqc").expanduser()


def cache_path(*parts: str) -> Path:
    """A path under :func:`cache_home`."""
    return cache_home().joinpath(*parts)


def announce(message: str) -> None:
    """Says on stderr that something is being (re)built, so a slow first run is not a surprise."""
    print(f"[torchrl_tdqc] {message}", file=sys.stderr, flush=True)


def atomic_dir(path: str | os.PathLike):
    """The library's :func:`~torchrl_tdqc.data.atomic_dir` for a cache folder: an existing folder is
    replaced only if it lies under :func:`cache_home` (the cache's own); elsewhere it is left alone.

    Examples:
        >>> import os, tempfile
        >>> os.environ["TORCHRL_TDQC_HOME"] = tempfile.mkdtemp()
        >>> with atomic_dir(cache_path("out")) as tmp:
        ...     _ = (tmp / "a.txt").write_text("hi")
        >>> cache_path("out", "a.txt").read_text()
        'hi'
    """
    home = cache_home().resolve()
    return _atomic_dir(path, may_replace=lambda p: p.resolve().is_relative_to(home), what="cache folder")


def atomic_torch_save(obj: Any, path: str | os.PathLike) -> Path:
    """``torch.save`` to a temporary file, then rename it to ``path`` (the library's :func:`atomic_file`)."""
    path = Path(path)
    with atomic_file(path) as tmp:
        torch.save(obj, tmp)
    return path
