"""Safe storage of memory-mapped tensordicts: atomic writes, verified read-only loads.

Everything this library (and the benchmark's cache) writes to disk goes through
:func:`atomic_dir` or :func:`atomic_file`: the content is written under a temporary name
beside its destination and swapped into place only when complete, so a crash (an exception,
Ctrl-C, ``kill -9``) leaves either the previous version or the new one, never a mix.
A destination that exists is replaced only when ``may_replace`` says this library wrote it;
anything else (a folder of the user's files) is an error and nothing is touched.

A folder of tensors (:func:`save_tensors`) is tensordict's memmap layout (``meta.json`` files
and one ``.memmap`` file per leaf) plus a ``manifest.json`` that records every file's byte
count and SHA-256. :func:`load_tensors` (and :func:`torchrl_tdqc.data.load_dataset`) read
it without tensordict's loader: ``meta.json`` is parsed as JSON only, a non-tensor entry (a
pickle) is refused instead of being unpickled, every file is checked against the manifest
and against the byte count its shape and dtype imply, and leaves are mapped copy-on-write
(``torch.from_file(shared=False)``), so writing into a loaded tensor never reaches the file.

Concurrent use: one writer at a time per path. A writer holds an exclusive ``flock`` on the
lock file ``.<name>.lock`` beside the destination for the whole write (a second writer of
the same path, in this process or another, waits for it; the same thread writing a path it
is already writing gets a :class:`RuntimeError` instead of waiting for itself), and removes
that file when done. Readers take no lock: they clean up after dead writers only when they
can take the lock at once (so a live writer's temporary folder is never touched), and a read
that a swap interrupted (the folder at the path is no longer the one the read opened) is
retried, so a reader sees one whole version, never a mix of two.

Full disks: the files of a memory-mapped write are allocated (``posix_fallocate``) before
their bytes are copied in, so a full file system gives an :class:`OSError` ("no space left
on device writing <path>") instead of a SIGBUS, and the temporary folder is removed.
"""
from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import errno
import fcntl
import glob
import hashlib
import json
import math
import os
import shutil
import threading
import uuid
import warnings
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict._utils_key_json import _encode_key_for_filesystem

__all__ = [
    "check_json",
    "check_name_fits",
    "disk_full_error",
    "full_disk_named",
    "memmap_allocated",
    "MANIFEST_FILE",
    "StorageError",
    "atomic_dir",
    "atomic_file",
    "is_written_by_us",
    "read_json",
    "read_whole_version",
    "refuse_links",
    "recover",
    "staging_dir",
    "save_tensors",
    "load_tensors",
    "write_manifest",
    "verify_manifest",
    "read_memmap",
    "warn_unverified",
    "writer_lock",
]

MANIFEST_FILE = "manifest.json"
_FORMAT = "torchrl_tdqc"
_MANIFEST_VERSION = 1
_TD_META = "meta.json"
_TD_TYPE = "<class 'tensordict._td.TensorDict'>"
_CHUNK = 1 << 22
_WARNED: set[str] = set()


class StorageError(ValueError):
    """A stored file is missing, damaged or not what this library wrote; the message names it."""


# ----------------------------------------------------------------------------------------
# Atomic writes
# ----------------------------------------------------------------------------------------
def _step(name: str) -> None:
    """A point between two steps of a write (tests inject crashes here)."""


#: A file name's limit on Linux and macOS file systems, in bytes.
NAME_MAX = 255
# names up to this length keep their siblings' old form (so leftovers of old writes are still
# found); a longer one is shortened, since ".<name>.stream-<pid>-<8 hex>" adds up to 25 bytes
_SIBLING_STEM_MAX = 200


def _sibling_stem(path: Path) -> str:
    """What stands for ``path.name`` in its siblings' names: the name itself, or for a long
    one (a dataset key naming many per-task settings) a prefix and a hash of the whole name."""
    raw = os.fsencode(path.name)
    if len(raw) <= _SIBLING_STEM_MAX:
        return path.name
    return f"{raw[:160].decode(errors='ignore')}~{hashlib.sha1(raw).hexdigest()[:12]}"


