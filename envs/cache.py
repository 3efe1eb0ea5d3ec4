"""The benchmark's cache: demonstrations, policies and datasets, built once and reused.

Everything lives under ``$TORCHRL_TDQC_HOME`` (default ``~/.cache/torchrl_tdqc``).
Writes are atomic: a file or folder is written under a temporary name beside its
destination and renamed into place, so an interrupted build leaves nothing half-written.
"""
from __future__ import annotations

import contextlib
import os
import shutil
import sys
import uuid
from pathlib import Path
from typing import Any, Iterator

import torch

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


def _tmp_name(path: Path) -> Path:
    return path.parent / f".{path.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike) -> Iterator[Path]:
    """Yields a temporary folder that replaces ``path`` when the block ends without error.

    Examples:
        >>> import tempfile, pathlib
        >>> root = pathlib.Path(tempfile.mkdtemp())
        >>> with atomic_dir(root / "out") as tmp:
        ...     _ = (tmp / "a.txt").write_text("hi")
        >>> (root / "out" / "a.txt").read_text()
        'hi'
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_name(path)
    tmp.mkdir()
    try:
        yield tmp
        if path.exists():
            old = _tmp_name(path)
            os.replace(path, old)
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def atomic_torch_save(obj: Any, path: str | os.PathLike) -> Path:
    """``torch.save`` to a temporary file, then rename it to ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_name(path)
    try:
        torch.save(obj, tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path