def check_name_fits(path: str | os.PathLike, *, suffixes: Sequence[str] = (), what: str = "path") -> None:
    """Raises :class:`ValueError` naming ``path`` if its name, or its name with one of
    ``suffixes``, is longer than file systems allow: a long write then fails before it starts.

    Examples:
        >>> check_name_fits("/tmp/" + "a" * 250, suffixes=(".partial",), what="dataset")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: dataset /tmp/aaa...: the name aaa....partial is 258 bytes; file names may have at most 255
    """
    name = Path(path).name
    for suffix in ("", *suffixes):
        size = len(os.fsencode(name + suffix))
        if size > NAME_MAX:
            raise ValueError(f"{what} {path}: the name {name}{suffix} is {size} bytes; file names may have "
                             f"at most {NAME_MAX}")


def _tmp_name(path: Path, kind: str) -> Path:
    return path.parent / f".{_sibling_stem(path)}.{kind}-{os.getpid()}-{uuid.uuid4().hex[:8]}"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        with contextlib.suppress(FileNotFoundError):
            path.unlink()


def _siblings(path: Path, kind: str) -> list[Path]:
    if not path.parent.is_dir():
        return []
    return sorted(path.parent.glob(f".{glob.escape(_sibling_stem(path))}.{kind}-*"))


def _owner_pid(sibling: Path) -> int | None:
    try:
        return int(sibling.name.rsplit(".", 1)[-1].split("-")[1])
    except (IndexError, ValueError):
        return None


def recover(path: str | os.PathLike) -> None:
    """Finishes or undoes a write of ``path`` that a dead process left behind.

    A swap interrupted between its two renames leaves the previous version as
    ``.<name>.old-<pid>-*``: it is moved back when ``path`` is missing, else removed.
    Temporary ``.<name>.tmp-<pid>-*`` folders of dead processes are removed.

    Nothing is done while a writer holds ``path``'s lock (:func:`writer_lock`), in this
    process or another: its temporary folder is live. The one wait is for a writer caught
    between the two renames of a swap (``path`` missing, its previous version aside).
    """
    path = Path(path)
    old = _siblings(path, "old")
    if not old and not _siblings(path, "tmp"):
        return
    lock = _lock_file(path)
    fd = _take_lock(lock, blocking=bool(old) and not path.exists() and not _held_here(lock), quiet=True)
    if fd is None:
        return
    try:
        _recover_held(path)
    finally:
        _unlock(lock, fd)


def _recover_held(path: Path) -> None:
    """:func:`recover`'s work, by a caller holding ``path``'s lock."""
    for sibling in _left_by_dead(path, "old"):
        if not path.exists():
            os.replace(sibling, path)
            warnings.warn(f"{path}: restored the previous version that an interrupted save left at {sibling.name}")
        else:
            _remove(sibling)
    for sibling in _left_by_dead(path, "tmp"):
        _remove(sibling)


def _left_by_dead(path: Path, kind: str) -> list[Path]:
    """``.<name>.<kind>-<pid>-*`` siblings of ``path`` whose process is gone (or unknown).

    Called with ``path``'s lock held, so a sibling of this process is a leftover: a live
    write of ``path`` would hold the lock. Another live process's sibling is kept (a writer
    of a version of this library that took no lock, or a reused pid: never delete in doubt).
    """
    alive = lambda pid: pid is not None and pid != os.getpid() and _pid_alive(pid)  # noqa: E731
    return [sibling for sibling in _siblings(path, kind) if not alive(_owner_pid(sibling))]


def staging_dir(path: str | os.PathLike, kind: str = "stream") -> Path:
    """A new empty folder ``.<name>.<kind>-<pid>-*`` beside ``path``, for data that waits
    there before an :func:`atomic_dir` write; folders of that kind that dead processes left
    are removed first. The caller holds :func:`writer_lock` of ``path`` and removes the
    folder when done.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> target = Path(tempfile.mkdtemp()) / "dataset"
        >>> with writer_lock(target):
        ...     staging = staging_dir(target)
        ...     staging.name.startswith(".dataset.stream-"), staging.is_dir()
        (True, True)
    """
    path = Path(path)
    for sibling in _left_by_dead(path, kind):
        _remove(sibling)
    folder = _tmp_name(path, kind)
    folder.mkdir()
    return folder


# ----------------------------------------------------------------------------------------
# One writer at a time per path
# ----------------------------------------------------------------------------------------
# lock file -> the thread of this process that holds it (a thread waiting for a lock it holds
# itself would wait forever; it gets an error instead)
_HELD: dict[str, int] = {}
_HELD_GUARD = threading.Lock()


def _lock_file(path: Path) -> Path:
    return path.parent / f".{_sibling_stem(path)}.lock"


def _held_here(lock: Path) -> bool:
    with _HELD_GUARD:
        return _HELD.get(os.path.abspath(lock)) == threading.get_ident()


def _take_lock(lock: Path, *, blocking: bool, quiet: bool) -> int | None:
    """An fd holding an exclusive ``flock`` on the file at ``lock``, created if absent.

    ``None`` when ``blocking`` is False and another holder has it, or (``quiet``) when the
    folder cannot hold a lock file (read-only: nobody can write there either).
    """
    while True:
        try:
            fd = os.open(lock, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        except OSError:
            if quiet:
                return None
            raise
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | (0 if blocking else fcntl.LOCK_NB))
        except BlockingIOError:
            os.close(fd)
            return None
        except BaseException:
            os.close(fd)
            raise
        # the previous holder removes the file before releasing it: a lock on a removed file
        # guards nothing, so take the one on the file now at that name
        try:
            current = os.stat(lock).st_ino
        except FileNotFoundError:
            current = None
        if current == os.fstat(fd).st_ino:
            return fd
        os.close(fd)


def _unlock(lock: Path, fd: int) -> None:
    # removed while still held, so a waiter on this file sees it is stale and retries, and no
    # lock file stays behind
    with contextlib.suppress(FileNotFoundError):
        os.unlink(lock)
    os.close(fd)


def _acquire_writer(path: Path) -> Callable[[], None]:
    """Takes ``path``'s writer lock (waiting for another writer); returns its release."""
    lock = _lock_file(path)
    key = os.path.abspath(lock)
    if _held_here(lock):
        raise RuntimeError(
            f"{path} is already being written by this thread (a save or StreamingDatasetWriter of it is still "
            "open); finish or abort that write first"
        )
    fd = _take_lock(lock, blocking=True, quiet=False)
    with _HELD_GUARD:
        _HELD[key] = threading.get_ident()

    def release() -> None:
        with _HELD_GUARD:
            _HELD.pop(key, None)
        _unlock(lock, fd)

    return release


@contextlib.contextmanager
def writer_lock(path: str | os.PathLike) -> Iterator[None]:
    """Holds the one-writer lock of ``path`` (an exclusive ``flock`` on ``.<name>.lock`` beside it).

    A second writer of ``path`` waits until the first is done, whether it is another process
    or another thread of this one; the thread holding the lock gets a :class:`RuntimeError`
    if it asks again (it would wait for itself). :func:`atomic_dir` takes it; take it
    yourself to make several steps one write. The lock file is removed on release.
    """
    release = _acquire_writer(Path(path))
    try:
        yield
    finally:
        release()


# ----------------------------------------------------------------------------------------
# Full disks
# ----------------------------------------------------------------------------------------
_FULL = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG)


def disk_full_error(path: str | os.PathLike, err: OSError) -> OSError:
    """The :class:`OSError` a write of ``path`` raises when ``err`` says the disk is full."""
    detail = err.strerror or str(err)
    return OSError(err.errno, f"no space left on device writing {path} ({detail}); nothing was written there and "
                              "its temporary files were removed: free some space and run again")


@contextlib.contextmanager
def full_disk_named(path: str | os.PathLike) -> Iterator[None]:
    """Re-raises an :class:`OSError` of a full disk (or quota, or file-size limit) as :func:`disk_full_error`."""
    try:
        yield
    except OSError as err:
        if err.errno in _FULL:
            raise disk_full_error(path, err) from err
        raise


def _allocate(file: Path) -> None:
    """Reserves ``file``'s blocks, so that writing its memory map cannot meet a full disk (SIGBUS)."""
    fd = os.open(file, os.O_RDWR | os.O_CLOEXEC)
    try:
        size = os.fstat(fd).st_size
        if not size:
            return
        try:
            os.posix_fallocate(fd, 0, size)
        except OSError as err:
            if err.errno in _FULL:
                raise
            # no fallocate on this file system: the free space is the best check there is
            if shutil.disk_usage(file.parent).free < size:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(file)) from None
    finally:
        os.close(fd)


def memmap_allocated(td: TensorDictBase, folder: str | os.PathLike) -> None:
    """``td.memmap(folder)`` (the same files, byte for byte), each file's blocks allocated
    before its bytes are copied in: a full disk raises :class:`OSError` here, not SIGBUS."""
    try:
        layout = td.memmap_like(folder, existsok=True)
    except RuntimeError as err:
        # torch sizes the files and reports a failure as a RuntimeError ending "<strerror> (<errno>)"
        full = [code for code in _FULL if f"{os.strerror(code)} ({code})" in str(err)]
        if full:
            raise OSError(full[0], os.strerror(full[0]), str(folder)) from err
        raise
    for file in sorted(Path(folder).rglob("*.memmap")):
        _allocate(file)
    layout.update_(td)


def _libc():
    name = ctypes.util.find_library("c")
    return ctypes.CDLL(name, use_errno=True) if name else None


_RENAME_EXCHANGE = 2
_AT_FDCWD = -100


def _exchange(a: Path, b: Path) -> bool:
    """Atomically swaps two paths (Linux ``renameat2(RENAME_EXCHANGE)``); False where unsupported."""
    libc = _libc()
    fn = getattr(libc, "renameat2", None) if libc is not None else None
    if fn is None:
        return False
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    if fn(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP, errno.EOPNOTSUPP):
        return False
    raise OSError(err, os.strerror(err), str(b))


def _put_in_place(tmp: Path, path: Path) -> None:
    if not path.exists():
        os.replace(tmp, path)
        return
    # path always holds a complete version: an atomic exchange where the OS has one, else two
    # renames whose interruption recover() undoes on the next open
    if _exchange(tmp, path):
        _step("swapped")
        _remove(tmp)
        return
    old = _tmp_name(path, "old")
    os.replace(path, old)
    _step("moved old aside")
    os.replace(tmp, path)
    _step("swapped")
    _remove(old)


def _check_replaceable(path: Path, may_replace: Callable[[Path], bool] | None, what: str) -> None:
    if not path.exists() and not path.is_symlink():
        return
    if path.is_dir() and not any(path.iterdir()):
        return  # an empty folder holds nothing to lose
    if may_replace is None or not may_replace(path):
        found = sorted(p.name for p in path.iterdir())[:5] if path.is_dir() else [path.name]
        raise FileExistsError(
            f"{path} exists and is not a {what} written by torchrl_tdqc (it holds {found}); nothing was "
            "written or deleted: choose another path, or move it away yourself"
        )


@contextlib.contextmanager
def atomic_dir(
    path: str | os.PathLike,
    *,
    may_replace: Callable[[Path], bool] | None = None,
    what: str = "folder",
    locked: bool = False,
) -> Iterator[Path]:
    """Yields an empty temporary folder that replaces ``path`` when the block ends without error.

    If the block raises (or the process is interrupted), the temporary folder is removed and
    ``path`` is untouched. An existing ``path`` is replaced only if it is an empty folder or
    ``may_replace(path)`` is True; otherwise :class:`FileExistsError` is raised before
    anything is written. The write holds ``path``'s :func:`writer_lock` (``locked=True``:
    the caller holds it already); a full disk raises :class:`OSError` naming ``path``.

    Examples:
        >>> import tempfile, pathlib
        >>> root = pathlib.Path(tempfile.mkdtemp())
        >>> with atomic_dir(root / "out") as tmp:
        ...     _ = (tmp / "a.txt").write_text("hi")
        >>> (root / "out" / "a.txt").read_text()
        'hi'
    """
    path = Path(path)
    check_name_fits(path, what=what)
    path.parent.mkdir(parents=True, exist_ok=True)
    release = (lambda: None) if locked else _acquire_writer(path)
    try:
        _recover_held(path)
        _check_replaceable(path, may_replace, what)
        tmp = _tmp_name(path, "tmp")
        tmp.mkdir()
        try:
            with full_disk_named(path):
                yield tmp
                _step("written")
                _check_replaceable(path, may_replace, what)
                _put_in_place(tmp, path)
        finally:
            _remove(tmp)
    finally:
        release()


@contextlib.contextmanager
def atomic_file(path: str | os.PathLike) -> Iterator[Path]:
    """Yields a temporary file name; the file replaces ``path`` (one rename) when the block ends.

    Examples:
        >>> import tempfile, pathlib
        >>> target = pathlib.Path(tempfile.mkdtemp()) / "x.txt"
        >>> with atomic_file(target) as tmp:
        ...     _ = tmp.write_text("done")
        >>> target.read_text()
        'done'
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.is_dir():
        raise IsADirectoryError(f"{path} is a folder; expected a file path (nothing was written)")
    tmp = _tmp_name(path, "tmp")
    try:
        with full_disk_named(path):
            yield tmp
            _step("written")
            os.replace(tmp, path)
    finally:
        _remove(tmp)


# ----------------------------------------------------------------------------------------
# Manifests
# ----------------------------------------------------------------------------------------
def read_json(path: Path, *, expect: type = dict) -> Any:
    """Parses a JSON file; errors name the file (corrupt JSON, a list where an object is expected)."""
    try:
        value = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"{path} is missing") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise StorageError(f"{path} is not valid JSON ({err}); the file is damaged") from None
    if not isinstance(value, expect):
        raise StorageError(f"{path} holds a JSON {type(value).__name__}; expected a JSON {expect.__name__}")
    return value


def check_json(value: Any, where: str) -> str:
    """``value`` as the JSON text this library writes (``indent=2, sort_keys=True``).

    Raises:
        ValueError: naming the key of a NaN or infinite float (JSON has none; Python's
            ``json`` would write the invalid tokens ``NaN``/``Infinity``).
    """
    def walk(item: Any, at: str) -> None:
        if isinstance(item, float) and not math.isfinite(item):
            raise ValueError(f"{where}: metadata{at} is {item}; JSON has no NaN or infinity (store None or a string)")
        if isinstance(item, dict):
            for key, sub in item.items():
                walk(sub, f"{at}[{key!r}]")
        elif isinstance(item, (list, tuple)):
            for i, sub in enumerate(item):
                walk(sub, f"{at}[{i}]")

    walk(value, "")
    return json.dumps(value, indent=2, sort_keys=True, allow_nan=False)


#: Reads of a folder retried when a new save swapped it in mid-read, before giving up; after
#: the first few, the read waits for the writer and holds the writers' lock.
_READ_ATTEMPTS = 20
_READS_WITHOUT_LOCK = 3


def read_whole_version(path: str | os.PathLike, read: Callable[[], Any]) -> Any:
    """``read()`` of the folder ``path``, retried until no save replaced ``path`` during it.

    A read takes no lock (a writer's temporary folder can be large and slow to write; readers
    do not wait for it). Instead the folder ``path`` names is opened first, which keeps its
    identity (inode) from being reused, and compared with what ``path`` names once ``read``
    returns: the same folder means every file came from one version (a saved version is never
    changed in place); another means a save swapped in mid-read, and the read (its result or
    its error: a file the swap removed, a checksum of the other version's file) is discarded
    and repeated. After a few such repeats (saves following each other faster than the read)
    the read waits for the writer of the moment and runs holding :func:`writer_lock`.
    Loaded tensors map the files of the version they were read from, which stay readable
    after a later save removes them.

    Raises:
        StorageError: ``path`` was replaced during every one of the attempts.
    """
    path = Path(path)
    for attempt in range(_READ_ATTEMPTS):
        if attempt == _READS_WITHOUT_LOCK:
            # saves keep coming faster than this read: wait for the current one and read under
            # the writers' lock (where the folder cannot hold one: keep trying without it)
            lock = _lock_file(path)
            held = None if _held_here(lock) else _take_lock(lock, blocking=True, quiet=True)
            if held is not None:
                try:
                    _recover_held(path)
                    return read()
                finally:
                    _unlock(lock, held)
        try:
            fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
        except OSError:
            if _siblings(path, "old"):
                # between the two renames of a swap: wait for its writer, or undo a dead one's
                recover(path)
                continue
            return read()  # no folder: read() says so in its own words
        try:
            opened = os.fstat(fd)
            try:
                result = read()
            except Exception:
                if _names(path, opened):
                    raise
                continue
            if _names(path, opened):
                return result
        finally:
            os.close(fd)
    raise StorageError(f"{path} was replaced by a new save during each of {_READ_ATTEMPTS} reads; "
                       "read it again once its writer is done")


def _names(path: Path, opened: os.stat_result) -> bool:
    try:
        now = os.stat(path)
    except OSError:
        return False
    return (now.st_dev, now.st_ino) == (opened.st_dev, opened.st_ino)


def refuse_links(root: str | os.PathLike, what: str) -> None:
    """Raises :class:`StorageError` naming the first symbolic link inside ``root``.

    A saved folder holds only regular files and folders; a link (a leaf ``.memmap`` or a
    ``data/`` folder pointing elsewhere) would load bytes from outside it. ``root`` itself
    may be a link (a user's choice of where the folder lives).
    """
    for folder, dirs, files in os.walk(root, followlinks=False):
        for name in sorted(dirs + files):
            entry = Path(folder) / name
            if entry.is_symlink():
                raise StorageError(f"{entry} is a symbolic link (to {os.readlink(entry)}); a {what} holds only its "
                                   "own files (not loaded)")


def _digest(path: Path) -> str:
    sha = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(_CHUNK):
            sha.update(chunk)
    return sha.hexdigest()


def _files(root: Path) -> list[Path]:
    return sorted(p for p in root.rglob("*") if p.is_file() and p != root / MANIFEST_FILE)


def write_manifest(root: str | os.PathLike, kind: str) -> Path:
    """Records every file under ``root`` (byte count and SHA-256) in ``root/manifest.json``."""
    root = Path(root)
    files = {
        p.relative_to(root).as_posix(): {"bytes": p.stat().st_size, "sha256": _digest(p)} for p in _files(root)
    }
    manifest = {"format": _FORMAT, "kind": kind, "version": _MANIFEST_VERSION, "files": files}
    (root / MANIFEST_FILE).write_text(json.dumps(manifest, indent=1, sort_keys=True))
    return root / MANIFEST_FILE


def is_written_by_us(root: str | os.PathLike, kind: str) -> bool:
    """Whether ``root/manifest.json`` marks ``root`` as a ``kind`` folder this library wrote."""
    try:
        manifest = read_json(Path(root) / MANIFEST_FILE)
    except (FileNotFoundError, StorageError, OSError):
        return False
    return manifest.get("format") == _FORMAT and manifest.get("kind") == kind


def verify_manifest(root: str | os.PathLike, kind: str) -> bool:
    """Checks ``root`` against its manifest; returns False if it has none (written before manifests).

    Raises:
        StorageError: naming the file that is missing, unlisted, of another size or whose
            checksum differs from the one recorded at save time.
    """
    root = Path(root)
    if not (root / MANIFEST_FILE).exists():
        return False
    manifest = read_json(root / MANIFEST_FILE)
    if manifest.get("format") != _FORMAT or manifest.get("kind") != kind or not isinstance(
        manifest.get("files"), dict
    ):
        raise StorageError(f"{root / MANIFEST_FILE} is not a torchrl_tdqc {kind} manifest")
    if manifest.get("version") != _MANIFEST_VERSION:
        raise StorageError(
            f"{root / MANIFEST_FILE} has version {manifest.get('version')}; this library reads {_MANIFEST_VERSION}"
        )
    listed = manifest["files"]
    for p in _files(root):
        if p.relative_to(root).as_posix() not in listed:
            raise StorageError(f"{p}: a file the {kind} was not saved with; it was added later (not loaded)")
    for name, entry in listed.items():
        p = root / name
        if not p.is_file():
            raise StorageError(f"{p} is missing (the {kind} was saved with it)")
        size = p.stat().st_size
        if size != entry["bytes"]:
            raise StorageError(f"{p} has {size} bytes; it was saved with {entry['bytes']} (truncated or damaged)")
        if _digest(p) != entry["sha256"]:
            raise StorageError(f"{p}: its SHA-256 differs from the one recorded at save time (the bytes are damaged)")
    return True


def warn_unverified(root: Path, kind: str, how: str, *, stacklevel: int = 3) -> None:
    """Warns once per folder that it has no manifest (written before checksums were recorded);
    ``stacklevel`` counts from this function, so that the warning names the caller's line."""
    if str(root) not in _WARNED:
        _WARNED.add(str(root))
        warnings.warn(
            f"{root}: this {kind} was written without checksums (before torchrl_tdqc recorded them); file sizes "
            f"are checked but bit damage cannot be detected. {how}",
            UserWarning,
            stacklevel=stacklevel,
        )


# ----------------------------------------------------------------------------------------
# Tensors: a read-only, size-checked, pickle-free reader of tensordict's memmap layout
# ----------------------------------------------------------------------------------------
_DTYPES = {str(d): d for d in (
    torch.float16, torch.bfloat16, torch.float32, torch.float64, torch.uint8, torch.int8, torch.int16,
    torch.int32, torch.int64, torch.bool, torch.complex64, torch.complex128,
)}


def _leaf(file: Path, entry: dict, meta_file: Path) -> torch.Tensor:
    dtype, shape = _DTYPES.get(str(entry.get("dtype"))), entry.get("shape")
    if dtype is None or not isinstance(shape, list) or not all(isinstance(s, int) and s >= 0 for s in shape):
        raise StorageError(f"{meta_file}: entry for {file.name} has dtype {entry.get('dtype')!r} and shape "
                           f"{shape!r}; expected a tensor dtype and a list of sizes")
    if entry.get("is_nested"):
        raise StorageError(f"{meta_file}: {file.name} is a nested tensor, which datasets do not hold")
    numel = 1
    for s in shape:
        numel *= s
    expected = numel * torch.empty((), dtype=dtype).element_size()
    size = file.stat().st_size if file.is_file() else None
    if numel == 0 and size in (None, 0):
        return torch.empty(shape, dtype=dtype)
    if size != expected:
        raise StorageError(
            f"{file} has {'no file' if size is None else f'{size} bytes'}; its declared shape {shape} and dtype "
            f"{dtype} need {expected} bytes (truncated or damaged)"
        )
    # shared=False: a private copy-on-write mapping of a file opened read-only
    return torch.from_file(str(file), shared=False, size=numel, dtype=dtype).reshape(shape)


def _safe_child(folder: Path, key: str, meta_file: Path, suffix: str = "") -> Path:
    # tensordict's own file-name encoding of a key (percent-escapes "/", spaces, ...)
    name = _encode_key_for_filesystem(key) + suffix
    if not key or "/" in name or "\\" in name or name in (".", ".."):
        raise StorageError(f"{meta_file}: entry name {key!r} is not a plain file name")
    return folder / name


def read_memmap(folder: str | os.PathLike) -> TensorDict:
    """Reads a tensordict memmap folder read-only; never unpickles, never writes.

    Raises:
        StorageError: naming the file, for a non-tensor (pickled) entry, a file whose size
            does not match its declared shape and dtype, a file the layout does not list,
            or a ``meta.json`` that is not valid JSON.
    """
    folder = Path(folder)
    meta_file = folder / _TD_META
    if not meta_file.is_file():
        raise StorageError(f"{meta_file} is missing: {folder} is not a memory-mapped tensordict")
    meta = read_json(meta_file)
    if meta.get("_type") != _TD_TYPE:
        raise StorageError(f"{meta_file}: type {meta.get('_type')!r} is not a plain TensorDict (not loaded)")
    batch_size = meta.get("shape")
    if not isinstance(batch_size, list):
        raise StorageError(f"{meta_file}: 'shape' is {batch_size!r}; expected a list")
    out = TensorDict({}, batch_size=batch_size)
    expected_files = {_TD_META, MANIFEST_FILE}
    for key, entry in meta.items():
        if key in ("shape", "device", "_type") or not isinstance(entry, dict):
            continue
        if "type" in entry:
            if entry["type"] != "TensorDict":
                raise StorageError(
                    f"{meta_file}: entry {key!r} is a {entry['type']} (pickled Python objects are never loaded: "
                    "they can run code)"
                )
            child = _safe_child(folder, key, meta_file)
            out.set(key, read_memmap(child))
            expected_files.add(child.name)
            continue
        file = _safe_child(folder, key, meta_file, ".memmap")
        shape = entry.get("shape")
        if isinstance(shape, list) and shape[: len(batch_size)] != batch_size:
            raise StorageError(f"{meta_file}: entry for {file.name} has shape {entry.get('shape')!r}, which does not "
                               f"start with the tensordict's shape {batch_size} (a forged or damaged meta.json)")
        out.set(key, _leaf(file, entry, meta_file))
        expected_files.add(file.name)
    for p in folder.iterdir():
        if p.name not in expected_files:
            raise StorageError(f"{p}: not part of the tensordict described by {meta_file} (not loaded)")
    return out


def save_tensors(td: TensorDictBase, path: str | os.PathLike) -> Path:
    """Writes ``td`` memory-mapped to the folder ``path`` atomically, with a manifest.

    ``path`` must be absent or a folder written by :func:`save_tensors`.

    Examples:
        >>> import tempfile, pathlib, torch
        >>> from tensordict import TensorDict
        >>> path = save_tensors(TensorDict({"x": torch.arange(3)}, [3]), pathlib.Path(tempfile.mkdtemp()) / "t")
        >>> load_tensors(path)["x"].tolist()
        [0, 1, 2]
    """
    path = Path(path)
    with atomic_dir(path, may_replace=lambda p: is_written_by_us(p, "tensors"), what="tensor folder") as tmp:
        memmap_allocated(td, tmp)
        _step("tensors written")
        write_manifest(tmp, "tensors")
    return path


def load_tensors(path: str | os.PathLike, *, writable: bool = False) -> TensorDict:
    """Reads a folder written by :func:`save_tensors` (or a plain tensordict memmap folder), verified.

    One whole version is read even while another process saves ``path`` again
    (:func:`read_whole_version`); symbolic links inside the folder are refused.

    Keyword Args:
        writable (bool): return an in-memory copy that can be changed; by default the tensors
            map the files copy-on-write (writes stay in memory, the files never change).
    """
    path = Path(path)

    def read() -> TensorDict:
        recover(path)
        if not path.is_dir():
            raise FileNotFoundError(f"load_tensors: no folder at {path}")
        refuse_links(path, "tensor folder")
        if not verify_manifest(path, "tensors"):
            # the caller of load_tensors, above read() and read_whole_version
            warn_unverified(path, "tensor folder", "Delete it to have it rebuilt with checksums.", stacklevel=5)
        return read_memmap(path)

    td = read_whole_version(path, read)
    return td.clone() if writable else td
